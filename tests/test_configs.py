import importlib.util
from pathlib import Path

import pytest

CONFIGS = Path(__file__).parents[1] / "configs"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, CONFIGS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", ["multisource", "nuscenes_like", "kitti_like", "waymo_like"])
def test_configs_build_with_and_without_smoke(name):
    mod = _load(name)
    full, smoke = mod.get_config(), mod.get_config("smoke")
    assert smoke.pretrain.steps < full.pretrain.steps
    assert all(s.name.startswith("synthetic:") for s in full.data.sources.values())
    assert abs(sum(s.share for s in full.data.sources.values()) - 1.0) < 1e-9
    assert full.loss.vfm.enabled and full.loss.vfm.weight == 1.0
    with pytest.raises(ValueError, match="variant"):
        mod.get_config("nope")


def test_multisource_has_the_three_profiles():
    c = _load("multisource").get_config()
    assert sorted(s.name for s in c.data.sources.values()) == [
        "synthetic:kitti_like", "synthetic:nuscenes_like", "synthetic:waymo_like"]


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
