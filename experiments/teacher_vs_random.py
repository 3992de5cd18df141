"""What the ImageNet teacher gives: pretrain with the real EfficientNet-Lite0 weights and with a
random-initialised teacher of the same architecture, linear-probe both backbones (and an
untrained one) the same way, and print the three mIoU side by side.

    python experiments/teacher_vs_random.py [--config configs/nuscenes_like.py] [--steps 60]

Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).parent))
from bench_pretrain import load_config  # noqa: E402

from largead_jax.prepared.prepare import prepare  # noqa: E402
from largead_jax.downstream.features import random_backbone  # noqa: E402
from largead_jax.downstream.probe import linear_probe  # noqa: E402
from largead_jax.downstream.spec import DownstreamSpec  # noqa: E402
from largead_jax.train.loop import pretrain  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default=str(Path(__file__).parents[1] / "configs" / "nuscenes_like.py"))
    p.add_argument("--workdir", default="/tmp/largead_teacher_vs_random")
    p.add_argument("--steps", type=int, default=60)
    a = p.parse_args()
    base = load_config(a.config)
    base.pretrain.steps = a.steps
    work = Path(a.workdir)
    root = prepare(base, work / "shared", progress=True)
    res = {"config": a.config, "steps": a.steps}
    for weights in ("default", "random"):
        c = base.copy_and_resolve_references()
        c.teacher.weights = weights
        c.data.dataset_dir = str(root)
        state, last = pretrain(c, work / f"teacher_{weights}")
        state = jax.device_get(state)
        r = linear_probe(DownstreamSpec.of(c, root), *state.backbone)
        res[f"teacher_{weights}_miou"] = r["miou"]
        res[f"teacher_{weights}_final_loss"] = last.get("loss")
    base.data.dataset_dir = str(root)
    spec = DownstreamSpec.of(base, root)
    rp, rs = random_backbone(spec)
    res["random_backbone_miou"] = linear_probe(spec, rp, rs)["miou"]
    print(f"linear-probe mIoU after {a.steps} pretraining steps: ImageNet teacher "
          f"{100 * res['teacher_default_miou']:.2f} | random teacher {100 * res['teacher_random_miou']:.2f} | "
          f"no pretraining {100 * res['random_backbone_miou']:.2f}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
