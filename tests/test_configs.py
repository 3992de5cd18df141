from pathlib import Path

import pytest

from largead_jax.common.cli import load_module

CONFIGS = Path(__file__).parents[1] / "configs"


def _load(name):
    return load_module(CONFIGS / f"{name}.py", name)


@pytest.mark.parametrize("name", ["multisource", "nuscenes_like", "kitti_like", "waymo_like", "linear_probe",
                                  "finetune", "robustness", "ablation", "panoptic", "detection", "zeroshot"])
def test_configs_build_with_and_without_smoke(name):
    mod = _load(name)
    full, smoke = (mod.get_config("setting=full"), mod.get_config()) if name == "ablation" else \
        (mod.get_config(), mod.get_config("smoke"))
    assert smoke.pretrain.steps < full.pretrain.steps
    assert all(s.name.startswith("synthetic:") for s in full.data.sources.values())
    shares = [s.share for s in full.data.sources.values()]
    assert all(x >= 0 for x in shares) and (name == "ablation" or abs(sum(shares) - 1.0) < 1e-9)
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
                                      ("robustness", "robustness"), ("detection", "detection"), ("zeroshot", "zeroshot")])
def test_downstream_configs_name_their_job(name, job):
    c = _load(name).get_config()
    assert c.job == job and c.downstream.checkpoint == "" and c.downstream.label_fraction == 100.0


def test_zeroshot_real_data_variant_points_at_clip_and_nuscenes(tmp_path):
    from largead_jax.config_check import problems

    (tmp_path / "ViT-B-16.pt").write_bytes(b"")
    c = _load("zeroshot").get_config(f"clip={tmp_path / 'ViT-B-16.pt'},nuscenes=/data/nuscenes")
    assert c.zeroshot.teacher == "clip" and c.zeroshot.clip_activation == "quick_gelu"
    assert c.data.sources.nusc.name == "nuscenes" and c.data.sources.nusc.options.split_file == "/data/nuscenes/splits.json"
    assert problems(c) == []   # valid as written: the files are read when the job runs
    assert _load("zeroshot").get_config().zeroshot.teacher == "simulated"


def test_detection_needs_a_voxelnet_on_a_cartesian_grid():
    from largead_jax.config_check import ConfigError, validate

    c = _load("detection").get_config()
    assert c.model.arch == "voxelnet" and c.model.width == 1.0   # full width: the backbone exports to OpenPCDet
    validate(c)
    c.model.arch, c.model.grid = "minkunet18", "cylindrical"
    with pytest.raises(ConfigError, match="detection runs CenterPoint on a VoxelNet"):
        validate(c)
    c.model.arch = "voxelnet"
    c.model.point_range = (0.0, 0.0, 0.0, -1.0, 1.0, 1.0)
    with pytest.raises(ConfigError, match="(?s)model.grid: VoxelNet.*model.point_range"):
        validate(c)


def test_unknown_job_is_refused(tmp_path):
    from largead_jax.config_check import JOBS
    from largead_jax.main import run

    assert set(JOBS) == {"prepare", "pretrain", "linear_probe", "finetune", "robustness", "panoptic", "detection",
                         "zeroshot"}
    c = _load("multisource").get_config("smoke")
    c.job = "segment_everything"
    with pytest.raises(ValueError, match="job: 'segment_everything'"):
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
        o = sc.options
        train = load_source(sc.name, split="train", num_scenes=o.train_scenes, frames_per_scene=o.frames_per_scene,
                            seed=o.seed, cameras=False)
        scans = []
        for i in range(pc.batch_size):
            p = train[i % len(train)].points
            if len(p) > pc.max_points_per_scan:
                p = p[np.sort(rng.choice(len(p), pc.max_points_per_scan, replace=False))]
            scans.append(p)
        build_batch(scans, buckets=tuple(mc.buckets), **kw)  # raises CapacityError if it does not fit
        val = load_source(sc.name, split="val", num_scenes=o.val_scenes, frames_per_scene=o.frames_per_scene,
                          seed=o.seed, cameras=False)
        build_batch([val[0].points], buckets=tuple(mc.probe_buckets), **kw)


def test_every_field_has_its_default_in_base_config():
    """Config files only change fields that base_config defines (a typo or a field the code
    does not read would otherwise pass silently), and every source entry has one schema."""
    from largead_jax.defaults import base_config

    def fields(c, prefix=""):
        out = set()
        for k, v in c.items():
            if hasattr(v, "items") and k not in ("sources", "options"):
                out |= fields(v, f"{prefix}{k}.")
            else:
                out.add(prefix + k)
        return out

    base = fields(base_config())
    schema = {"name", "root", "share", "on_error", "vfm_dir", "options"}
    for name in ("multisource", "nuscenes_like", "linear_probe", "finetune", "robustness", "ablation", "panoptic"):
        c = _load(name).get_config()
        assert fields(c) <= base, (name, fields(c) - base)
        assert all(set(s.keys()) == schema for s in c.data.sources.values())


def test_parse_arg_types_and_refusals():
    from largead_jax.defaults import parse_arg

    a = parse_arg("smoke,seed=3,row=f,lr=0.5", smoke=False, seed=0, row="g", lr=1.0)
    assert (a.smoke, a.seed, a.row, a.lr) == (True, 3, "f", 0.5)
    assert parse_arg(None, smoke=False).smoke is False and parse_arg("smoke=false", smoke=True).smoke is False
    with pytest.raises(ValueError, match="variant 'nope'"):
        parse_arg("nope", smoke=False)
    with pytest.raises(ValueError, match="needs a value"):
        parse_arg("seed", seed=0)
    with pytest.raises(ValueError):
        parse_arg("seed=x", seed=0)


