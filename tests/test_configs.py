import importlib.util
from pathlib import Path

import pytest

CONFIGS = Path(__file__).parents[1] / "configs"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, CONFIGS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", ["multisource", "nuscenes_like", "kitti_like", "waymo_like", "linear_probe",
                                  "finetune", "robustness"])
def test_configs_build_with_and_without_smoke(name):
    mod = _load(name)
    full, smoke = mod.get_config(), mod.get_config("smoke")
    assert smoke.pretrain.steps < full.pretrain.steps
    assert all(s.name.startswith("synthetic:") for s in full.data.sources.values())
    assert abs(sum(s.share for s in full.data.sources.values()) - 1.0) < 1e-9
    assert full.loss.vfm.enabled and full.loss.vfm.weight == 1.0
    with pytest.raises(ValueError, match="variant"):
        mod.get_config("nope")


def test_multisource_has_the_three_profiles_and_every_term_on():
    c = _load("multisource").get_config()
    assert sorted(s.name for s in c.data.sources.values()) == [
        "synthetic:kitti_like", "synthetic:nuscenes_like", "synthetic:waymo_like"]
    assert all(c.loss[k].enabled for k in ("vfm", "tmp", "p2s", "cdp")) and c.data.temporal.enabled
    assert c.pretrain.batch_size % 4 == 0   # two temporal pairs, so two sources can meet in L_cdp
    assert c.job == "pretrain"


@pytest.mark.parametrize("name,job", [("linear_probe", "linear_probe"), ("finetune", "finetune"),
                                      ("robustness", "robustness")])
def test_downstream_configs_name_their_job(name, job):
    c = _load(name).get_config()
    assert c.job == job and c.downstream.checkpoint == "" and c.downstream.label_fraction == 100.0


def test_unknown_job_is_refused(tmp_path):
    from largead_jax.main import JOBS, run

    assert set(JOBS) == {"pretrain", "linear_probe", "finetune", "robustness"}
    c = _load("multisource").get_config("smoke")
    c.job = "segment_everything"
    with pytest.raises(ValueError, match="segment_everything"):
        run(c, tmp_path)
    assert not (tmp_path / "data").exists()   # refused before preparing anything


def test_dotted_overrides_reach_the_config(monkeypatch):
    from absl import flags
    from ml_collections import config_flags

    fv = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "", flag_values=fv, lock_config=True)
    argv = ["prog", f"--config={CONFIGS / 'multisource.py'}:smoke", "--config.pretrain.lr=0.005",
        "--config.loss.vfm.weight=0.5"]
    monkeypatch.setattr("sys.argv", argv)  # config_flags reads the overrides from sys.argv
    fv(argv)
    assert fv.config.pretrain.lr == 0.005 and fv.config.loss.vfm.weight == 0.5 and fv.config.pretrain.steps == 6


def test_multisource_smoke_batches_fit_its_bucket():
    """The smoke main job's worst batch (every scan from one source, cropped as the loader crops)
    and its full validation scans fit the configured buckets: a config change that breaks this
    would otherwise surface only as a CapacityError minutes into `multisource.py:smoke`."""
    import numpy as np

    from largead_jax.data import load_source
    from largead_jax.sparse.batch import build_batch

    c = _load("multisource").get_config("smoke")
    mc, pc = c.model, c.pretrain
    kw = dict(levels=mc.levels, grid=mc.grid, voxel_size=tuple(mc.voxel_size))
    rng = np.random.default_rng(0)
    for sc in c.data.sources.values():
        train = load_source(sc.name, split="train", num_scenes=sc.train_scenes, frames_per_scene=sc.frames_per_scene,
                            seed=sc.seed, cameras=False)
        scans = []
        for i in range(pc.batch_size):
            p = train[i % len(train)].points
            if len(p) > pc.max_points_per_scan:
                p = p[np.sort(rng.choice(len(p), pc.max_points_per_scan, replace=False))]
            scans.append(p)
        build_batch(scans, buckets=tuple(mc.buckets), **kw)  # raises CapacityError if it does not fit
        val = load_source(sc.name, split="val", num_scenes=sc.val_scenes, frames_per_scene=sc.frames_per_scene,
                          seed=sc.seed, cameras=False)
        build_batch([val[0].points], buckets=tuple(mc.probe_buckets), **kw)
