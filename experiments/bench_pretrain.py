"""Pretraining throughput of a config (default: configs/multisource.py), the loader's own
throughput beside the step's, so it is plain whether the loader starves the step.

    python experiments/bench_pretrain.py [--config configs/multisource.py[:smoke]] [--steps 8] [--workers 1 2]

Prepares the embedded data under --workdir if needed. Also measures batches (kernel maps) per
second built by 1..n loader processes (pretrain.loader_workers), against the step's rate, which
says how many host cores keep an accelerator's step fed. Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from largead_jax.common.cli import config_from_file
from largead_jax.models.teachers import build_teacher
from largead_jax.prepared.prepare import dataset_dir, prepare
from largead_jax.train.batch import shard
from largead_jax.train.distributed import replicate
from largead_jax.train.loader import PretrainLoader
from largead_jax.train.objective import loss_weights
from largead_jax.train.step import StepSpec, init_state, train_step


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default=str(Path(__file__).parents[1] / "configs" / "multisource.py"))
    p.add_argument("--workdir", default="/tmp/largead_bench_pretrain")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="loader process counts to measure")
    a = p.parse_args()
    config = config_from_file(a.config)
    prepare(config, a.workdir, progress=True)
    loader = PretrainLoader(config, dataset_dir(config.data, a.workdir))
    # loader alone
    t = time.perf_counter()
    batches = [loader.batch(s) for s in range(a.steps)]
    loader_s = (time.perf_counter() - t) / a.steps
    tc = config.teacher
    teacher, tv, _, _ = build_teacher(tc.name, tc.weights, tc.endpoint)
    spec = StepSpec.from_config(config, teacher)
    tv = replicate(tv, spec.mesh)
    w = replicate(loss_weights(config.loss, spec.objective), spec.mesh)
    state = replicate(init_state(shard(batches[0][0], 0), tv, int(config.seed), spec=spec), spec.mesh)
    buckets = sorted({st["bucket"] for _, st in batches})
    # compile every bucket first, then time steady-state steps
    t = time.perf_counter()
    seen = set()
    for b, st in batches:
        if st["bucket"] not in seen:
            state, m = train_step(state, b, tv, w, spec=spec)
            jax.block_until_ready(m)
            seen.add(st["bucket"])
    compile_s = time.perf_counter() - t
    times = []
    for b, _ in batches:
        t = time.perf_counter()
        state, m = train_step(state, b, tv, w, spec=spec)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    step_s = float(np.median(times))
    bs = int(config.pretrain.batch_size)
    procs = {}
    for w in a.workers:  # batches per second from w spawned loader processes (after their start-up)
        it = loader.prefetch(0, 2 * w + 2 * a.steps, depth=2, workers=w)
        for _ in range(2 * w):
            next(it)
        t = time.perf_counter()
        n = sum(1 for _ in it)
        procs[w] = n / (time.perf_counter() - t)
        print(f"loader with {w} process(es): {procs[w]:.2f} batches/s")
    res = {"config": a.config, "batch_size": bs, "step_s": step_s, "steps_per_s": 1 / step_s,
           "loader_processes_batches_per_s": procs, "map_build_s_per_batch_one_core": loader_s,
           "scans_per_s": bs / step_s, "loader_batch_s": loader_s, "loader_scans_per_s": bs / loader_s,
           "loader_keeps_up": loader_s < step_s, "compile_s_all_buckets": compile_s, "buckets": buckets,
           "mean_points_per_batch": float(np.mean([st["points"] for _, st in batches])),
           "device": str(jax.devices()[0])}
    print(f"step {step_s:.2f} s ({bs / step_s:.2f} scans/s) | loader {loader_s:.2f} s per batch "
          f"({bs / loader_s:.2f} scans/s, one thread) | compile {compile_s:.0f} s for {len(buckets)} buckets")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
