"""The downstream evidence notebook's stopping rule and tables, from result files written here
(`--config.run=False`: nothing is trained; the jobs it runs are tested on their own)."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _res(pre, rnd, frac=25):
    return {"models": {f"pretrained@{frac}%": {"mAP": pre / 100, "NDS": pre / 200},
                       f"random_init@{frac}%": {"mAP": rnd / 100, "NDS": rnd / 200}}}


def _notebook(tmp_path, *args) -> str:
    """Run the notebook on the result files under tmp_path/results (detection); its stdout."""
    cmd = [sys.executable, str(ROOT / "experiments" / "downstream_evidence.py"), "--config.tasks=detection",
           f"--config.results={tmp_path / 'results'}", f"--config.scratch={tmp_path / 'scratch'}", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r.stdout


def test_evidence_tables_use_each_runs_converged_budget_paired_by_seed(tmp_path):
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    # seed 0: pretrained converges at 2 steps (+0.5 at 4); random init gains 5 to 4 steps, then 0.2: 4
    for steps, (pre, rnd) in {2: (20.0, 10.0), 4: (20.5, 15.0), 8: (21.0, 15.2)}.items():
        (res / f"seed0_steps{steps}.json").write_text(json.dumps(_res(pre, rnd)))
    # seed 1: only the first rung was run, and its ladder still climbs; seed 2: all four rungs,
    # none converged: reported at the last
    (res / "seed1_steps2.json").write_text(json.dumps(_res(30.0, 12.0)))
    for steps, (pre, rnd) in {2: (10.0, 5.0), 4: (14.0, 9.0), 8: (18.0, 13.0), 16: (22.0, 17.0)}.items():
        (res / f"seed2_steps{steps}.json").write_text(json.dumps(_res(pre, rnd)))
    # pretrainings as sittings record them: records older than the "checked" field (a resumed run after
    # a finished one of its seed with the same steps is a check), a real resumption after a stop
    def run(seed, steps, wall, **kw):
        return {"seed": seed, "steps": steps, "loss": 8.0 - seed, "wall_s": wall, "resumed": True, "machine": {}, **kw}
    runs = [run(0, 200, 600.0, resumed=False), run(0, 200, 30.0), run(1, 50, 100.0, resumed=False, stopped=True),
            run(1, 200, 500.0), run(1, 200, 12.0, checked=True), run(0, 200, 18.0), run(0, 400, 900.0)]
    (res / "pretraining.json").write_text(json.dumps({"runs": runs}))
    _notebook(tmp_path, "--config.run=False", "--config.budgets=2,4,8,16", "--config.seeds=0,1,2")
    md = (tmp_path / "results" / "evidence.md").read_text()
    assert ("- seed 0: 200 steps, final loss 8.0000, 10.0 min on not recorded; checked by 2 later sittings "
            "(0.8 min: loaded, nothing trained)\n- seed 1: stopped by stop_by_s after step 50, 1.7 min on not recorded\n"
            "- seed 1: 200 steps, final loss 7.0000, 8.3 min (resumed) on not recorded; checked by 1 later sitting "
            "(0.2 min: loaded, nothing trained)\n- seed 0: 400 steps, final loss 8.0000, 15.0 min (resumed) on not "
            "recorded\n") in md
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]
    assert out["chosen_budget"]["pretrained@25%"] == {"0": {"steps": 2, "converged": True},
                                                       "1": {"steps": 2, "converged": False},
                                                       "2": {"steps": 16, "converged": False}}
    assert out["chosen_budget"]["random_init@25%"]["0"] == {"steps": 4, "converged": True}
    # the table pools the finished ladders only (seeds 0 and 2), each at its own budget
    pre, rnd = out["cells"]["pretrained"]["mAP @ 25%"], out["cells"]["random_init"]["mAP @ 25%"]
    assert abs(pre["mean"] - 21.0) < 1e-9 and abs(rnd["mean"] - 16.0) < 1e-9  # (20 + 22) / 2, (15 + 17) / 2
    assert abs(pre["diff"]["mean"] - 5.0) < 1e-9 and pre["diff"]["n"] == 2   # (20 - 15 + 22 - 17) / 2
    assert abs(out["cells"]["random_init"]["NDS @ 25%"]["mean"] - 8.0) < 1e-9  # read at the same budgets
    # per budget, like for like, every seed that ran it: at 2 steps seeds 0, 1 and 2
    at2 = out["cells_per_budget"]["2"]["pretrained"]["mAP @ 25%"]
    assert abs(at2["mean"] - 20.0) < 1e-9 and at2["n"] == 3
    assert abs(at2["diff"]["mean"] - 11.0) < 1e-9  # (10 + 18 + 5) / 3
    assert out["cells_per_budget"]["16"]["pretrained"]["mAP @ 25%"]["n"] == 1
    md = (tmp_path / "results" / "evidence.md").read_text()
    assert "seed 1 2 steps so far (still climbing: not in the table above)" in md
    assert "seed 2 16 steps (not converged)\n" in md and "| random init, 2 steps |" in md  # pooled, no "climbing"
    assert not (tmp_path / "scratch").exists()  # nothing ran
    png = (tmp_path / "results" / "detection_ladder.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "(detection_ladder.png)" in (tmp_path / "results" / "evidence.md").read_text()


def test_a_rung_that_cannot_finish_before_stop_by_is_not_started(tmp_path):
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    # the first rung (both fractions of the smoke job, 2000 s) has not converged: the next unit
    # (4 steps, one fraction) would take ~2000 s
    both = {**_res(20.0, 10.0, 25)["models"], **_res(20.0, 10.0, 50)["models"]}
    (res / "seed0_steps2.json").write_text(json.dumps({"models": both, "wall_s": 2000.0}))
    log = _notebook(tmp_path, "--config.seeds=0", "--config.budgets=2,4", "--config.stop_by_s=600")
    assert "the 4-step fine-tuning at 25% (estimated 2000 s) does not fit" in log
    assert not (tmp_path / "scratch").exists() and not (res / "seed0_steps4.json").exists()  # nothing ran
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]
    assert out["chosen_budget"]["pretrained@25%"] == {"0": {"steps": 2, "converged": False}}


def test_a_fraction_whose_models_converged_stops_climbing_and_the_others_go_on(tmp_path):
    # the smoke detection job fine-tunes at 25 and 50%: at 25% both models converged at 2 steps
    # (4 beats 2 by < 1 point), at 50% random init gained 6 points from 2 to 4 steps
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    for steps, (a, b) in {2: ((20.0, 10.0), (20.0, 10.0)), 4: ((20.5, 10.4), (20.2, 16.0))}.items():
        (res / f"seed0_steps{steps}_25pct.json").write_text(json.dumps({**_res(*a, 25), "wall_s": 10.0}))
        (res / f"seed0_steps{steps}_50pct.json").write_text(json.dumps({**_res(*b, 50), "wall_s": 10.0}))
    log = _notebook(tmp_path, "--config.seeds=0", "--config.budgets=2,4,8", "--config.stop_by_s=1")
    # only 50% asks for the 8-step unit (estimated 10 s * 8 / 4), and stop_by_s keeps it from running
    assert "the 8-step fine-tuning at 50% (estimated 20 s) does not fit" in log
    assert "at 25%" not in log and not (tmp_path / "scratch").exists()
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]["chosen_budget"]
    assert out["pretrained@25%"]["0"] == out["random_init@25%"]["0"] == {"steps": 2, "converged": True}
    assert out["pretrained@50%"]["0"] == {"steps": 2, "converged": True}
    assert out["random_init@50%"]["0"] == {"steps": 4, "converged": False}


def test_a_first_sitting_rung_file_is_read_as_each_fractions_unit(tmp_path):
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    both = {"models": {**_res(20.0, 10.0, 25)["models"], **_res(30.0, 12.0, 50)["models"]}}
    (res / "seed0_steps2.json").write_text(json.dumps(both))
    (res / "seed0_steps4_50pct.json").write_text(json.dumps(_res(30.5, 12.5, 50)))
    _notebook(tmp_path, "--config.run=False", "--config.seeds=0", "--config.budgets=2,4",
              "--config.tasks=detection,panoptic")
    out = json.loads((tmp_path / "results" / "summary.json").read_text())["tasks"]["detection"]
    assert out["chosen_budget"]["pretrained@25%"]["0"] == {"steps": 2, "converged": False}
    assert out["chosen_budget"]["random_init@50%"]["0"] == {"steps": 2, "converged": True}
    assert abs(out["cells"]["pretrained"]["mAP @ 50%"]["mean"] - 30.0) < 1e-9
    # a task with no result file yet gets a sentence, not an empty table
    assert "### panoptic\n\nNo fine-tuning of this task has finished yet." in \
        (tmp_path / "results" / "evidence.md").read_text()


def test_a_seeds_first_unit_is_estimated_from_another_seed_and_the_recorded_pretraining(tmp_path):
    # seed 0 ran the 2-step units (300 s each) after a 500 s pretraining from nothing; this
    # scratch holds no pretraining, so seed 1's first unit needs one: 300 + 500 s
    res = tmp_path / "results" / "detection"
    res.mkdir(parents=True)
    for frac in (25, 50):
        (res / f"seed0_steps2_{frac}pct.json").write_text(json.dumps({**_res(20.0, 10.0, frac), "wall_s": 300.0}))
    machine = {"cpu": "Test CPU", "isa": "AVX2", "isa_cap": "", "backend": "cpu", "jax": "0", "jaxlib": "0"}
    runs = [{"seed": 0, "steps": 200, "loss": 8.5, "resumed": False, "wall_s": 500.0, "cpu_s": 900.0, "machine": machine},
            {"seed": 0, "steps": 200, "loss": 8.5, "resumed": True, "wall_s": 5000.0, "cpu_s": 9.0, "machine": machine},
            {"seed": 1, "steps": 40, "stopped": True, "resumed": False, "wall_s": 9000.0, "cpu_s": 9.0,
             "machine": machine}]
    (res / "pretraining.json").write_text(json.dumps({"runs": runs}))
    log = _notebook(tmp_path, "--config.seeds=0,1", "--config.budgets=2,4", "--config.stop_by_s=700")
    # neither a resumed nor a stopped record is a pretraining's length; seed 0's next unit: 300 * 4 / 2 + 500
    assert "detection seed 0: the 4-step fine-tuning at 25% (estimated 1100 s) does not fit" in log
    assert "detection seed 1: the 2-step fine-tuning at 25% (estimated 800 s) does not fit" in log
    assert not (tmp_path / "scratch").exists()  # neither seed pretrained
    md = (tmp_path / "results" / "evidence.md").read_text()
    assert "- seed 0: 200 steps, final loss 8.5000, 8.3 min on Test CPU (AVX2;" in md
    assert "- seed 1: stopped by stop_by_s after step 40, 150.0 min on Test CPU (AVX2;" in md


def test_split_units_stop_at_stop_by_with_a_checkpoint_and_the_next_sitting_resumes_and_sums_them(tmp_path):
    # stop_by_s has passed before anything runs and split_min_s lets the first unit start anyway:
    # the seed's pretraining (6 smoke steps, checkpoints every 3) stops after its first step,
    # checkpointed there, recorded as stopped; no unit finishes
    split = ("--config.tasks=panoptic", "--config.seeds=0", "--config.fractions=25", "--config.split_units=True")
    passed = ("--config.stop_by_s=1e-6", "--config.split_min_s=-1e9")   # the deadline, before anything runs
    log = _notebook(tmp_path, *split, *passed, "--config.budgets=2")
    assert "panoptic seed 0: the 2-step fine-tuning at 25% (estimated 0 s) starts with" in log
    ckpts = tmp_path / "scratch" / "panoptic" / "pretrain_seed0" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir() if p.name.isdigit()) == ["1"]
    runs = json.loads((tmp_path / "results" / "panoptic" / "pretraining.json").read_text())["runs"]
    assert [(r["seed"], r["steps"], r["stopped"], r["resumed"]) for r in runs] == [(0, 1, True, False)]
    assert not list((tmp_path / "results" / "panoptic").glob("seed0_steps*.json"))
    assert not (tmp_path / "scratch" / "panoptic" / "pretrain_seed0" / "finished").exists()
    # the next sitting (no deadline) resumes the pretraining and finishes the unit; an earlier sitting of
    # the fine-tuning, as a stopped one leaves it in the unit's scratch, is summed into the result file
    earlier = {"wall_s": 1000.0, "cpu_s": 1500.0, "machine": {"cpu": "Earlier CPU"}}
    unit = tmp_path / "scratch" / "panoptic" / "seed0_steps2_25pct"
    unit.mkdir(parents=True)
    (unit / "stopped_sittings.json").write_text(json.dumps([earlier]))
    _notebook(tmp_path, *split, "--config.budgets=2")
    runs = json.loads((tmp_path / "results" / "panoptic" / "pretraining.json").read_text())["runs"]
    assert [(r["steps"], r.get("stopped", False), r["resumed"]) for r in runs] == [(1, True, False), (6, False, True)]
    res = json.loads((tmp_path / "results" / "panoptic" / "seed0_steps2_25pct.json").read_text())
    assert res["sittings"][0] == earlier and len(res["sittings"]) == 2
    assert res["wall_s"] == 1000.0 + res["sittings"][1]["wall_s"] > 1000.0
    assert res["cpu_s"] == 1500.0 + res["sittings"][1]["cpu_s"] > 1500.0
    assert {"pretrained@25%", "random_init@25%"} <= set(res["models"])
    # a unit that a sitting's deadline stops in its fine-tuning leaves its checkpoint and the sitting's
    # time in its scratch, and no result file
    _notebook(tmp_path, *split, *passed, "--config.budgets=2,4")
    runs = json.loads((tmp_path / "results" / "panoptic" / "pretraining.json").read_text())["runs"]
    assert [r["checked"] for r in runs[1:]] == [False, True]  # this sitting found the pretraining finished
    md = (tmp_path / "results" / "evidence.md").read_text()
    assert "6 steps, final loss " in md and " (resumed) on " in md and "; checked by 1 later sitting (" in md
    unit = tmp_path / "scratch" / "panoptic" / "seed0_steps4_25pct"
    sittings = json.loads((unit / "stopped_sittings.json").read_text())
    assert len(sittings) == 1 and sittings[0]["wall_s"] > 0
    ckpts = unit / "finetune" / "panoptic_pretrained_25" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir() if p.name.isdigit()) == ["1"]
    assert not (tmp_path / "results" / "panoptic" / "seed0_steps4_25pct.json").exists()
