"""One process of the two-process pretraining test (tests/test_multiprocess.py):
    python multiprocess_child.py PROCESS_ID NUM_PROCESSES PORT WORKDIR DATASET
PROCESS_ID -1 runs the same config in one process (two shards on its two host devices)."""
import sys

import jax
import numpy as np

pid, nproc, port, work, data = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives between processes

import ml_collections as mlc  # noqa: E402

from largead_jax.defaults import base_config, synthetic_source  # noqa: E402
from largead_jax.train.distributed import maybe_initialize_distributed  # noqa: E402
from largead_jax.train.loop import pretrain  # noqa: E402

c = base_config()
c.data.sources = mlc.ConfigDict(dict(nusc=synthetic_source("nuscenes_like", 1, 1, 3)))
c.data.superpixel_kinds = ("slic", "sam", "seem")
c.data.dataset_dir = data
c.model.update(arch="minkunet18", width=0.125, buckets=(16384,))
c.pretrain.update(steps=2, batch_size=4, num_shards=2, image_hw=(48, 80), cameras_per_scan=1, log_every=1,
                  checkpoint_every=2, max_points_per_scan=3000, prefetch=1)
# L_vfm alone: the collectives under test are the same for every term (test_sharding.py checks
# each term's sharded step), and each term more is compile time in three processes
c.loss.tmp.enabled = c.loss.p2s.enabled = c.loss.cdp.enabled = False
c.teacher.endpoint = "stage3"  # the shallowest endpoint: less teacher to compile three times
if pid >= 0:
    c.distributed.update(enabled=True, coordinator_address=f"localhost:{port}", num_processes=nproc, process_id=pid)
maybe_initialize_distributed(c.distributed)
assert len(jax.devices()) == 2, jax.devices()
state, last = pretrain(c, work, progress=False)
leaves = [np.asarray(x.addressable_data(0)) for x in jax.tree_util.tree_leaves(state.params)]
np.save(f"{work}/params_{pid}.npy", np.concatenate([v.ravel() for v in leaves]))
print("loss", last["loss"], flush=True)
