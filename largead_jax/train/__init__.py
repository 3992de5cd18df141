"""Pretraining: the host loader (scans -> batches), the objective, the jitted step, the loop and
its checkpoints."""
