"""Beyond one machine: two processes (jax.distributed on localhost, CPU collectives through gloo,
one device and one shard each) pretrain to the parameters a one-process two-shard run reaches."""
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).parent


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="gloo CPU collectives")
def test_two_processes_train_like_one_process_with_two_shards(tmp_path):
    from largead_jax.defaults import base_config, synthetic_source
    from largead_jax.prepared.prepare import prepare
    import ml_collections as mlc

    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(nusc=synthetic_source("nuscenes_like", 1, 1, 3)))
    c.data.prepare_workers = 1
    data = tmp_path / "data"
    c.data.dataset_dir = str(data)
    prepare(c, data, progress=False)  # once, before the processes start
    child = str(HERE / "multiprocess_child.py")
    # one device per process (not conftest's two); LLVM -O0 as conftest's (compile time)
    o0 = "--xla_backend_optimization_level=0"
    env = dict(os.environ, XLA_FLAGS=o0, JAX_PLATFORMS="cpu", PYTHONPATH=str(HERE.parent))
    port = str(_port())
    procs = [subprocess.Popen([sys.executable, child, str(i), "2", port, str(tmp_path / "multi"), str(data)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(o[-3000:] for o in outs)
    one = subprocess.run([sys.executable, child, "-1", "1", port, str(tmp_path / "one"), str(data)],
                         env=dict(env, XLA_FLAGS=f"--xla_force_host_platform_device_count=2 {o0}"), capture_output=True,
                         text=True, timeout=600)
    assert one.returncode == 0, one.stdout[-2000:] + one.stderr[-3000:]
    p0, p1 = (np.load(tmp_path / "multi" / f"params_{i}.npy") for i in range(2))
    ref = np.load(tmp_path / "one" / "params_-1.npy")
    np.testing.assert_array_equal(p0, p1)  # one replicated state
    np.testing.assert_allclose(p0, ref, rtol=1e-3, atol=1e-4 * np.abs(ref).max())
    lines = (tmp_path / "multi" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2  # written by process 0 only
