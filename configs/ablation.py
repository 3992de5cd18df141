"""The embedded ablation: one pretraining run per config, and the tables its runs fill.

    python -m largead_jax.main --config configs/ablation.py:setting=full,table=ablation,row=f,seed=1 --workdir DIR
    python experiments/ablation.py --config configs/ablation_run.py:full        # every table, row and seed, resumable

Tables (the paper's, on the three embedded sources N = nuscenes_like, K = kitti_like, W = waymo_like):
- "ablation": random init (and random init with batch norm re-estimated), (a) SLIC, (b) SLIC + STC,
  (c) VFM (SAM-like and SEEM-like), (d) VFM + STC, (e) VFM + P2S, (f) VFM + STC + P2S, all pretrained
  on N; (g) = (f) + CDP, pretrained on N, K and W. Columns: LP on N (every row, 5 seeds) and
  few-shot fine-tuning on N (random init, (a), (c) SAM, (f), (g), 3 seeds).
- "sources": the full model pretrained on N, K, W, N+K, N+W, K+W, N+K+W (L_cdp when two sources
  meet), LP on each of the three (the 80-step protocol also fine-tuned few-shot on each).
- Controls of L_cdp: "(f) on N+K+W, no CDP" (Table "ablation") and "N+K+W, no CDP" (Table
  "sources"): the scans of (g) / N+K+W without the term. L_cdp pools superpoints by the simulated
  SEEM's classes, which are the renderer's ground-truth classes passed through a confusion table
  (superpixels/simulated_vfm.py): a gain from it may be label signal, which these rows separate
  from the gain of more sources and scans.
- "sensors": (f) and PPKT (point-wise) under 0 / 1 / 5 / 10% camera-LiDAR misalignment, LP on N
  (the 80-step protocol also fine-tuned few-shot on N).
- "sweep": each loss weight of (g) at 0.25 and 4 (the others at 1), LP on N, one seed.
- "budget": how long pretraining must run: random init, (a) SLIC and (c) SAM at 80, 200, 400
  and 800 pretraining steps (rows a_<steps>, c_sam_<steps>), LP on N, 3 seeds. The result
  files keep the logged pretraining records, so the end-of-run L_vfm gap below chance
  (ln vfm_rows - L_vfm) is read from them.

The probe of the full setting trains to its plateau (defaults.py, probe: checked every 100 steps,
stopped after 2 checks without a 1e-3 relative gain); its cap of 20000 steps is a guard that the
80-step protocol's 2000 was not (every random-init probe stopped there): each LP result says how
many steps its probe took.

What every row shares (the protocol, fixed before the first full run): the same per-scan
settings (one camera of 192 x 320, spatial crops of 12k points, temporal pairs in every batch
whatever the losses), the same steps, and one pair of the probed source N per batch; a row that
adds sources (CDP, the sources table) adds one pair of each on top ("fixed" mixing).
Arguments: setting (smoke | full), table, row, seed, weight_<term> (the sweep).
"""
from largead_jax.defaults import base_config, parse_arg, synthetic_source

PROFILES = {"N": "nuscenes_like", "K": "kitti_like", "W": "waymo_like"}

# row -> (superpixels or None = random init, STC, P2S, CDP, PPKT, misalignment %, pretraining sources)
_F = ("sam", True, True, False, False, 0.0, "N")
TABLES = {
    "ablation": {
        "random": (None, False, False, False, False, 0.0, "N"),
        "random_bn": (None, False, False, False, False, 0.0, "N"),
        "a": ("slic", False, False, False, False, 0.0, "N"),
        "b": ("slic", True, False, False, False, 0.0, "N"),
        "c_sam": ("sam", False, False, False, False, 0.0, "N"),
        "c_seem": ("seem", False, False, False, False, 0.0, "N"),
        "d": ("sam", True, False, False, False, 0.0, "N"),
        "e": ("sam", False, True, False, False, 0.0, "N"),
        "f": _F,
        "g": ("sam", True, True, True, False, 0.0, "NKW"),
        # control of L_cdp: (g)'s sources and scans without it, so (f) -> (g) splits into data and L_cdp
        "f_nkw": ("sam", True, True, False, False, 0.0, "NKW"),
    },
    "sources": {**{s: ("sam", True, True, len(s) > 1, False, 0.0, s) for s in ("N", "K", "W", "NK", "NW", "KW", "NKW")},
                "NKW_nocdp": ("sam", True, True, False, False, 0.0, "NKW")},
    "sensors": {**{f"f_{p}": _F[:5] + (float(p), "N") for p in (0, 1, 5, 10)},
                **{f"ppkt_{p}": (None, False, False, False, True, float(p), "N") for p in (0, 1, 5, 10)}},
    "sweep": {f"{t}_{w:g}": ("sam", True, True, True, False, 0.0, "NKW") for t in ("tmp", "p2s", "cdp")
              for w in (0.25, 4.0)},
}
BUDGETS = (80, 200, 400, 800)
TABLES["budget"] = {"random": TABLES["ablation"]["random"],
                    **{f"{r}_{n}": TABLES["ablation"][r] for r in ("a", "c_sam") for n in BUDGETS}}
