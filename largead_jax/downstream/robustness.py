"""The corrupted benchmark (Table "robustness"): a backbone on the clean validation split and
under the 8 corruptions x 3 levels, scored with mCE / mRR.

    python -m largead_jax.main --config configs/robustness.py --workdir DIR

The corrupted scans are generated here, or read from Robo3D's released SemanticKITTI-C /
nuScenes-C (`robustness.corrupted_root`, data/readers/robo3d.py) for a real probed source.
On the embedded data it pretrains (or resumes) in DIR, then linear-probes the pretrained and a
random-initialised backbone the same way and evaluates both. The CE baseline there is the
project's own random-init model (the published MinkUNet-18 numbers belong to real nuScenes-C);
with `robustness.baseline = "minkunet18_nuscenes_c"` the published row is used instead.
Writes DIR/robustness.json and prints the table (main draws DIR/pictures/corruptions.png).
"""
from __future__ import annotations

import numpy as np

from ..common.files import write_result
from ..common.progress import progress as progress_bar
from .corruptions import CORRUPTIONS, LEVELS, SourceInfo, corrupt
from .features import random_backbone
from .metrics import NUSCENES_C_MINKUNET18, mce_mrr
from .probe import cropped, evaluate_frames, fit_probe
from .target import Target


def source_info(target: Target) -> SourceInfo:
    """What the corruptions need to know about the probed source (its vehicle classes)."""
    return SourceInfo(vehicle_classes=target.vehicles)


def corrupted_scores(probe, frames, names, class_names, info, seed, progress, label, sets=None) -> dict:
    """{"clean": mIoU%, corruption: [mIoU% per level]} of one probed backbone over `frames`,
    corrupted here, or read from `sets` ((corruption, level index) -> frames: Robo3D's)."""
    out = {"clean": 100 * evaluate_frames(probe, frames, names, class_names)["miou"]}
    jobs = [(c, lv) for c in CORRUPTIONS for lv in range(len(LEVELS))]
    for c, lv in progress_bar(jobs, desc=f"corruptions ({label})", unit="set", enabled=progress):
        cf = sets[c, lv]() if sets is not None else (corrupt(f, c, lv, seed=seed, info=info) for f in frames)
        out.setdefault(c, []).append(100 * evaluate_frames(probe, cf, names, class_names)["miou"])
    return out


def robo3d_sets(corrupted_root, spec, n_max: int) -> dict:
    """(corruption, level index) -> a function giving that set's frames (cropped as the clean
    ones), for robustness.corrupted_root; every one of the 24 folders is opened first."""
    from ..data.readers.robo3d import corrupted_set

    sets = {(c, lv): corrupted_set(corrupted_root, c, level, spec.target.entry)
            for c in CORRUPTIONS for lv, level in enumerate(LEVELS)}

    def frames(s):
        return lambda: cropped((s[i] for i in range(min(len(s), n_max))), spec)

    return {k: frames(s) for k, s in sets.items()}


def robustness(config, spec, models: dict, workdir, progress=True) -> dict:
    """models: the job's roster, name -> (params, batch_stats) or None (random init, which
    joins always when it is the CE baseline). Returns and writes the table
    {model: {mCE, mRR, clean, per-corruption mIoU}}."""
    rc, target = config.robustness, spec.target
    n_val = min(len(target.val), int(rc.max_frames) or len(target.val))
    frames = list(cropped((target.val[i] for i in range(n_val)), spec))
    sets = (robo3d_sets(rc.corrupted_root, spec, int(rc.max_frames) or 10**9)
            if rc.corrupted_root else None)   # before any fitting
    models = dict(models)
    if rc.baseline == "random_init":  # the CE baseline is scored like the others
        models.setdefault("random_init", None)
    raw = {}
    for model, bb in models.items():
        params, bstats = random_backbone(spec) if bb is None else bb
        probe = fit_probe(spec, params, bstats, progress)
        raw[model] = corrupted_scores(probe, frames, target.in_features, target.class_names, source_info(target),
                                      int(rc.seed), progress, model, sets)
    if rc.baseline == "random_init":
        base, base_name = raw["random_init"], "this project's random-init backbone (embedded data)"
    elif rc.baseline == "minkunet18_nuscenes_c":
        base, base_name = NUSCENES_C_MINKUNET18, "Robo3D MinkUNet-18 on nuScenes-C (published)"
    else:
        raise ValueError(f"robustness.baseline {rc.baseline!r}: 'random_init' or 'minkunet18_nuscenes_c'")
    table = {}
    for model, r in raw.items():
        per = {c: r[c] for c in CORRUPTIONS}
        s = mce_mrr(per, r["clean"], {c: base[c] for c in CORRUPTIONS})
        table[model] = {"mCE": s["mCE"], "mRR": s["mRR"], "clean": r["clean"],
                        "miou": {c: float(np.mean(v)) for c, v in per.items()}, "miou_per_level": per}
    result = {"source": target.name, "baseline": base_name, "levels": list(LEVELS), "seed": int(rc.seed),
              "val_frames": n_val, "corruptions": rc.corrupted_root or "generated (downstream/corruptions.py)",
              "models": table}
    write_result(workdir, result, "robustness.json")
    print(format_table(result))
    return result


def format_table(result: dict) -> str:
    cols = list(CORRUPTIONS)
    short = {"wet_ground": "wet", "motion_blur": "motion", "beam_missing": "beam", "incomplete_echo": "echo",
             "cross_sensor": "x-sensor", "crosstalk": "x-talk"}
    head = f"{'model':<14}{'mCE':>8}{'mRR':>8}{'clean':>8}" + "".join(f"{short.get(c, c):>9}" for c in cols)
    lines = [f"robustness on {result['source']} val ({result['val_frames']} scans); CE baseline: {result['baseline']}",
             head]
    for m, r in result["models"].items():
        lines.append(f"{m:<14}{r['mCE']:>8.2f}{r['mRR']:>8.2f}{r['clean']:>8.2f}"
                     + "".join(f"{r['miou'][c]:>9.2f}" for c in cols))
    return "\n".join(lines)
