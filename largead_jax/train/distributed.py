"""Devices and processes: the data-parallel mesh, replicated state, global batches, and
jax.distributed for multi-host runs."""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def maybe_initialize_distributed(dc) -> None:
    """jax.distributed.initialize() when config.distributed.enabled (multi-host runs; the
    launcher starts one process per host). Call before any JAX computation."""
    if not dc.enabled:
        return
    kw = {}
    if dc.coordinator_address:
        kw = dict(coordinator_address=dc.coordinator_address, num_processes=int(dc.num_processes),
                  process_id=int(dc.process_id))
    jax.distributed.initialize(**kw)  # with no arguments it reads SLURM / cluster variables


def data_mesh(shards: int, num_devices: int = 0, devices=None) -> Mesh:
    """A 1-D mesh ("data") over the largest number of devices (at most num_devices, 0 = all)
    that divides the shards of a batch."""
    devices = list(jax.devices() if devices is None else devices)
    n = min(int(num_devices) or len(devices), len(devices))
    while shards % n:
        n -= 1
    return Mesh(np.array(devices[:n]), ("data",))


def replicate(tree, mesh: Mesh):
    """Place a pytree on every device of the mesh, as the step returns its state: an input
    placed otherwise would make jit compile the step a second time."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def global_batch(batch, mesh: Mesh | None = None):
    """The batch as the jitted step takes it. With several processes (jax.distributed), each
    contributes the shards of its own devices and the global arrays are assembled with
    make_array_from_process_local_data; in one process the numpy batch goes in as it is."""
    if mesh is None or jax.process_count() == 1:
        return batch
    sharding = NamedSharding(mesh, P("data"))
    n_local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    first = sorted(i for i, d in enumerate(mesh.devices.flat) if d.process_index == jax.process_index())[0]

    def local(a):
        per = a.shape[0] // mesh.size
        return jax.make_array_from_process_local_data(sharding, a[first * per:(first + n_local) * per], a.shape)

    return jax.tree_util.tree_map(local, batch)