NAMES = {"random": "random init", "random_bn": "random init, BN re-estimated", "a": "(a) SLIC", "b": "(b) SLIC+STC",
         "c_sam": "(c) VFM (SAM)", "c_seem": "(c) VFM (SEEM)", "d": "(d) VFM+STC", "e": "(e) VFM+P2S",
         "f": "(f) VFM+STC+P2S", "g": "(g) all+CDP",
         "f_nkw": "(f) on N+K+W, no CDP", "NKW_nocdp": "N+K+W, no CDP"}
# The paper's orderings, per table and column: (lower row, higher row, the paper's difference in
# mIoU). Table "ablation" (nuScenes LP): the paper's rows (a)-(g) from its Table "ablation"; its (c)
# and (d)-(g) use SEEM, ours SAM (and SEEM as a second (c)), so the SAM / SEEM steps from (a) take
# its Table "foundation_models" (SLidR's framework: SLIC 38.80, SAM 41.49, SEEM 43.00; random
# 8.10). Table "sources" (LP on each target): each single source below its pairs that add one, and
# each pair below N+K+W, from the paper's Table "sources". A None is a control of L_cdp (no paper
# value): (f) -> (g) split into more data and the term. Table "sensors": each method's drop at p%
# misalignment below itself at 0% (DROPS), PPKT's larger than (f)'s: the paper says so in words
# (Sec. "Robustness to Sensor Misalignment"); its table has no 0% run and its LP ("CL") column is the
# unperturbed one at every level, so no paper value (None).
ORDERINGS = {
    "ablation": {"lp_N": (("random", "a", 30.70), ("a", "b", 1.65), ("a", "c_sam", 2.69), ("a", "c_seem", 4.20),
                          ("c_sam", "c_seem", 1.51), ("b", "d", 3.56), ("c_sam", "d", 1.01), ("c_sam", "e", 0.35),
                          ("d", "f", 0.94), ("e", "f", 1.60), ("f", "g", 1.18),
                          ("f", "f_nkw", None), ("f_nkw", "g", None)),
                 # few-shot fine-tuning at 10% (the paper's nuScenes 10% column; random 56.15, SLIC 59.84,
                 # SAM 61.74 from Table "foundation_models", (f) 62.97 and (g) 63.74 from Table "ablation")
                 "ft_N": (("random", "a", 3.69), ("a", "c_sam", 1.90), ("c_sam", "f", 1.23), ("f", "g", 0.77))},
    "sources": {"lp_N": (("N", "NK", 0.60), ("N", "NW", 0.83), ("NK", "NKW", 0.65), ("NW", "NKW", 0.42),
                         ("NKW_nocdp", "NKW", None)),
                "lp_K": (("K", "NK", 0.63), ("K", "KW", 1.21), ("NK", "NKW", 1.68), ("KW", "NKW", 1.10),
                         ("NKW_nocdp", "NKW", None)),
                "lp_W": (("W", "NW", 1.19), ("W", "KW", 0.84), ("NW", "NKW", 0.28), ("KW", "NKW", 0.63),
                         ("NKW_nocdp", "NKW", None))},
    "sensors": {"lp_N": tuple((f"drop_f_{p}", f"drop_ppkt_{p}", None) for p in (1, 5, 10))},
}
# derived rows per table (ablation.drops): row -> the row it falls from
DROPS = {"sensors": {f"{m}_{p}": f"{m}_0" for m in ("f", "ppkt") for p in (1, 5, 10)}}
NAMES.update({f"drop_{m}_{p}": f"{name}'s drop at {p}%" for m, name in (("f", "(f)"), ("ppkt", "PPKT"))
              for p in (1, 5, 10)})
# evaluations per table: (kind, target source)
# ("sources" and "sensors": LP only at the 800-step protocol, as the plan says; the 80-step
# protocol also fine-tuned, docs/ablation/full_80step_protocol)
EVALS = {"ablation": (("lp", "N"), ("ft", "N")),
         "sources": tuple(("lp", s) for s in "NKW"),
         "sensors": (("lp", "N"),),
         "sweep": (("lp", "N"),), "budget": (("lp", "N"),)}
FRACTION_MODE = {"N": "scenes", "K": "scans", "W": "scenes"}  # nuScenes / SemanticKITTI / Waymo protocols

