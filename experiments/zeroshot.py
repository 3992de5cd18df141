# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Zero-shot segmentation on the embedded scenes, from random init and from a LargeAD checkpoint
#
# OpenScene's 3D distillation of the simulated language-aligned teacher
# (downstream/language_teacher.py: a SIMULATION of CLIP) into the ablation's MinkUNet, on the
# nuScenes-like source N, scored by text prompts alone. Per seed s (0, 1, 2) the backbone starts
# at random or from the ablation's row (c) checkpoint of seed s (L_vfm with SAM superpixels,
# 800 pretraining steps: the budget curve's runs), with the same distillation schedule; the
# comparison is the paired difference over the seeds.
#
#     python experiments/zeroshot.py --config configs/zeroshot_run.py --config.ablation_scratch=/tmp/largead_ablation_full
#
# Its settings (configs/zeroshot_run.py): ablation_scratch = the ablation's scratch folder (its run
# checkpoints are read, nothing there is written: its data may be in use by a running ablation of
# another commit); scratch = this experiment's prepared data (source N alone) and workdirs;
# results = where eval.json per seed and summary.json go (default docs/zeroshot/full); steps =
# distillation steps (300); seeds = comma-separated seeds (default
# 0,1,2). Finished seeds are read back, not rerun.

# %%
import json
import shutil
from pathlib import Path

from largead_jax.ablation import paired_difference
from largead_jax.common.cli import config_from_file, notebook_config
from largead_jax.main import enable_compilation_cache, run

ROOT = Path(__file__).resolve().parents[1]
C = notebook_config(str(ROOT / "configs" / "zeroshot_run.py"))
ABLATION = Path(C.ablation_scratch)
SCRATCH = Path(C.scratch)
RESULTS = Path(C.results or ROOT / "docs" / "zeroshot" / "full")
STEPS = int(C.steps)
SEEDS = tuple(int(x) for x in str(C.seeds).split(","))
ROW = "c_sam_800"   # the budget table's row (c) at 800 steps: its run_key names the checkpoint


def ablation_config(seed: int):
    return config_from_file(f"configs/ablation.py:setting=full,table=ablation,row=c_sam,seed={seed}", ROOT)


def checkpoint(seed: int) -> Path:
    rec = json.loads((ROOT / "docs" / "ablation" / "full" / "budget" / f"{ROW}_seed{seed}.json").read_text())
    path = ABLATION / "runs" / rec["run_key"] / "checkpoints"
    if not path.is_dir():
        raise SystemExit(f"{path}: the ablation checkpoint of {ROW} seed {seed} is not there; rerun "
                         "python experiments/ablation.py --config configs/ablation_run.py:full --config.tables=budget "
                         f"--config.scratch={ABLATION}")
    return path


def run_seed(seed: int) -> dict:
    out = RESULTS / f"seed{seed}.json"
    if out.exists():
        return json.loads(out.read_text())
    c = ablation_config(seed)
    c.job = "zeroshot"
    c.data.sources = {"N": c.data.sources["N"]}  # the same scenes as the ablation's N (same generator seeds)
    c.data.superpixel_kinds = ("sam",)  # distillation reads no superpixel: the one kind the config names
    c.data.dataset_dir = str(SCRATCH / "data")
    c.downstream.update(checkpoint=str(checkpoint(seed)), compare_random=True)
    c.finetune.update(steps=STEPS, log_every=max(1, STEPS // 10), checkpoint_every=max(1, STEPS // 3))
    work = SCRATCH / "zeroshot" / f"steps{STEPS}_seed{seed}"
    res = run(c, work)["eval"]
    RESULTS.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    pics = RESULTS / "pictures"
    pics.mkdir(exist_ok=True)
    for p in (work / "pictures").glob("zeroshot_*.png"):
        shutil.copy(p, pics / f"seed{seed}_{p.name}")
    return res


# %%
if __name__ == "__main__":
    enable_compilation_cache()
    per_seed = {s: run_seed(s) for s in SEEDS}
    col = lambda model, key: {s: 100 * r["models"][model][key] for s, r in per_seed.items()}  # noqa: E731
    summary = {"row": ROW, "distillation_steps": STEPS, "teacher": per_seed[0]["teacher"],
               "teacher_zero_shot": {k: {s: 100 * r["teacher_zero_shot"][k]["miou"] for s, r in per_seed.items()}
                                     for k in per_seed[0]["teacher_zero_shot"]}}
    for key in ("miou", "macc"):
        pre, rnd = col("pretrained", key), col("random_init", key)
        summary[key] = {"pretrained": pre, "random_init": rnd, "pretrained_minus_random": paired_difference(pre, rnd)}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    for key in ("miou", "macc"):
        s = summary[key]
        d = s["pretrained_minus_random"]
        mean = lambda v: sum(v.values()) / len(v)  # noqa: E731
        diff = f"paired difference {d['mean']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}] (95%, n={d['n']})" if d else \
            "one seed: no interval"
        print(f"{key}: random init {mean(s['random_init']):.2f} | from LargeAD (c) {mean(s['pretrained']):.2f} | {diff}")
