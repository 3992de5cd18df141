"""The Waymo v2 reader's speed and memory against the segment's length, beside the whole-table
read the reader used before (every frame converted the segment's parquet to Python lists).

    python experiments/bench_waymo_reader.py [--frames 4 40] [--workdir /tmp/largead_bench_waymo]

Writes embedded waymo_like segments in the v2 parquet layout (tests/formats.py, one frame per
row group, LiDAR and labels, no cameras), then reads every frame of each in a fresh process:
frames per second and the process's peak resident memory, for this reader and the baseline.
Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def write(root: Path, n: int) -> Path:
    sys.path.insert(0, str(HERE.parent / "tests"))
    from formats import write_waymo

    from largead_jax.data.sources import load_source
    from largead_jax.data.synthetic.profiles import get_profile

    d = root / f"seg{n}"
    if not (d / "training" / "lidar" / "s.parquet").exists():
        src = load_source("synthetic:waymo_like", num_scenes=1, frames_per_scene=n, seed=1, cameras=False)
        write_waymo(d, "training", "s", [src[i] for i in range(n)], get_profile("waymo_like"), cameras=False)
    return d


def read_all(root: str, how: str) -> dict:
    """Read every frame; runs in its own process so that its peak memory is its own."""
    import numpy as np

    from largead_jax.data.readers import waymo as W
    from largead_jax.data.sources import load_source

    src = load_source("waymo", root, "train", cameras=False)
    t = time.perf_counter()
    for i in range(len(src)):
        if how == "this":
            src[i]
        else:  # the baseline: the whole range-image column of the segment, as Python lists, per frame
            ctx, _, ts = src.items[i]
            tab = W._read(src._file("lidar", ctx), [W.TS, W.LASER, f"{W.LIDAR_RI}.values", f"{W.LIDAR_RI}.shape"])
            row = [j for j, (a, b) in enumerate(zip(tab[W.TS], tab[W.LASER])) if a == ts and b == W.TOP][0]
            np.asarray(tab[f"{W.LIDAR_RI}.values"][row], np.float32)
    dt = time.perf_counter() - t
    return {"frames": len(src), "frames_per_s": len(src) / dt, "peak_rss_mb": peak_rss_mb()}


def peak_rss_mb() -> float:
    """This process's peak resident memory since exec (VmHWM; ru_maxrss would include the
    parent's memory at fork time)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        print(json.dumps(read_all(sys.argv[2], sys.argv[3])))
        return
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, nargs="+", default=[4, 40])
    p.add_argument("--workdir", default="/tmp/largead_bench_waymo")
    a = p.parse_args()
    out = {}
    print(f"{'frames':>7}{'reader':>10}{'frames/s':>10}{'peak MB':>9}")
    for n in a.frames:
        d = write(Path(a.workdir), n)
        for how in ("baseline", "this"):
            r = subprocess.run([sys.executable, __file__, "--child", str(d), how], capture_output=True, text=True,
                               check=True)
            res = json.loads(r.stdout.strip().splitlines()[-1])
            out[f"{n}_{how}"] = res
            print(f"{n:>7}{how:>10}{res['frames_per_s']:>10.2f}{res['peak_rss_mb']:>9.0f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
