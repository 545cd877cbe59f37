"""Velocities by tracking a planner's detections across key frames, against its velocity head.

    python bench/results/2026-12-22/velocity-tracking/tracking.py \
        bench/results/2026-12-21/motion-config-seed0.ckpt OUT.json

Predicts val with the checkpoint. Each detection (score >= 0.2) is associated to the previous key
frame's detections (score >= 0.2, same class), greedily by score, after moving it back by its
velocity head's estimate (CenterPoint's association), within ``gate`` m, in the global frame. The
chain of up to ``frames`` associated detections gives a least-squares velocity (m/s, current ego
frame); detections with a shorter chain than ``min_chain`` keep the head's (``tracked_share``: the
share of the detections scoring >= 0.3, the ones the errors are read on, that have such a chain). The errors are
bench/velocity.py's (each annotated agent within 30 m matched to its nearest detection within 2 m;
v = next annotation's displacement / 0.5 s), by speed bin. Two references: ``oracle-association``
(the chain built from the annotations' instance tokens: each annotation's nearest detection in each
frame, so only localisation noise remains, on 1,500 frames drawn with seed 0) and the
annotations' own past displacement (the floor of any velocity from the past).
"""
import os
import sys

import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

from velocity import velocity_errors  # noqa: E402

from curation.api import open_pool  # noqa: E402
from curation.engine import ModelRef  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from curation.pool.writer import atomic_write_json  # noqa: E402
from model.common import set_threads  # noqa: E402

STEP = 0.5
EDGES = (0.0, 1.0, 5.0, 10.0, np.inf)


def by_speed(speed, err):
    out = {"mean": float(err.mean()), "moving": float(err[speed > 1].mean())}
    for lo, hi in zip(EDGES[:-1], EDGES[1:]):
        s = (speed >= lo) & (speed < hi)
        out[f"{lo:g}-{hi:g}"] = float(err[s].mean())
    return out


