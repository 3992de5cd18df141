"""The downstream evidence notebook's stopping rule and tables, from result files written here
(`--config.run=False`: nothing is trained; the jobs it runs are tested on their own)."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _res(pre, rnd):
    return {"models": {"pretrained@25%": {"mAP": pre / 100, "NDS": pre / 200},
                       "random_init@25%": {"mAP": rnd / 100, "NDS": rnd / 200}}}


def test_evidence_tables_use_each_runs_converged_budget_paired_by_seed(tmp_path):
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    # seed 0: pretrained converges at 2 steps (+0.5 at 4); random init gains 5 to 4 steps, then 0.2: 4
    for steps, (pre, rnd) in {2: (20.0, 10.0), 4: (20.5, 15.0), 8: (21.0, 15.2)}.items():
        (res / f"seed0_steps{steps}.json").write_text(json.dumps(_res(pre, rnd)))
    # seed 1: only the first rung was run: both reported there, not converged
    (res / "seed1_steps2.json").write_text(json.dumps(_res(30.0, 12.0)))
    args = [sys.executable, str(ROOT / "experiments" / "downstream_evidence.py"), "--config.run=False",
            "--config.tasks=detection", "--config.budgets=2,4,8,16", f"--config.results={tmp_path / 'results'}",
            f"--config.scratch={tmp_path / 'scratch'}"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]
    assert out["chosen_budget"]["pretrained@25%"] == {"0": {"steps": 2, "converged": True},
                                                       "1": {"steps": 2, "converged": False}}
    assert out["chosen_budget"]["random_init@25%"]["0"] == {"steps": 4, "converged": True}
    pre, rnd = out["cells"]["pretrained"]["mAP @ 25%"], out["cells"]["random_init"]["mAP @ 25%"]
    assert abs(pre["mean"] - 25.0) < 1e-9 and abs(rnd["mean"] - 13.5) < 1e-9
    assert abs(pre["diff"]["mean"] - 11.5) < 1e-9 and pre["diff"]["n"] == 2  # (20 - 15 + 30 - 12) / 2
    assert abs(out["cells"]["random_init"]["NDS @ 25%"]["mean"] - 6.75) < 1e-9  # read at the same budgets
    assert "(not converged)" in (tmp_path / "results" / "evidence.md").read_text()
    assert not (tmp_path / "scratch").exists()  # nothing ran


def test_a_rung_that_cannot_finish_before_stop_by_is_not_started(tmp_path):
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    # the first rung took 1000 s and has not converged: the next (4 steps) would take ~2000 s
    (res / "seed0_steps2.json").write_text(json.dumps({**_res(20.0, 10.0), "wall_s": 1000.0}))
    args = [sys.executable, str(ROOT / "experiments" / "downstream_evidence.py"), "--config.tasks=detection",
            "--config.seeds=0", "--config.budgets=2,4", "--config.stop_by_s=600", f"--config.results={tmp_path / 'results'}",
            f"--config.scratch={tmp_path / 'scratch'}"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "the 4-step rung (estimated 2000 s) does not fit" in r.stdout
    assert not (tmp_path / "scratch").exists() and not (res / "seed0_steps4.json").exists()  # nothing ran
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]
    assert out["chosen_budget"]["pretrained@25%"] == {"0": {"steps": 2, "converged": False}}
