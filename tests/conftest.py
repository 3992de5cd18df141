import os

# Tests run on CPU; two virtual devices let the sharding tests compare 1- and 2-device steps.
# LLVM at -O0: most of a test's time is XLA compiling programs it runs a few steps of (a tiny
# pretraining run: 62 s -> 38 s); the programs compute the same operations, less optimised.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def nusc_frames():
    from largead_jax.data import load_source

    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=2, seed=3)
    return [src[0], src[1]]


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    """Programs compiled by one test are reused by the next (tests build several identical steps).
    One cache per xdist worker: a suite run with one cache shared by both workers took 40.5 CPU-min
    against 33 for the run before it, on 2 cores (the other changes between them were small)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    yield


def tiny_config(frames=3, steps=4):
    """A seconds-sized pretraining config on one embedded source."""
    import ml_collections as mlc

    from largead_jax.defaults import base_config, synthetic_source

    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(nusc=synthetic_source("nuscenes_like", 1, 1, frames)))
    c.data.superpixel_kinds = ("slic", "sam", "seem")
    c.data.prepare_workers = 1
    c.model.update(arch="minkunet18", width=0.125, buckets=(16384,))
    c.pretrain.update(steps=steps, batch_size=2, image_hw=(48, 80), cameras_per_scan=1, log_every=1,
                      checkpoint_every=2, max_points_per_scan=3000, prefetch=1,
                      term_grad_norms=False)  # one backward per term at every log step: tested on its own
    return c


def tiny_cfg(tiny_prepared, **pretrain):
    """A copy of the tiny prepared config with `pretrain` settings changed."""
    c, _ = tiny_prepared
    c = c.copy_and_resolve_references()
    c.pretrain.update(**pretrain)
    return c


@pytest.fixture(scope="session")
def tiny_prepared(tmp_path_factory):
    from largead_jax.prepared.prepare import prepare

    c = tiny_config()
    root = tmp_path_factory.mktemp("tiny_data")
    c.data.dataset_dir = str(root)
    prepare(c, root, progress=False)
    return c, root

