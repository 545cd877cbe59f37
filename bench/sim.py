"""Benchmark of the simulated pool: clips per second with 1 and 2 workers, and size on disk.

    .venv/bin/python bench/sim.py                 # 100 clips with 1 and 2 workers, side by side
    .venv/bin/python bench/sim.py --clips 1000 --workers 2 --repeats 1   # the default pool

Prints per setting the median wall time over the repeats, clips/s, bytes per clip and the
projection for the default 1,000-clip pool; the machine's load average is printed alongside
(other processes on a shared machine slow every figure down).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

from curation.sim import build_pool


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=100)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="keep the last build in this folder")
    a = ap.parse_args()
    rows = []
    for w in a.workers:
        times, summary = [], None
        for _ in range(a.repeats):
            out = tempfile.mkdtemp(prefix="activead-bench-sim-")
            load = os.getloadavg()[0]
            t = time.perf_counter()
            summary = build_pool(out, clips=a.clips, seed=a.seed, workers=w, progress=False)
            times.append(time.perf_counter() - t)
            if a.keep:
                shutil.rmtree(a.keep, ignore_errors=True)
                shutil.move(out, a.keep)
            else:
                shutil.rmtree(out, ignore_errors=True)
        med = statistics.median(times)
        rows.append((w, med, summary, load))
        print(f"workers {w}: {a.clips} clips in {med:.1f} s (median of {len(times)}) = {a.clips / med:.2f} clips/s; "
              f"{summary['bytes'] / 1e9:.3f} GB = {summary['bytes'] / a.clips / 1e6:.2f} MB/clip; "
              f"{summary['annotations'] / (40 * a.clips):.1f} boxes and "
              f"{summary['lidar_points'] / (40 * a.clips):.0f} LiDAR points per key frame; "
              f"projected 1,000 clips: {1000 * med / a.clips / 60:.1f} min, {summary['bytes'] / a.clips * 1000 / 1e9:.2f} GB; "
              f"load average at start {load:.1f}", flush=True)
    if len(rows) > 1:
        base = rows[0][1]
        for w, med, _, _ in rows[1:]:
            print(f"speed-up {rows[0][0]} -> {w} workers: {base / med:.2f}x")


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/sim.py")
