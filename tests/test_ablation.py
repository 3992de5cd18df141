"""The ablation notebook runs end to end in its smoke setting (CI executes it here), its rows
switch what they name (configs/ablation.py), and its table / summary helpers do what they say."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from largead_jax import ablation
from largead_jax.common.cli import load_module

ROOT = Path(__file__).parents[1]
NOTEBOOK = ROOT / "experiments" / "ablation.py"
RUN_CONFIG = ROOT / "configs" / "ablation_run.py"


def _configs():
    return load_module(ROOT / "configs" / "ablation.py")


def test_summary_table_and_paired_interval_by_hand():
    s = ablation.summarise({"random": [10.0, 12.0, 14.0], "(a) SLIC": [20.0]})
    assert s["random"] == {"mean": 12.0, "std": 2.0, "n": 3, "runs": [10.0, 12.0, 14.0]}
    assert s["(a) SLIC"]["std"] == 0.0
    # differences 1, 2, 3: mean 2, sd 1, t(0.975, 2) = 4.3027 -> half width 4.3027 / sqrt(3) = 2.4841
    d = ablation.paired_difference({0: 11.0, 1: 12.0, 2: 13.0, 3: 99.0}, {0: 10.0, 1: 10.0, 2: 10.0})
    assert d["n"] == 3 and abs(d["mean"] - 2.0) < 1e-12 and abs(d["hi"] - 2.0 - 2.48414) < 1e-4
    assert ablation.paired_difference({0: 1.0}, {0: 2.0}) is None
    cells = ablation.table_cells({"a": {"lp_N": {0: 10.0, 1: 12.0}}, "f": {"lp_N": {0: 11.0, 1: 14.0}}}, "a")
    assert cells["a"]["lp_N"]["diff"] is None and cells["f"]["lp_N"]["diff"]["mean"] == 1.5
    t = ablation.format_table(cells, ["lp_N", "ft_N"], {"a": "(a) SLIC"}, "(a) SLIC").splitlines()
    assert t[2].startswith("| (a) SLIC | 11.00 ± 1.41 (n=2) |") and "Δ +1.50" in t[3]
    one = ablation.table_cells({"a": {"lp_N": {0: 10.0}}}, "a")
    assert ablation.format_table(one, ["lp_N"], {}).splitlines()[2] == "| a | 10.00 (n=1) |"


def test_per_seed_table_lists_every_run_with_gaps_where_a_seed_has_not_run():
    runs = {"a": {"lp_N": {0: 35.621, 2: 34.37}, "ft_N": {0: 38.25}}, "b": {"lp_N": {1: 50.666}}, "r": {"ft_N": {0: 1.0}}}
    t = ablation.per_seed_table(runs, "lp_N", {"a": "(a) SLIC"}).splitlines()
    assert t == ["| row | seed 0 | seed 1 | seed 2 |", "|---|---|---|---|",
                 "| (a) SLIC | 35.62 |  | 34.37 |", "| b |  | 50.67 |  |"]  # r has no lp_N: no line
    assert ablation.per_seed_table(runs, "lp_K", {}) == ""


def test_orderings_pair_by_seed_and_give_a_verdict_by_hand():
    runs = {"a": {"lp_N": {0: 10.0, 1: 10.0, 2: 10.0}}, "b": {"lp_N": {0: 11.0, 1: 12.0, 2: 13.0}},
            "c": {"lp_N": {0: 9.0, 1: 8.0, 2: 7.0}}, "d": {"lp_N": {0: 12.0, 1: 7.0, 2: 11.0}},
            "e": {"lp_N": {1: 15.0}}}
    pairs = (("a", "b", 1.0), ("a", "c", 2.0), ("a", "d", None), ("a", "e", 0.5), ("a", "g", 3.0))
    checks = ablation.orderings(runs, pairs, "lp_N")
    # b - a = 1, 2, 3: mean 2, interval 2 +- 2.484 -> [-0.48, 4.48] spans 0; c - a = -1, -2, -3: the same
    # mirrored; d - a = 2, -3, 1: mean 0; e: one common seed (difference 5); g: never run
    assert [c["verdict"] for c in checks] == ["undecided", "undecided", "undecided", "one seed", "not run"]
    assert abs(checks[0]["diff"]["mean"] - 2.0) < 1e-12 and abs(checks[1]["diff"]["hi"] + 2.0 - 2.48414) < 1e-4
    assert checks[3]["single"] == 5.0 and checks[3]["diff"] is None
    # differences 2, 2.1, 1.9: the interval 2 +- 0.248 lies above 0 (and below 0 when mirrored)
    tight = {"a": {"lp_N": {0: 0.0, 1: 0.0, 2: 0.0}}, "b": {"lp_N": {0: 2.0, 1: 2.1, 2: 1.9}}}
    up, down = ablation.orderings(tight, (("a", "b", 1.0), ("b", "a", -1.0)), "lp_N")
    assert (up["verdict"], down["verdict"]) == ("reproduced", "reversed")
    text = ablation.format_orderings(checks, {"a": "(a) SLIC"}, "lp_N").splitlines()
    assert text[2] == "| (a) SLIC < b | +1.00 | +2.00 [-0.48, +4.48] | 3 | undecided |"
    assert text[4].startswith("| (a) SLIC < d | - |") and text[5] == "| (a) SLIC < e | +0.50 | +5.00 | 1 | one seed |"
    assert text[6] == "| (a) SLIC < g | +3.00 |  | 0 | not run |"
    # the config's orderings name rows of its table
    cfg = _configs()
    for table, by_col in cfg.ORDERINGS.items():
        assert set(by_col) <= set(f"{k}_{t}" for k, t in cfg.EVALS[table])
        derived = cfg.DROPS.get(table, {})
        assert all(r in cfg.TABLES[table] for pair in derived.items() for r in pair)
        known = set(cfg.TABLES[table]) | {f"drop_{r}" for r in derived}
        assert all(lo in known and hi in known for pairs in by_col.values() for lo, hi, _ in pairs)


def test_drops_are_each_rows_loss_below_its_reference_per_seed_by_hand():
    runs = {"f_0": {"lp_N": {0: 50.0, 1: 52.0, 2: 48.0}}, "f_10": {"lp_N": {0: 49.0, 1: 50.5}},
            "p_0": {"lp_N": {0: 30.0, 1: 31.0, 2: 29.0}}, "p_10": {"lp_N": {0: 27.0, 1: 28.0, 2: 26.5}},
            "q_10": {"lp_N": {3: 1.0}}}
    d = ablation.drops(runs, {"f_10": "f_0", "p_10": "p_0", "q_10": "q_0", "z_1": "f_0"})
    # f: 50 - 49, 52 - 50.5 (seed 2 has no f_10); p: 3, 3, 2.5; q_10's reference never ran, z_1 never ran
    assert d == {"drop_f_10": {"lp_N": {0: 1.0, 1: 1.5}}, "drop_p_10": {"lp_N": {0: 3.0, 1: 3.0, 2: 2.5}}}
    # PPKT-like p falls 2 and 1.5 more than f on the two seeds both have: mean 1.75, interval 1.75 +- 3.177
    (check,) = ablation.orderings(d, (("drop_f_10", "drop_p_10", None),), "lp_N")
    assert check["diff"]["n"] == 2 and abs(check["diff"]["mean"] - 1.75) < 1e-12
    assert abs(check["diff"]["hi"] - (1.75 + 12.7062 * 0.25)) < 1e-3 and check["verdict"] == "undecided"


def test_term_balance_averages_norms_shares_and_gaps_by_hand():
    def rec(step, v, t, rows, loss):
        return {"step": step, "grad_norm/vfm": v, "grad_norm/tmp": t, "vfm_rows": rows, "loss_vfm": loss}

    files = {"b": [{"pretrain": {"records": [rec(10, 1.0, 3.0, 100.0, 4.0), rec(20, 2.0, 2.0, 100.0, 3.0)]}},
                   {"pretrain": {"records": [rec(10, 3.0, 1.0, 50.0, 2.0)]}}],
             "random": [{"evals": {}}]}
    b = ablation.term_balance(files)
    assert set(b) == {"b"} and b["b"]["seeds"] == 2
    assert b["b"]["grad_norm"] == {"vfm": 2.0, "tmp": 2.0}
    assert abs(b["b"]["vfm_share"] - (0.25 + 0.5 + 0.75) / 3) < 1e-12
    # gap per seed from the run's last 20%: seed 0 keeps step 20 (ln 100 - 3), seed 1 its one step (ln 50 - 2)
    assert abs(b["b"]["vfm_gap"] - ((np.log(100) - 3) + (np.log(50) - 2)) / 2) < 1e-12
    assert abs(b["b"]["vfm_rows"] - 250 / 3) < 1e-12
    t = ablation.term_balance_table(b, {"b": "(b)"}).splitlines()
    assert t[0].startswith("| row | seeds | \\|g_vfm\\| | \\|g_tmp\\| |") and t[2].startswith("| (b) | 2 | 2.00 | 2.00 | 0.50 |")


def test_rows_switch_what_they_name_and_share_the_protocol():
    cfg = _configs()
    g = cfg.get_config("setting=full,table=ablation,row=g")
    assert [k for k, s in sorted(g.data.sources.items()) if s.share > 0] == ["K", "N", "W"]
    assert all(g.loss[k].enabled for k in ("vfm", "tmp", "p2s", "cdp")) and g.pretrain.batch_size == 6
    f = cfg.get_config("setting=full,table=ablation,row=f,seed=3")
    a = cfg.get_config("setting=full,table=ablation,row=a")
    assert a.pretrain.superpixel_kind == "slic" and not any(a.loss[k].enabled for k in ("tmp", "p2s", "cdp", "ppkt"))
    assert f.seed == 3 and [k for k, s in f.data.sources.items() if s.share > 0] == ["N"]
    # one protocol: every row draws temporal pairs, crops the same way, sees one N pair per step
    for c in (a, f, g):
        assert c.pretrain.temporal_pairs and c.pretrain.crop == "spatial" and c.pretrain.mixing == "fixed"
        assert (c.pretrain.steps, c.pretrain.max_points_per_scan, c.pretrain.cameras_per_scan) == (800, 12000, 1)
        assert c.pretrain.batch_size * c.data.sources.N.share / sum(s.share for s in c.data.sources.values()) == 2
    p = cfg.get_config("setting=full,table=sensors,row=ppkt_5")
    assert p.loss.ppkt.enabled and not p.loss.vfm.enabled and p.pretrain.misalignment_percent == 5.0
    w = cfg.get_config("setting=full,table=sweep,row=p2s_0.25")
    assert w.loss.p2s.weight == 0.25 and w.loss.tmp.weight == 1.0
    # rows that are the same pretraining share one run
    assert ablation.run_key(f) != ablation.run_key(cfg.get_config("setting=full,table=ablation,row=f,seed=2"))
    assert ablation.run_key(cfg.get_config("setting=full,table=sources,row=N,seed=3")) == ablation.run_key(f)
    # bookkeeping and the downstream target do not make another run; what is trained or evaluated does
    for key, value in (("pretrain.checkpoint_every", 7), ("finetune.checkpoint_every", 3), ("probe.source", "K"),
                       ("pretrain.loader_workers", 2), ("data.dataset_dir", "/elsewhere")):
        other = f.copy_and_resolve_references()
        other.update_from_flattened_dict({key: value})
        assert ablation.run_key(other) == ablation.run_key(f), key
    for key, value in (("loss.tmp.weight", 0.5), ("finetune.steps", 7), ("probe.steps", 9), ("pretrain.steps", 10)):
        other = f.copy_and_resolve_references()
        other.update_from_flattened_dict({key: value})
        assert ablation.run_key(other) != ablation.run_key(f), key
    # the L_cdp controls: (g)'s sources and batch without the term, one run for both tables
    g, ctl = cfg.get_config("setting=full,table=ablation,row=g"), cfg.get_config("setting=full,table=ablation,row=f_nkw")
    assert g.loss.cdp.enabled and not ctl.loss.cdp.enabled and ctl.pretrain.batch_size == g.pretrain.batch_size == 6
    assert {k: v.share for k, v in ctl.data.sources.items()} == {"N": 1.0, "K": 1.0, "W": 1.0}
    assert ablation.run_key(ctl) == ablation.run_key(cfg.get_config("setting=full,table=sources,row=NKW_nocdp"))
    # the two random rows share one run directory, so only random init is fine-tuned
    rnd, rbn = (cfg.get_config(f"setting=full,table=ablation,row={r},seed=1") for r in ("random", "random_bn"))
    assert ablation.run_key(rnd) == ablation.run_key(rbn)
    assert cfg.evals("full", "ablation", "random_bn") == (("lp", "N"),)
    assert cfg.evals("full", "ablation", "random", 0) == cfg.evals("full", "ablation", "a", 2) == cfg.EVALS["ablation"]
    # few-shot fine-tuning in Table "ablation" only for its four rows (and random init) at seeds 0-2
    assert cfg.evals("full", "ablation", "a", 3) == cfg.evals("full", "ablation", "b", 0) == (("lp", "N"),)
    assert cfg.evals("full", "sources", "NK", 0) == cfg.EVALS["sources"]


def _notebook(tmp_path, *flags, timeout=1500):
    env = dict(os.environ, LARGEAD_JAX_CACHE=str(tmp_path / "xla"))
    args = [sys.executable, str(NOTEBOOK), f"--config={RUN_CONFIG}:smoke", f"--config.results={tmp_path / 'results'}",
            f"--config.scratch={tmp_path / 'scratch'}", *flags]
    return subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout)


def _run_notebook(tmp_path, *flags, timeout=1500):
    r = _notebook(tmp_path, *flags, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads((tmp_path / "results" / "ablation.json").read_text())


def test_notebook_runs_table_ablation_and_the_sweep_and_resumes_by_seed(tmp_path):
    """Table "ablation" (a multi-source row with two evaluations) and the sweep that reads (g)'s
    files; every table at once is the slow test below (CI time)."""
    out = _run_notebook(tmp_path, "--config.tables=ablation,sweep")
    cfg = _configs()
    assert set(out["tables"]) == {"ablation", "sweep"}
    assert set(out["tables"]["ablation"]) == set(cfg.SETTINGS["smoke"]["rows"]["ablation"])
    assert all(0 <= v["mean"] <= 100 for cols in out["tables"]["ablation"].values() for v in cols.values())
    assert set(out["tables"]["ablation"]["g"]) == {"lp_N", "ft_K"}
    assert out["cpu_s_all_runs"] > 0 and (tmp_path / "results" / "weight_sweep.png").stat().st_size > 1000
    md = (tmp_path / "results" / "ablation.md").read_text()
    assert "Δ: paired difference" in md and "| (f) VFM+STC+P2S < (g) all+CDP | +1.18 |  | 0 | not run |" in md
    g = json.loads((tmp_path / "results" / "ablation" / "g_seed0.json").read_text())
    rec = g["pretrain"]["records"]
    assert rec and all("vfm_rows" in r and "loss_vfm" in r and "pairs/shared_fraction" in r for r in rec)
    from largead_jax.common.machine import describe, machine
    here = describe(machine())  # every run of this sitting names this machine, pretraining and evaluations
    assert describe(g["pretrain"]["machine"]) == here and all(describe(e["machine"]) == here for e in g["evals"].values())
    assert f"Machines (the one that finished each pretraining):\n\n- {here}: " in md
    # a sitting restricted to another seed runs nothing of seed 0: neither g's run (removed here)
    # nor any other (their files are untouched), and its tables still hold seed 0's finished runs
    (tmp_path / "results" / "ablation" / "g_seed0.json").unlink()
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "results").glob("*/*.json")}
    tables = _run_notebook(tmp_path, "--config.tables=ablation,sweep", "--config.seeds=7", timeout=600)["tables"]
    assert not (tmp_path / "results" / "ablation" / "g_seed0.json").exists()
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "results").glob("*/*.json")} == before
    assert "g" not in tables["ablation"]
    assert tables["ablation"] == {k: v for k, v in out["tables"]["ablation"].items() if k != "g"}
    # a sitting restricted to g while another process holds g's run folder: g is skipped (named,
    # counted, no file written), nothing else runs, and the sitting ends normally
    c = _configs().get_config("setting=smoke,table=ablation,row=g,seed=0")
    c.data.dataset_dir = str(tmp_path / "scratch" / "data")
    work = tmp_path / "scratch" / "runs" / ablation.run_key(c)
    with subprocess.Popen([sys.executable, "-c", "import time\nfrom largead_jax.common.lock import hold\n"
                           f"with hold({str(work)!r}):\n    print('held', flush=True); time.sleep(600)"],
                          stdout=subprocess.PIPE, text=True) as holder:
        try:
            assert holder.stdout.readline().strip() == "held"
            r = _notebook(tmp_path, "--config.tables=ablation", "--config.rows=g", timeout=600)
        finally:
            holder.kill()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "g          seed 0: skipped, " in r.stdout
    assert "skipped, held by another sitting (1): ablation/g/seed 0" in r.stdout
    assert not (tmp_path / "results" / "ablation" / "g_seed0.json").exists()
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "results").glob("*/*.json")} == before
    # a row no selected table has: refused before anything runs
    r = _notebook(tmp_path, "--config.tables=ablation", "--config.rows=g,zz", timeout=300)
    assert r.returncode != 0 and "--config.rows=g,zz: not rows of the tables ['ablation']" in r.stderr


@pytest.mark.slow  # every table of the smoke setting: 250 s on 2 cores
def test_notebook_runs_every_table_in_its_smoke_setting(tmp_path):
    out = _run_notebook(tmp_path)
    cfg = _configs()
    assert set(out["tables"]) == set(cfg.TABLES)
    for table, rows in cfg.SETTINGS["smoke"]["rows"].items():
        assert set(out["tables"][table]) == set(rows), table
    assert out["budget"]["chosen"] == 80 and (tmp_path / "results" / "budget_curve.png").stat().st_size > 1000
    rec = json.loads((tmp_path / "results" / "budget" / "a_80_seed0.json").read_text())["pretrain"]["records"]
    assert rec and all("vfm_rows" in r and "loss_vfm" in r for r in rec)


def test_a_run_whose_evaluations_are_on_disk_runs_nothing(tmp_path):
    """run_row reads a finished result file back and returns it: no preparation, no pretraining
    (the scratch folder stays empty), the file untouched."""
    path = tmp_path / "r.json"
    done = {"evals": {"lp_N": {"miou": 20.0}, "ft_K": {"miou": 10.0}}, "cpu_s": 1.0, "wall_s": 1.0}
    path.write_text(json.dumps(done))
    t = path.stat().st_mtime_ns
    cfg = _configs()
    got = ablation.run_row(cfg.get_config("setting=smoke,table=ablation,row=g"), tmp_path / "scratch", tmp_path / "data",
                           (("lp", "N"), ("ft", "K")), path, cfg.FRACTION_MODE)
    assert got == done and path.stat().st_mtime_ns == t and not (tmp_path / "scratch").exists()


def test_sweep_series_puts_the_reference_at_weight_one_and_gives_its_spread():
    runs = {"tmp_0.25": {"lp_N": {0: 20.0, 1: 9.0}}, "tmp_4": {"lp_N": {0: 18.0}}, "cdp_4": {"lp_N": {1: 5.0}}}
    curves, spread = ablation.sweep_series(runs, {0: 22.0, 1: 24.0, 2: 26.0}, seed=0)
    assert curves == {"tmp": {0.25: 20.0, 4.0: 18.0, 1.0: 22.0}}  # cdp has no run of seed 0
    assert spread == (24.0, 2.0, 3)  # mean and sample sd of 22, 24, 26
    curves, spread = ablation.sweep_series(runs, {1: 7.0}, seed=0)
    assert curves == {"tmp": {0.25: 20.0, 4.0: 18.0}} and spread is None


def test_budget_rule_curves_and_the_vfm_gap_by_hand():
    per_seed = {"random": {"lp_N": {0: 10.0, 1: 12.0}},
                "a_80": {"lp_N": {0: 14.0, 1: 16.0}}, "a_200": {"lp_N": {0: 17.0, 1: 19.0}},
                "a_400": {"lp_N": {0: 18.5, 1: 19.5}}, "a_800": {"lp_N": {0: 19.0, 1: 20.0}}}
    gaps = {"a_80": {0: 0.5, 1: 0.7}, "a_200": {0: 1.0, 1: None}}
    curves = ablation.budget_curves(per_seed, gaps)
    assert list(curves) == ["a"] and list(curves["a"]) == [80, 200, 400, 800]  # random init has no budget
    assert curves["a"][80]["lp"]["mean"] == 15.0 and abs(curves["a"][80]["gap"]["mean"] - 0.6) < 1e-12
    assert curves["a"][200]["gap"]["n"] == 1 and curves["a"][400]["gap"] is None
    # 80 -> 200 gains 3 (> 1), 200 -> 400 gains 1.0 (within 1): the budget is 200
    assert ablation.chosen_budget(curves["a"]) == 200
    assert ablation.chosen_budget({80: {"lp": {"mean": 1.0}}, 200: {"lp": {"mean": 5.0}}}) == 200  # none within: last
    recs = [{"step": s, "loss_vfm": 4.0, "vfm_rows": 100.0} for s in (10, 20, 30, 40, 50, 60, 70, 80, 90, 100)]
    recs[-1] = {"step": 100, "loss_vfm": 3.0, "vfm_rows": 50.0}
    # the last 20% of the run: steps 80, 90, 100
    want = np.mean([np.log(100) - 4, np.log(100) - 4, np.log(50) - 3])
    assert abs(ablation.vfm_gap(recs) - want) < 1e-12
    assert ablation.vfm_gap([{"step": 1, "loss": 2.0}]) is None


def test_downstream_stopping_rule_by_hand():
    # 100 -> 200 gains 4 (not converged), 200 -> 400 gains 0.5 (< 1): 200 steps, converged
    assert ablation.converged_budget({400: 30.5, 100: 26.0, 200: 30.0}) == (200, True)
    assert ablation.converged_budget({100: 26.0, 200: 25.0}) == (100, True)   # a drop counts as converged
    assert ablation.converged_budget({100: 20.0, 200: 22.0, 400: 24.0}) == (400, False)  # still rising: the cap
    assert ablation.converged_budget({100: 20.0}) == (100, False) and ablation.converged_budget({}) == (None, False)
    assert ablation.converged_budget({100: 20.0, 200: 20.9}, within=0.5) == (200, False)


def test_per_class_table_averages_each_class_over_seeds():
    files = {"a": [{"evals": {"lp_N": {"per_class_iou": {"road": 0.5, "car": None}}}},
                   {"evals": {"lp_N": {"per_class_iou": {"road": 0.7, "car": 0.2}}}}],
             "b": [{"evals": {"ft_N": {}}}]}  # no LP: left out
    text = ablation.per_class_table(files, "lp_N", {"a": "(a) SLIC"})
    assert text.splitlines()[0] == "| row | n | road | car |"
    assert text.splitlines()[2] == "| (a) SLIC | 2 | 60.0 | 20.0 |"  # car: its one seed with a value
    assert len(text.splitlines()) == 3


def test_per_class_heat_map_draws_the_per_class_means(tmp_path):
    import math

    from largead_jax.viz.curves import plot_per_class

    files = {"a": [{"evals": {"lp_N": {"per_class_iou": {"road": 0.5, "car": None}}}}],
             "b": [{"evals": {"lp_N": {"per_class_iou": {"road": 0.25, "car": 0.75}}}},
                   {"evals": {"lp_N": {"per_class_iou": {"road": 0.75, "car": 0.25}}}}]}
    classes, rows = ablation.per_class_means(files, "lp_N")
    assert classes == ["road", "car"] and rows["b"] == (2, [50.0, 50.0])
    assert rows["a"][0] == 1 and rows["a"][1][0] == 50.0 and math.isnan(rows["a"][1][1])  # no seed scored car
    out = plot_per_class(classes, rows, tmp_path / "pc.png", "t", {"a": "(a) SLIC"})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no per-class scores"):
        plot_per_class([], {}, tmp_path / "x.png", "t")


def test_orderings_picture_draws_what_has_runs(tmp_path):
    from largead_jax.viz.curves import plot_orderings

    runs = {"a": {"lp_N": {0: 10.0, 1: 11.0}}, "b": {"lp_N": {0: 12.0, 1: 14.0}}}
    checks = ablation.orderings(runs, (("a", "b", 1.0), ("a", "z", 2.0)), "lp_N")
    out = plot_orderings(checks, tmp_path / "o.png", "t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no ordering has a run"):
        plot_orderings(checks[1:], tmp_path / "x.png", "t")


def test_machine_record_reads_cpuinfo_and_the_isa_cap_and_groups_runs_by_hand():
    from largead_jax.common.machine import cpu_info, describe, isa_cap, machine

    text = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.60GHz\nflags\t\t: fpu sse4_2 avx avx2 fma\n"
    assert cpu_info(text) == ("Intel(R) Xeon(R) Processor @ 2.60GHz", "avx2")
    assert cpu_info(text.replace(" avx2", " avx2 avx512f")) == ("Intel(R) Xeon(R) Processor @ 2.60GHz", "avx512f")
    assert cpu_info("") == ("", "")
    assert isa_cap("--xla_force_host_platform_device_count=2 --xla_cpu_max_isa=AVX2") == "AVX2" and isa_cap("") == ""
    m = machine()
    assert set(m) == {"cpu", "isa", "isa_cap", "backend", "jax", "jaxlib"} and m["backend"] == "cpu" and m["jax"]
    a = {"cpu": "A", "isa": "avx2", "isa_cap": "", "backend": "cpu", "jax": "1", "jaxlib": "1"}
    b = {**a, "isa_cap": "AVX"}
    runs = {"N seed 0": {"pretrain": {"machine": a}, "evals": {"lp_N": {"machine": b}}},  # the pretraining's machine
            "K seed 0": {"pretrain": {"machine": b}, "evals": {}},
            "random seed 0": {"evals": {"lp_N": {"miou": 1.0, "machine": a}}},  # no pretraining: its evaluation's
            "W seed 0": {"pretrain": {}, "evals": {"lp_N": {"miou": 1.0}}}}  # before the record
    assert ablation.runs_by_machine(runs) == {"A (avx2; cpu, jax 1, jaxlib 1)": ["N seed 0", "random seed 0"],
                                              "A (avx2, XLA capped at AVX; cpu, jax 1, jaxlib 1)": ["K seed 0"],
                                              "not recorded": ["W seed 0"]}
    assert describe(None) == "not recorded"
