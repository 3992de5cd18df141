"""What experiments/downstream_evidence.py runs (issue: detection and panoptic evidence that means
something): per task, one pretraining per seed, then fine-tuning of the pretrained and the
random-init model at a ladder of step budgets until the stopping rule says each has converged.

    python experiments/downstream_evidence.py --config configs/evidence_run.py:full [--config.tasks=detection]

The stopping rule, fixed before the first run: for each model, label fraction and seed, the
budget used is the smallest whose primary score (detection mAP, panoptic PQ, in %) the next
budget's beats by less than `within` points; a fraction (both models fine-tuned as one unit)
stops climbing once both its models have such a budget, or at the last rung (then reported as not
converged). Running past a converged budget would not change it: the rule takes the first such.
Argument: smoke (CI: the notebook runs; its numbers mean nothing) | full.
"""
from ml_collections import ConfigDict


def get_config(arg: str = "smoke") -> ConfigDict:
    full = (arg or "smoke") == "full"
    c = ConfigDict()
    c.setting = "full" if full else "smoke"
    c.tasks = "detection,panoptic"
    c.seeds = "0,1,2" if full else "0,1"
    # the job configs: the README's detection table setting (VoxelNet x0.25, neck (32, 64), head 32)
    # and the panoptic job's default model
    c.detection = "configs/detection.py:small" if full else "configs/detection.py:smoke"
    c.panoptic = "configs/panoptic.py" if full else "configs/panoptic.py:smoke"
    c.budgets = "100,200,400,800,1600" if full else "2,4"
    c.within = 1.0                  # points of mAP / PQ
    c.fractions = ""                # label fractions (%) to fine-tune at, "5,20"; "" = the task job's
    c.results = ""                  # "" = docs/evidence/<setting> (full) or a temporary folder (smoke)
    c.scratch = ""                  # prepared data, checkpoints, workdirs; "" = /tmp/largead_evidence_<setting>
    c.run = True                    # False: tables from the result files there are
    # > 0: no fine-tuning unit (one seed, budget and fraction) starts this many seconds into the
    # sitting or later, nor one whose estimate (the budget below's wall time at that fraction,
    # scaled by the steps) would end after it; what is left waits for the next sitting (result
    # files are per unit). 0: no limit
    c.stop_by_s = 0.0
    # True (with stop_by_s): a unit that does not fit starts anyway while split_min_s are left,
    # and every unit still running at stop_by_s stops after its current step with a checkpoint
    # there; the next sitting resumes it (the 800- and 1600-step units outlast a sitting)
    c.split_units = False
    c.split_min_s = 900.0
    return c
