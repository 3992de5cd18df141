# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The embedded ablation
#
# Which pretraining components help, on the embedded procedural scenes: each row of the paper's
# Table "ablation" (plus random init and the misalignment rows of Table "sensors") is pretrained
# and linear-probed on the nuScenes-like validation scenes, for several seeds; then each loss
# weight is swept around 1 with the full model (row g).
#
# Run as a script or open with jupytext:
#
#     ABLATION_SETTING=full python experiments/ablation.py       # smoke | quick | full | paper_scale
#
# smoke: what CI runs (one seed, a tiny model; checks that the notebook works). quick: 3 seeds,
# MinkUNet-18 x0.25, 40 steps (about 70 min on 2 cores). full: the same with 80 steps (the
# README's table, about 2 h on 2 cores). paper_scale: the main job's MinkUNet-34 x0.5 and data,
# 200 steps (about 6 h on 2 cores; for a GPU).
#     ABLATION_OUT=DIR ...                                         # default /tmp/largead_ablation_<setting>
#
# Rows already finished in ABLATION_OUT are read back, so a killed run resumes.

# %%
import json
import os
import time
from pathlib import Path

from largead_jax import ablation
from largead_jax.main import enable_compilation_cache

SETTING = os.environ.get("ABLATION_SETTING", "smoke")
OUT = Path(os.environ.get("ABLATION_OUT", f"/tmp/largead_ablation_{SETTING}"))
S = ablation.SETTINGS[SETTING]
DATA = OUT / "data"
enable_compilation_cache()
ablation.prepare_data(SETTING, DATA)  # every source, before any JAX computation (forked workers)
print(f"setting {SETTING}: seeds {S['seeds']}, {S['steps']} pretraining steps, {S['arch']} x{S['width']}; out {OUT}")

# %% [markdown]
# ## The component rows

# %%
t0 = time.perf_counter()
results = {}
for row in ablation.ROWS:
    for seed in S["seeds"]:
        cfg = ablation.row_config(row, SETTING, seed)
        r = ablation.run_row(cfg, OUT / "rows" / f"{row.replace(' ', '_')}_seed{seed}", DATA,
                             pretrained=ablation.ROWS[row][0] is not None)
        results.setdefault(row, []).append(r["miou"])
        print(f"{row:<22} seed {seed}: LP mIoU {r['miou']:.2f}  ({time.perf_counter() - t0:.0f} s so far)")
summary = ablation.summarise(results)
table = ablation.format_table(summary)
print(table)

# %% [markdown]
# ## Loss-weight sweep (row g, one seed)

# %%
sweep = {}
base = summary["(g) all+CDP"]["runs"][0]
for term in S["sweep_terms"]:
    sweep[term] = {1.0: base}
    for w in S["sweep"]:
        cfg = ablation.row_config("(g) all+CDP", SETTING, S["seeds"][0], {term: w})
        r = ablation.run_row(cfg, OUT / "sweep" / f"{term}_{w:g}", DATA)
        sweep[term][w] = r["miou"]
        print(f"weight {term} = {w:g}: LP mIoU {r['miou']:.2f}")

# %%
ablation.plot_sweep(sweep, OUT / "weight_sweep.png", f"embedded ablation, weight sweep ({SETTING})")

# %%
out = {"setting": SETTING, "seeds": list(S["seeds"]), "rows": summary,
       "sweep": {t: {str(w): v for w, v in p.items()} for t, p in sweep.items()},
       "paper_claim": "random < SLIC < VFM < VFM+STC+P2S < all",
       "ordering_holds": bool(summary["random"]["mean"] < summary["(a) SLIC"]["mean"]
                              < summary["(c) VFM-SAM"]["mean"] < summary["(f) VFM+STC+P2S"]["mean"]
                              < summary["(g) all+CDP"]["mean"]),
       "seconds": time.perf_counter() - t0}
(OUT / "ablation.json").write_text(json.dumps(out, indent=1))
(OUT / "ablation.md").write_text(table + "\n")
print(f"ordering random < SLIC < VFM < VFM+STC+P2S < all holds: {out['ordering_holds']}")
print(f"table: {OUT / 'ablation.md'}, plot: {OUT / 'weight_sweep.png'}, json: {OUT / 'ablation.json'}")
