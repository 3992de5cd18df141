"""The smoke job from a cold start, as a newcomer's first run meets it, against its earlier form.

    python experiments/bench_smoke.py [--runs 1]

Each run is a fresh process with an empty XLA compilation cache and an empty workdir:
`python -m largead_jax.main --config configs/multisource.py:smoke`, data preparation included.
Printed side by side from one sitting: the smoke as it is, and the smoke with the per-term
gradient norms on (pretrain.term_grad_norms=True, its setting before they were left out of it):
wall seconds, total XLA compile seconds (JAX_LOG_COMPILES) and its three largest programs, and
the linear-probe line (the numbers must agree). Target: the smoke under 120 s cold on 2 cores.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"smoke (now)": [], "smoke with term_grad_norms (before)": ["--config.pretrain.term_grad_norms=True"]}


def cold_run(extra: list) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, LARGEAD_JAX_CACHE=str(Path(tmp) / "xla"), JAX_LOG_COMPILES="1")
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "largead_jax.main", "--config", "configs/multisource.py:smoke",
                            "--workdir", str(Path(tmp) / "wd"), *extra], cwd=ROOT, env=env, capture_output=True,
                           text=True)
        wall = time.perf_counter() - t
    log = r.stdout + r.stderr
    if r.returncode:
        raise SystemExit(f"the smoke job failed:\n{log[-3000:]}")
    compiles = [(float(s), name) for name, s in re.findall(r"Finished XLA compilation of (\S+) in ([0-9.]+) s", log)]
    probe = next((ln for ln in log.splitlines() if ln.startswith("linear probe on")), "")
    return {"wall_s": wall, "compile_s": sum(s for s, _ in compiles), "largest": sorted(compiles, reverse=True)[:3],
            "probe": probe.split(": ", 1)[-1]}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1, help="cold runs of each variant (alternating)")
    a = p.parse_args()
    res = {k: [] for k in VARIANTS}
    for _ in range(a.runs):
        for name, extra in VARIANTS.items():
            res[name].append(cold_run(extra))
    print(f"{'':<38}{'wall s':>9}{'XLA compile s':>15}  largest compiles")
    for name, runs in res.items():
        for r in runs:
            big = ", ".join(f"{n} {s:.1f}" for s, n in r["largest"])
            print(f"{name:<38}{r['wall_s']:>9.1f}{r['compile_s']:>15.1f}  {big}")
    for name, runs in res.items():
        print(f"{name}: probe {runs[0]['probe']}")


if __name__ == "__main__":
    main()
