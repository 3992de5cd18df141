"""The ablation notebook runs end to end in its smoke setting (CI executes it here), and its
table / summary helpers do what they say."""
import json
import os
import subprocess
import sys
from pathlib import Path

from largead_jax import ablation

NOTEBOOK = Path(__file__).parents[1] / "experiments" / "ablation.py"


def test_summary_and_table_by_hand():
    s = ablation.summarise({"random": [10.0, 12.0, 14.0], "(a) SLIC": [20.0]})
    assert s["random"] == {"mean": 12.0, "std": 2.0, "n": 3, "runs": [10.0, 12.0, 14.0]}
    assert s["(a) SLIC"]["std"] == 0.0
    t = ablation.format_table(s).splitlines()
    assert "12.00 ± 2.00 (n=3)" in t[2] and t[3].count("✓") == 1     # SLIC row: C2L only


def test_rows_switch_the_right_terms():
    g = ablation.row_config("(g) all+CDP", "smoke")
    assert len(g.data.sources) == 3 and all(g.loss[k].enabled for k in ("tmp", "p2s", "cdp"))
    a = ablation.row_config("(a) SLIC", "smoke")
    assert a.pretrain.superpixels == "slic" and not any(a.loss[k].enabled for k in ("tmp", "p2s", "cdp"))
    m = ablation.row_config("(f) misaligned 5%", "smoke", seed=2, weights={"tmp": 0.5})
    assert m.pretrain.misalignment_percent == 5.0 and m.seed == 2 and m.loss.tmp.weight == 0.5


def test_notebook_runs_in_its_smoke_setting(tmp_path):
    env = dict(os.environ, ABLATION_SETTING="smoke", ABLATION_OUT=str(tmp_path), LARGEAD_JAX_CACHE=str(tmp_path / "xla"))
    r = subprocess.run([sys.executable, str(NOTEBOOK)], env=env, capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = json.loads((tmp_path / "ablation.json").read_text())
    assert set(out["rows"]) == set(ablation.ROWS) and all(0 <= v["mean"] <= 100 for v in out["rows"].values())
    assert set(out["sweep"]) == set(ablation.SETTINGS["smoke"]["sweep_terms"]) and (tmp_path / "weight_sweep.png").stat().st_size > 1000
    assert "LP mIoU" in (tmp_path / "ablation.md").read_text()
