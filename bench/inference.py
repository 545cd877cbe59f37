"""Warm inference speed of saved planners, side by side: frames/s per checkpoint and split.

    .venv/bin/python bench/inference.py --checkpoints bench/results/2026-12-16/headroom-detector.ckpt,bench/results/2026-12-21/motion-config-seed0.ckpt
    ACTIVEAD_TORCH_THREADS=2 .venv/bin/python bench/inference.py --checkpoints A.ckpt --splits test --repeats 5

Each checkpoint predicts each split once to warm up (the sensor caches, torch's kernels), then
``--repeats`` more times; it prints every run's frames/s and their median. The checkpoints take
turns within one process, so their figures are measured side by side. torch threads come from
$ACTIVEAD_TORCH_THREADS (1 unless set, at most 2), as in training. ``bench/planner.py``'s
``infer frames/s`` is the first, cold predict of a freshly trained planner; this is the warm one.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def frames_per_second(fitted, split, repeats: int) -> tuple[int, list[float]]:
    """-> (frames per predict, ``repeats`` warm figures in frames/s) of ``fitted.predict`` on every
    clip of ``split``."""
    frames = fitted.predict(split, split.clip_ids).n_frames
    fps = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fitted.predict(split, split.clip_ids)
        fps.append(out.n_frames / max(time.perf_counter() - t0, 1e-9))
    return int(frames), fps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoints", required=True, help="comma-separated planner checkpoints")
    ap.add_argument("--splits", default="val,test")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dataroot")
    ap.add_argument("--version")
    ap.add_argument("--out", help="JSON of every figure (written atomically)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")
    from curation.api import open_pool
    from curation.engine import ModelRef
    from curation.pool.writer import atomic_write_json
    from model.common import set_threads
    threads = set_threads()
    paths = [p for p in args.checkpoints.split(",") if p.strip()]
    fitted = {p: ModelRef(p).load() for p in paths}  # a bad checkpoint fails before the pool is read
    pool = open_pool(args.dataroot, args.version)
    rows = []
    for sp_name in [s for s in args.splits.split(",") if s.strip()]:
        sp = pool.split(sp_name)
        for p, f in fitted.items():
            frames, fps = frames_per_second(f, sp, args.repeats)
            rows.append({"checkpoint": p, "planner": f.name, "split": sp_name, "frames": frames,
                         "threads": threads, "fps": [round(x, 1) for x in fps],
                         "median_fps": round(statistics.median(fps), 1)})
            print(f"{sp_name:5s} {f.name:12s} {os.path.basename(p):28s} {rows[-1]['frames']} frames, "
                  f"{threads} thread(s): median {rows[-1]['median_fps']:.0f} frames/s "
                  f"(runs {', '.join(f'{x:.0f}' for x in fps)})")
    if args.out:
        atomic_write_json(args.out, {"rows": rows}, indent=1)
    return 0


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/inference.py")