def main(ckpt, out_path):
    set_threads()
    pool = open_pool()
    fitted = ModelRef(ckpt).load()
    sp = pool.split("val")
    ids = list(sp.clip_ids)
    rows = pool.frame_rows(ids)
    out = fitted.predict(sp, ids)
    labels = Oracle(pool).reveal(ids)
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[rows])
    X, Y, W = (pool.frames[c].to_numpy()[rows] for c in ("x", "y", "yaw"))
    clip = pool.frames["clip_id"].to_numpy()[rows]
    fidx = pool.frames["frame_idx"].to_numpy()[rows]
    follows = np.r_[False, (clip[1:] == clip[:-1]) & (fidx[1:] == fidx[:-1] + 1)]   # frame i-1 is 0.5 s before i

    def to_global(xy, f):
        c, s = np.cos(W[f]), np.sin(W[f])
        return np.stack([c * xy[..., 0] - s * xy[..., 1] + X[f], s * xy[..., 0] + c * xy[..., 1] + Y[f]], -1)

    def to_local_vel(v, f):
        c, s = np.cos(W[f]), np.sin(W[f])
        return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

    off = out.agent_offsets
    fr = np.repeat(np.arange(len(rows)), np.diff(off))
    head = out.agent_velocity.astype(np.float64)
    g = to_global(out.agent_xy.astype(np.float64), fr)
    c, s = np.cos(W[fr]), np.sin(W[fr])
    gv = np.stack([c * head[:, 0] - s * head[:, 1], s * head[:, 0] + c * head[:, 1]], -1)

    def associate(gate):
        parent = -np.ones(len(g), int)
        for i in np.flatnonzero(follows):
            cur = off[i] + np.flatnonzero(out.agent_score[off[i]:off[i + 1]] >= 0.2)
            prv = off[i - 1] + np.flatnonzero(out.agent_score[off[i - 1]:off[i]] >= 0.2)
            if not len(cur) or not len(prv):
                continue
            back = g[cur] - gv[cur] * STEP
            D = np.hypot(back[:, None, 0] - g[prv][None, :, 0], back[:, None, 1] - g[prv][None, :, 1])
            D[out.agent_class[cur][:, None] != out.agent_class[prv][None, :]] = np.inf
            used = np.zeros(len(prv), bool)
            for j in np.argsort(-out.agent_score[cur], kind="stable"):
                d = np.where(used, np.inf, D[j])
                k = int(d.argmin())
                if d[k] <= gate:
                    used[k] = True
                    parent[cur[j]] = prv[k]
        return parent

    def chain_velocity(parent, frames):
        v = np.full((len(g), 2), np.nan)
        n = np.ones(len(g), int)
        for a in range(len(g)):
            ch = [a]
            while len(ch) < frames and parent[ch[-1]] >= 0:
                ch.append(parent[ch[-1]])
            n[a] = len(ch)
            if len(ch) > 1:
                t = -STEP * np.arange(len(ch))
                t -= t.mean()
                v[a] = to_local_vel((t[:, None] * g[ch]).sum(0) / (t * t).sum(), fr[a])
        return v, n

    res = {"checkpoint": ckpt, "split": "val", "tracked": []}
    e = velocity_errors(out, labels, lrows, head)
    res["head"] = by_speed(e["speed"], e["head"])
    print("head", res["head"], flush=True)
    for gate in (1.5, 3.0, 5.0):
        parent = associate(gate)
        for frames in (2, 3, 4, 6):
            v, n = chain_velocity(parent, frames)
            for min_chain in sorted({2, min(3, frames), frames}):
                use = n >= min_chain
                vt = head.copy()
                vt[use] = v[use]
                e = velocity_errors(out, labels, lrows, vt)
                row = {"gate_m": gate, "frames": frames, "min_chain": min_chain,
                       "tracked_share": float(use[out.agent_score >= 0.3].mean()), **by_speed(e["speed"], e["head"])}
                res["tracked"].append(row)
                print(row, flush=True)

    # references: oracle association, and the annotations' past displacement
    inst = [{x: labels.offsets[lr] + k for k, x in enumerate(labels.instance[labels.offsets[lr]:labels.offsets[lr + 1]])}
            for lr in lrows]
    oracle = {n: ([], []) for n in (2, 3, 4)}
    past = ([], [])
    for i in np.random.default_rng(0).choice(len(rows), 1500, replace=False):
        lr = lrows[i]
        for a in range(labels.offsets[lr], labels.offsets[lr + 1]):
            if not labels.fut_mask[a, 0] or np.hypot(*labels.xy[a]) > 30:
                continue
            vtrue = (labels.fut[a, 0] - labels.xy[a]) / STEP
            speed = float(np.hypot(*vtrue))
            pts, f = [], i
            while len(pts) < 4:
                b = inst[f].get(labels.instance[a])
                if b is None:
                    break
                if f == i - 1:
                    vp = (labels.xy[a] - (to_local_vel(to_global(labels.xy[b].astype(np.float64), f) - [X[i], Y[i]], i))) / STEP
                    past[0].append(speed)
                    past[1].append(float(np.hypot(*(vp - vtrue))))
                ds, de = off[f], off[f + 1]
                det = ds + np.flatnonzero(out.agent_score[ds:de] >= 0.2)
                d = np.hypot(*(out.agent_xy[det] - labels.xy[b]).T) if len(det) else np.array([np.inf])
                if d.min() > 2:
                    break
                pts.append(to_global(out.agent_xy[det[int(d.argmin())]].astype(np.float64), f))
                if not follows[f]:
                    break
                f -= 1
            for n in oracle:
                if len(pts) >= n:
                    t = -STEP * np.arange(n)
                    t -= t.mean()
                    v = to_local_vel((t[:, None] * np.array(pts[:n])).sum(0) / (t * t).sum(), i)
                    oracle[n][0].append(speed)
                    oracle[n][1].append(float(np.hypot(*(v - vtrue))))
    res["oracle_association"] = {str(n): {"agents": len(sp_), **by_speed(np.array(sp_), np.array(er))}
                                 for n, (sp_, er) in oracle.items()}
    res["annotation_past_displacement"] = {"agents": len(past[0]), **by_speed(np.array(past[0]), np.array(past[1]))}
    print("oracle", res["oracle_association"], "\npast", res["annotation_past_displacement"], flush=True)
    atomic_write_json(out_path, res, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
