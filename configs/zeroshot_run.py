"""What experiments/zeroshot.py runs and where it keeps it.

    python experiments/zeroshot.py --config configs/zeroshot_run.py --config.ablation_scratch=/tmp/largead_ablation_full

The pretrained backbones are the ablation's row (c) checkpoints under `ablation_scratch`
(experiments/ablation.py's scratch folder; only read).
"""
from ml_collections import ConfigDict


def get_config(arg: str = "") -> ConfigDict:
    del arg
    c = ConfigDict()
    c.ablation_scratch = "/tmp/largead_ablation_full"
    c.scratch = "/tmp/largead_zeroshot_full"    # its own prepared data and distillation runs
    c.results = ""                              # "" = docs/zeroshot/full
    c.steps = 300                               # distillation steps
    c.seeds = "0,1,2"
    return c