SETTINGS = {
    # CI: the smallest model and data; checks that the notebook runs, its numbers mean nothing
    "smoke": dict(seeds={"ablation": (0,), "sources": (0,), "sensors": (0,), "sweep": (0,), "budget": (0,)},
                  rows={"ablation": ("random_bn", "g"), "sources": ("NKW",), "sensors": ("ppkt_1",),
                        "sweep": ("tmp_0.25",), "budget": ("a_80",)},
                  steps=2, arch="minkunet18", width=0.125, scenes=(2, 1, 3), points=3000, image_hw=(48, 80),
                  buckets=(16384, 32768), finetune_steps=2, probe_steps=60, fraction=50.0,
                  # one evaluation of each kind, to keep CI short
                  evals={"ablation": (("lp", "N"), ("ft", "K")), "sources": (("lp", "K"),), "sensors": (("lp", "N"),),
                         "sweep": (("lp", "N"),), "budget": (("lp", "N"),)}),
    # the tables of docs/results/ablation.md: 5 seeds for "ablation", 3 for the others
    "full": dict(seeds={"ablation": (0, 1, 2, 3, 4), "sources": (0, 1, 2), "sensors": (0, 1, 2), "sweep": (0,),
                        "budget": (0, 1, 2)},
                 rows=None, steps=800, arch="minkunet18", width=0.25, scenes=(10, 5, 6), points=12000,
                 image_hw=(192, 320), buckets=(16384, 32768, 65536, 131072), finetune_steps=100, probe_steps=20000,
                 fraction=10.0, evals=EVALS,
                 # Table "ablation": rows and seeds that are also fine-tuned (few-shot on N)
                 finetuned={"ablation": (("random", "a", "c_sam", "f", "g"), (0, 1, 2))}),
}


def evals(setting: str, table: str, row: str | None = None, seed: int | None = None) -> tuple:
    """The (kind, target source) evaluations of a table's runs in a setting. The random row with
    batch norm re-estimated is only linear-probed: fine-tuning re-trains batch norm, and its
    fine-tuning would be random init's (the same run directory, whose checkpoints it would restore).
    In the full setting's Table "ablation", few-shot fine-tuning runs for the rows and seeds of
    FINETUNED only (the issue's plan: LP at 5 seeds for every row, FT on N for four rows at 3)."""
    e = SETTINGS[setting]["evals"][table]
    if row == "random_bn":
        return tuple(x for x in e if x[0] == "lp")
    ft = SETTINGS[setting].get("finetuned", {}).get(table)
    if ft is not None and row is not None and (row not in ft[0] or (seed is not None and seed not in ft[1])):
        return tuple(x for x in e if x[0] == "lp")
    return e


def rows(setting: str, table: str) -> tuple:
    """The rows of a table that a setting runs."""
    sel = SETTINGS[setting]["rows"]
    return tuple(TABLES[table]) if sel is None else sel[table]


def get_config(arg=None):
    a = parse_arg(arg, setting="smoke", table="ablation", row="g", seed=0)
    if a.setting not in SETTINGS or a.table not in TABLES or a.row not in TABLES[a.table]:
        raise ValueError(f"unknown config variant setting={a.setting!r} table={a.table!r} row={a.row!r}: settings "
                         f"{sorted(SETTINGS)}, tables {sorted(TABLES)}")
    sp, stc, p2s, cdp, ppkt, mis, pre = TABLES[a.table][a.row]
    s = SETTINGS[a.setting]
    c = base_config()
    c.seed = int(a.seed)
    tr, va, fr = s["scenes"]
    # every source is prepared (the fine-tuning targets); a source not pretrained on has share 0
    c.data.sources = {k: synthetic_source(p, tr, va, fr, share=float(k in pre)) for k, p in PROFILES.items()}
    c.data.superpixel_kinds = ("slic", "sam", "seem")
    c.model.update(arch=s["arch"], width=s["width"], buckets=s["buckets"])
    c.pretrain.update(steps=s["steps"], batch_size=2 * len(pre), cameras_per_scan=1, image_hw=s["image_hw"],
                      superpixel_kind=sp or "sam", misalignment_percent=mis, max_points_per_scan=s["points"],
                      crop="spatial", temporal_pairs=True, mixing="fixed", log_every=max(1, s["steps"] // 10),
                      checkpoint_every=max(1, min(100, s["steps"])), term_grad_norms=a.setting == "full")
    c.loss.vfm.enabled = sp is not None
    c.loss.tmp.enabled, c.loss.p2s.enabled, c.loss.cdp.enabled, c.loss.ppkt.enabled = stc, p2s, cdp, ppkt
    if a.table == "sweep":
        term, w = a.row.split("_")
        c.loss[term].weight = float(w)
    if a.table == "budget":
        if a.row != "random":  # the row's pretraining steps; the smoke setting keeps its own
            steps = int(a.row.rsplit("_", 1)[1]) if a.setting == "full" else s["steps"]
            c.pretrain.update(steps=steps, log_every=max(1, steps // 10), checkpoint_every=steps)
    c.finetune.update(steps=s["finetune_steps"], max_points_per_scan=s["points"], crop="spatial",
                      log_every=max(1, s["finetune_steps"] // 5), checkpoint_every=s["finetune_steps"])
    c.probe.update(steps=s["probe_steps"], source="N")
    c.downstream.update(label_fraction=s["fraction"], fraction_mode=FRACTION_MODE["N"])
    return c
