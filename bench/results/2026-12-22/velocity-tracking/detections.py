"""How well the detections and the sweeps see the agents, by speed (val).

    python bench/results/2026-12-22/velocity-tracking/detections.py CKPT

Per annotated agent within 30 m with a next key frame, by its speed bin (m/s): the share with a
detection (score >= 0.3) within 2 m, that detection's distance (m), its error along the agent's
direction of motion (mean and std, m), the median number of LiDAR returns in its box (the
annotation's ``num_lidar_pts``), and the share whose 1.5 m square at its centre holds a
return of the current sweep above 0.3 m (BEV bits 1-3), of the previous sweep at its position
0.5 s earlier (bit 6) and of the one before at its position 1 s earlier (bit 7). Prints only.
"""
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench"), os.path.dirname(os.path.abspath(__file__))]

import numpy as np  # noqa: E402
from scanmatch import val_inputs  # noqa: E402

EDGES = (0, 1, 5, 10, 99)


def occupied(bev: np.ndarray, i: int, xy: np.ndarray, bits) -> float:
    ci, cj = int(np.floor((xy[0] + 32) / 0.5)), int(np.floor((xy[1] + 32) / 0.5))
    if not (1 <= ci < bev.shape[1] - 1 and 1 <= cj < bev.shape[2] - 1):
        return np.nan
    w = bev[i, ci - 1:ci + 2, cj - 1:cj + 2]
    return float(any((((w >> b) & 1) > 0).any() for b in bits))


def main(ckpt: str) -> None:
    out, bev, labels, lrows = val_inputs(ckpt)
    keys = ("agents", "found", "dist", "along", "pts", "cur", "prev", "prev2")
    st = {b: {k: [] for k in keys} for b in range(len(EDGES) - 1)}
    for i, lr in enumerate(lrows):
        s, e = labels.offsets[lr], labels.offsets[lr + 1]
        ds, de = out.agent_offsets[i], out.agent_offsets[i + 1]
        det = ds + np.flatnonzero(out.agent_score[ds:de] >= 0.3)
        for a in range(s, e):
            if not labels.fut_mask[a, 0] or np.hypot(*labels.xy[a]) > 30:
                continue
            v = (labels.fut[a, 0] - labels.xy[a]) / 0.5
            speed = float(np.hypot(*v))
            r = st[int(np.searchsorted(EDGES, speed, side="right") - 1)]
            r["agents"].append(1)
            r["pts"].append(int(labels.num_lidar_pts[a]))
            d = out.agent_xy[det] - labels.xy[a] if len(det) else np.zeros((0, 2))
            dn = np.hypot(d[:, 0], d[:, 1])
            hit = len(dn) and dn.min() < 2
            r["found"].append(float(hit))
            if hit:
                k = int(dn.argmin())
                r["dist"].append(dn[k])
                if speed > 0.5:
                    r["along"].append(d[k] @ (v / speed))
            r["cur"].append(occupied(bev, i, labels.xy[a], (1, 2, 3)))
            r["prev"].append(occupied(bev, i, labels.xy[a] - 0.5 * v, (6,)))
            r["prev2"].append(occupied(bev, i, labels.xy[a] - 1.0 * v, (7,)))
    print(f"{'speed m/s':10s} {'agents':>7s} {'found':>6s} {'dist m':>7s} {'along':>6s} {'sd':>5s} {'pts':>4s} {'cur':>5s} {'prev':>5s} {'prev2':>5s}")
    for b, r in st.items():
        al = np.asarray(r["along"])
        print(f"{EDGES[b]:>3}-{EDGES[b + 1]:<6} {len(r['agents']):7d} {np.mean(r['found']):6.3f} {np.mean(r['dist']):7.3f} "
              f"{al.mean():6.3f} {al.std():5.3f} {np.median(r['pts']):4.0f} {np.nanmean(r['cur']):5.3f} {np.nanmean(r['prev']):5.3f} {np.nanmean(r['prev2']):5.3f}")
    alld = np.concatenate([np.asarray(r["dist"]) for r in st.values()])
    print(f"all: detection distance mean {alld.mean():.3f} m, median {np.median(alld):.3f} m")


if __name__ == "__main__":
    main(sys.argv[1])
