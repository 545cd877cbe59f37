"""How well does a BEV planner's perception know how fast the agents move?

    .venv/bin/python bench/velocity.py --checkpoint bench/results/2026-12-16/headroom-detector.ckpt
    .venv/bin/python bench/velocity.py --checkpoint motion.pt --split test --out V.json

Predicts the split with the checkpoint (any lidar-bev-family planner: lidar-bev, agent-bev,
motion-bev), matches each ground-truth agent within ``--range`` m of the ego whose next key frame is
annotated to the nearest detection scoring >= ``--score`` within ``--match`` m, and prints the
error ‖v̂ − v‖ (m/s, current ego frame; v = next key frame's displacement / 0.5 s) of:

- ``still``: v̂ = 0, the baseline that knows nothing;
- ``mode``: the first step of the most likely motion mode / 0.5 s (what lidar-bev's outputs carry);
- ``mean-mode``: the probability-weighted mean of the modes' first steps / 0.5 s;
- ``head``: the velocity head, for a planner trained with ``velocity`` (motion-bev): the outputs'
  ``agent_velocity``.

Each as mean, median and 90th percentile over all matched agents, and the mean over the moving
ones (‖v‖ > 1 m/s). ``--out`` writes the same as JSON, atomically.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from curation.metrics_perception import STEP_S  # noqa: E402  (the key-frame interval, s)


def velocity_errors(outputs, labels, lrows, head=None, score: float = 0.3, match: float = 2.0,
                    max_range: float = 30.0) -> dict[str, np.ndarray]:
    """Per matched agent: {"speed": ‖v‖, "still", "mode", "mean-mode"[, "head"]: ‖v̂ − v‖} (m/s)."""
    cols = {k: [] for k in ("speed", "mode", "mean-mode") + (("head",) if head is not None else ())}
    for i, lr in enumerate(lrows):
        s, e = labels.offsets[lr], labels.offsets[lr + 1]
        ds, de = outputs.agent_offsets[i], outputs.agent_offsets[i + 1]
        det = ds + np.flatnonzero(outputs.agent_score[ds:de] >= score)
        if e == s or not len(det):
            continue
        gxy = labels.xy[s:e]
        gv = (labels.fut[s:e, 0] - gxy) / STEP_S
        ok = (labels.fut_mask[s:e, 0] > 0) & (np.hypot(gxy[:, 0], gxy[:, 1]) < max_range)
        dxy = outputs.agent_xy[det]
        for j in np.flatnonzero(ok):
            d = np.hypot(dxy[:, 0] - gxy[j, 0], dxy[:, 1] - gxy[j, 1])
            k = int(d.argmin())
            if d[k] > match:
                continue
            a = det[k]
            p = outputs.agent_mode_prob[a]
            step = (outputs.agent_traj[a, :, 0] - outputs.agent_xy[a]) / STEP_S            # (K, 2) m/s
            cols["speed"].append(np.hypot(*gv[j]))
            cols["mode"].append(np.hypot(*(step[p.argmax()] - gv[j])))
            cols["mean-mode"].append(np.hypot(*((p[:, None] * step).sum(0) - gv[j])))
            if head is not None:
                cols["head"].append(np.hypot(*(head[a] - gv[j])))
    err = {k: np.asarray(v, np.float64) for k, v in cols.items()}
    return {"speed": err["speed"], "still": err["speed"], **err}      # v̂ = 0 errs by the whole speed


def summary(err: dict[str, np.ndarray]) -> dict:
    moving = err["speed"] > 1.0
    return {"agents": int(len(err["speed"])), "moving": int(moving.sum()),
            **{k: {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.quantile(v, 0.9)),
                   "moving_mean": float(v[moving].mean()) if moving.any() else float("nan")}
               for k, v in err.items() if k != "speed" and len(v)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--score", type=float, default=0.3)
    ap.add_argument("--match", type=float, default=2.0, help="m")
    ap.add_argument("--range", type=float, default=30.0, help="m")
    ap.add_argument("--dataroot")
    ap.add_argument("--version")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    from curation.api import open_pool
    from curation.engine import ModelRef
    from curation.oracle import Oracle
    from curation.pool.writer import atomic_write_json
    from model.common import set_threads
    set_threads()
    fitted = ModelRef(args.checkpoint).load()  # a bad checkpoint fails before the pool is read
    pool = open_pool(args.dataroot, args.version)
    sp = pool.split(args.split)
    outputs = fitted.predict(sp, sp.clip_ids)
    labels = Oracle(pool).reveal(list(sp.clip_ids))
    lrows = labels.rows_for_tokens(sp.frames["sample_token"].to_numpy(dtype=str)[sp.frame_rows(list(sp.clip_ids))])
    res = summary(velocity_errors(outputs, labels, lrows, outputs.agent_velocity, args.score, args.match,
                                  args.range))
    res["config"] = {**vars(args), "planner": fitted.name}
    print(f"{args.checkpoint} ({fitted.name}) on {args.split}: {res['agents']} matched agents, {res['moving']} moving")
    print(f"{'estimate':10s} {'mean':>7s} {'median':>7s} {'p90':>7s} {'moving':>7s}  (m/s)")
    for k in ("still", "mode", "mean-mode", "head"):
        if k in res:
            r = res[k]
            print(f"{k:10s} {r['mean']:7.3f} {r['median']:7.3f} {r['p90']:7.3f} {r['moving_mean']:7.3f}")
    if args.out:
        atomic_write_json(args.out, res, indent=1)
    return 0


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/velocity.py")