def test_the_small_detection_variant_is_the_readme_tables_setting():
    from largead_jax.config_check import ConfigError, validate

    c = _load("detection").get_config("small")
    assert (c.model.width, tuple(c.detection.neck), c.detection.head) == (0.25, (32, 64), 32)
    assert c.finetune.steps == c.finetune.checkpoint_every == 200 and tuple(c.detection.fractions) == (5.0, 10.0, 20.0)
    validate(c)
    c.detection.head = 0
    with pytest.raises(ConfigError, match="detection.head"):
        validate(c)


def _numeric_keys(config):
    from largead_jax.common.fingerprint import flatten

    def num(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    return sorted(k for k, v in flatten(config).items()
                  if (num(v) or (isinstance(v, list) and v and all(num(x) for x in v))) and not k.startswith("data.sources."))


def test_every_numeric_key_of_every_config_has_a_range():
    """A new numeric setting without a range would accept 0, NaN or 1e30: each one of every
    shipped config (and the base) is covered by a rule of config_check."""
    from largead_jax import config_check as cc
    from largead_jax.defaults import base_config

    ruled = set(cc._INT_MIN) | set(cc._FLOAT_RANGE) | set(cc._TUPLES)
    configs = [base_config()] + [_load(n).get_config() for n in ("multisource", "ablation", "detection", "panoptic")]
    unruled = sorted({k for c in configs for k in _numeric_keys(c)} - ruled)
    assert unruled == []


@pytest.mark.parametrize("key, value, what", [
    ("pretrain.augment.scale", (0.0, 0.0), "0 < low <= high <= 10"), ("data.slic.n_segments", 0, "in [1, 100000]"),
    ("data.temporal.voxel", -0.1, "(0, inf]"), ("data.temporal.distance", float("nan"), "(0, inf]"),
    ("data.temporal.frames", 0, "in [2, 100]"), ("data.temporal.min_cluster_size", 0, "in [2, "),
    ("pretrain.image_hw", (100000, 288), "each in [1, 8192]"), ("pretrain.temperature", 1e-30, "[0.001, 100]"),
    ("seed", 2**64, "in [0, 4294967295]"), ("seed", -1, "in [0, 4294967295]"),
    ("robustness.seed", 2**32, "in [0, 4294967295]"), ("distributed.process_id", 3, "below distributed.num_processes"),
])
def test_meaningless_numbers_are_refused_by_name(key, value, what):
    from largead_jax.config_check import problems

    c = _load("multisource").get_config()
    node = c
    *path, last = key.split(".")
    for k in path:
        node = node[k]
    node[last] = value
    found = [p for p in problems(c) if p.startswith(key)]
    assert len(found) == 1 and what in found[0], found
    assert problems(_load("multisource").get_config()) == []


def test_the_loader_refuses_what_config_check_reports_by_the_same_rules(tiny_prepared):
    """The batch-shape rules have one home (train/shapes.py): validate() reports them, and a
    PretrainLoader built without validate() refuses the same config with the same message."""
    from largead_jax.config_check import ConfigError, validate
    from largead_jax.train.loader import PretrainLoader

    c, root = tiny_prepared
    c = c.copy_and_resolve_references()
    c.pretrain.update(batch_size=3, num_shards=2)
    msg = "pretrain.batch_size 3 does not split into num_shards 2 equal shards"
    with pytest.raises(ConfigError, match=msg):
        validate(c)
    with pytest.raises(ValueError, match=msg):
        PretrainLoader(c, root)


def test_notebooks_take_their_settings_through_the_config_channel(monkeypatch):
    from largead_jax.common.cli import notebook_config

    default = str(CONFIGS / "ablation_run.py")
    c = notebook_config(default, [])
    assert (c.setting, c.tables, c.seeds, c.run) == ("smoke", "", "", True)
    c = notebook_config(default, [f"--config={default}:full", "--config.tables=ablation", "--config.run=False"])
    assert (c.setting, c.tables, c.run) == ("full", "ablation", False)
    # opened in Jupyter: the kernel's own arguments are not the notebook's
    monkeypatch.setattr("sys.argv", ["/x/ipykernel_launcher.py", "-f", "/tmp/kernel.json"])
    assert notebook_config(str(CONFIGS / "zeroshot_run.py")).steps == 300
    with pytest.raises(SystemExit, match="tabels"):
        notebook_config(default, ["--config.tabels=ablation"])
    with pytest.raises(SystemExit, match="unexpected arguments"):
        notebook_config(default, ["--config.tables=ablation", "extra"])


def test_config_files_load_by_path_with_their_argument(tmp_path):
    from largead_jax.common.cli import config_from_file, load_module

    c = config_from_file("configs/ablation.py:setting=full,table=ablation,row=c_sam,seed=3", CONFIGS.parent)
    assert c.seed == 3
    assert config_from_file(str(CONFIGS / "ablation_run.py")).setting == "smoke"   # no argument: the default
    assert config_from_file(f"{CONFIGS / 'ablation_run.py'}:full").setting == "full"
    (tmp_path / "m.py").write_text("X = 41 + 1\n")
    assert load_module(tmp_path / "m.py").X == 42
    with pytest.raises(ValueError, match="nope.py: no such Python file"):
        config_from_file(str(tmp_path / "nope.py:x"))
