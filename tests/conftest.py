import os

# Tests run on CPU; two virtual devices let the sharding tests compare 1- and 2-device steps.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def nusc_frames():
    from largead_jax.data import load_source

    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=2, seed=3)
    return [src[0], src[1]]
