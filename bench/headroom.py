"""How much can labels buy the planner at all? An upper bound on the default pool (or ``--dataroot``).

    .venv/bin/python bench/headroom.py --out bench/results/2026-12-16/headroom.json
    .venv/bin/python bench/headroom.py --out /tmp/h.json --seeds 0 --steps 500 --eval-splits val

Trains three small plan heads on every train clip, with the same optimiser, steps and seed, and
evaluates each on val and test with VAD's metric and the geometric one:

- ``ego``: the ego state only (speed, acceleration, yaw rate, command; what the ego-MLP sees);
- ``gt-boxes``: plus the ground-truth boxes of the ``--agents`` nearest agents of the frame
  (centre, log size, yaw, class): perfect detection, for every clip;
- ``gt-boxes+velocity``: plus each agent's velocity (its displacement to the next key frame / 0.5 s;
  that holds 0.5 s of the agent's future, more than a tracker, which sees the past, can know:
  bench/results/2026-12-22/velocity-tracking/ measures the difference);
- ``gt-boxes+futures``: plus the agents' ground-truth futures (6 × 2 m): perfect detection and
  perfect motion prediction;
- ``gt-boxes+past-velocity`` (on request, ``--models``): the boxes and each agent's displacement
  *from the previous* key frame / 0.5 s, what a perfect tracker knows at the time (the honest bound
  for a planner's perception).

Each agent is encoded by a shared MLP with the ego state, max-pooled over agents (DeepSets), and
concatenated with the ego state; the head predicts residuals (3 commands × 6 × 2 m) on constant
velocity, with L1 on the recorded command's plan as every built-in planner does. With ``--detections CKPT`` (a lidar-bev checkpoint), three more
rows read the same features from that planner's own detections instead (score >= 0.3; centre,
class, and from its most likely motion mode the velocity and the future; no size or yaw, which the
outputs do not carry): ``det-boxes``, ``det-boxes+velocity``, ``det-boxes+futures``. They tell
whether a plan head on detections would close the gap, or whether detection and prediction are
what is missing. The gap between
``ego`` and ``gt-boxes+futures`` bounds what any perception labels can change in this planner
family's plans on this pool, whatever clips are labeled. Writes
``{"rows": [{"model", "seed", "eval_split", "metric", "L2_1s", .., "L2_avg", "col_1s", .., "col_avg",
"L2_by_category": {S, L, R, O}, "frames", "train_s"}], "config": {...}}`` atomically and prints the
table (median over seeds where there are several).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from curation.errors import ActiveADError  # noqa: E402

MODELS = ("ego", "gt-boxes", "gt-boxes+velocity", "gt-boxes+futures")
PAST_MODEL = "gt-boxes+past-velocity"  # on request (--models): the velocity from the previous key frame
DET_MODELS = ("det-boxes", "det-boxes+velocity", "det-boxes+futures")   # with --detections CKPT
AGENT_DIM = 2 + 2 + 2 + 3 + 2 + 12 + 6  # xy, log size, sin/cos yaw, class, velocity, future (6 × 2), its mask
VELOCITY = slice(9, 11)                  # the columns ``gt-boxes`` does not see
FUTURE = slice(11, AGENT_DIM)            # the columns only ``gt-boxes+futures`` sees


def agent_features(labels, lrows: np.ndarray, n: int, velocity: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth agents of frames ``lrows`` of ``labels`` -> (F, n, AGENT_DIM) float32 features of
    the n nearest (by centre distance, ego frame) and their (F, n) bool mask. ``velocity`` (A, 2) m/s
    per annotation replaces the velocity columns (default: the displacement to the next key frame)."""
    A = np.zeros((len(lrows), n, AGENT_DIM), np.float32)
    M = np.zeros((len(lrows), n), bool)
    for i, lr in enumerate(lrows):
        s, e = labels.offsets[lr], labels.offsets[lr + 1]
        a = s + np.argsort(np.hypot(labels.xy[s:e, 0], labels.xy[s:e, 1]), kind="stable")[:n]
        k = len(a)
        fut = (labels.fut[a] - labels.xy[a][:, None]) * labels.fut_mask[a][..., None]
        vel = fut[:, 0] / 0.5 if velocity is None else velocity[a]
        A[i, :k] = np.concatenate([labels.xy[a] / 30.0, np.log(np.maximum(labels.size[a], 0.1)),
                                   np.stack([np.sin(labels.yaw[a]), np.cos(labels.yaw[a])], -1),
                                   np.eye(3)[labels.cls[a]], vel / 10.0, fut.reshape(k, 12) / 10.0,
                                   labels.fut_mask[a]], -1)
        M[i, :k] = True
    return A, M


def past_velocity(pool, labels, rows: np.ndarray, lrows: np.ndarray) -> np.ndarray:
    """(A, 2) m/s, current ego frame: each annotation's displacement from the same instance's
    annotation on the previous key frame of its clip / 0.5 s (what a perfect tracker knows at the
    time); 0 where there is none. ``rows`` pool frame rows, ``lrows`` their rows in ``labels``."""
    X, Y, W = (pool.frames[c].to_numpy()[rows] for c in ("x", "y", "yaw"))
    clip = pool.frames["clip_id"].to_numpy()[rows]
    fidx = pool.frames["frame_idx"].to_numpy()[rows]
    v = np.zeros((len(labels.xy), 2))
    for i in range(1, len(rows)):
        if clip[i] != clip[i - 1] or fidx[i] != fidx[i - 1] + 1:
            continue
        ps, pe = labels.offsets[lrows[i - 1]], labels.offsets[lrows[i - 1] + 1]
        prev = {x: ps + k for k, x in enumerate(labels.instance[ps:pe])}
        c0, s0, c1, s1 = np.cos(W[i - 1]), np.sin(W[i - 1]), np.cos(W[i]), np.sin(W[i])
        for a in range(labels.offsets[lrows[i]], labels.offsets[lrows[i] + 1]):
            b = prev.get(labels.instance[a])
            if b is None:
                continue
            gx = c0 * labels.xy[b, 0] - s0 * labels.xy[b, 1] + X[i - 1] - X[i]
            gy = s0 * labels.xy[b, 0] + c0 * labels.xy[b, 1] + Y[i - 1] - Y[i]
            v[a] = (labels.xy[a] - (c1 * gx + s1 * gy, -s1 * gx + c1 * gy)) / 0.5
    return v


def nearest_detections(outputs, i: int, n: int, score_min: float = 0.3) -> np.ndarray:
    """Indices into ``outputs``' agents of frame ``i``'s detections scoring >= ``score_min``, the
    ``n`` nearest to the ego (by centre distance; ties in output order)."""
    s, e = outputs.agent_offsets[i], outputs.agent_offsets[i + 1]
    idx = s + np.flatnonzero(outputs.agent_score[s:e] >= score_min)
    xy = outputs.agent_xy[idx]
    return idx[np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")[:n]]


def detection_features(outputs, n: int, score_min: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A planner's detections (PlannerOutputs, frames in the pool's order) -> the layout of
    :func:`agent_features`: centre, class, and velocity / future from the most likely mode."""
    F = outputs.n_frames
    A = np.zeros((F, n, AGENT_DIM), np.float32)
    M = np.zeros((F, n), bool)
    for i in range(F):
        a = nearest_detections(outputs, i, n, score_min)
        k = len(a)
        best = outputs.agent_mode_prob[a].argmax(-1)
        fut = outputs.agent_traj[a, best] - outputs.agent_xy[a][:, None]              # (k, 6, 2)
        A[i, :k, 0:2] = outputs.agent_xy[a] / 30.0
        A[i, :k, 5] = 1.0                                                             # cos(yaw = 0)
        A[i, :k, 6:9] = np.eye(3)[outputs.agent_class[a].astype(int)]
        A[i, :k, VELOCITY] = fut[:, 0] / 0.5 / 10.0
        A[i, :k, 11:23] = fut.reshape(k, 12) / 10.0
        A[i, :k, 23:] = 1.0
        M[i, :k] = True
    return A, M


def split_data(pool, oracle, split: str, n_agents: int, detector=None, past: bool = False) -> dict:
    from model.common import ego_state
    ids = list(pool.split(split).clip_ids)
    rows = pool.frame_rows(ids)
    labels = oracle.reveal(ids)
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[rows])
    A, M = agent_features(labels, lrows, n_agents)
    d = {"rows": rows, "labels": labels, "ego": ego_state(pool, rows), "A": A, "M": M}
    if past:  # the same agents with the velocity a perfect tracker knows
        d["P"], _ = agent_features(labels, lrows, n_agents, past_velocity(pool, labels, rows, lrows))
    if detector is not None:
        sp = pool.split(split)
        out = detector.predict(sp, sp.clip_ids, progress=True)
        d["dA"], d["dM"] = detection_features(out, n_agents)
    return d


def input_keys(model: str) -> tuple[str, str, str]:
    """The keys of :func:`split_data`'s dict that ``model`` reads: ego state, agents, their mask."""
    if model.startswith("det-"):
        return "ego", "dA", "dM"
    return "ego", "P" if model == PAST_MODEL else "A", "M"


def make_net(model: str):
    import torch
    from torch import nn

    from model.common import TIMES

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.agents = model != "ego"
            kind = model.split("-", 1)[1] if model != "ego" else model
            self.hide = {"boxes": VELOCITY.start, "boxes+velocity": FUTURE.start,
                         "boxes+past-velocity": FUTURE.start}.get(kind, AGENT_DIM)
            self.enc = nn.Sequential(nn.Linear(AGENT_DIM + 6, 64), nn.ReLU(), nn.Linear(64, 64))
            self.head = nn.Sequential(nn.Linear(6 + (64 if self.agents else 0), 128), nn.ReLU(),
                                      nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, 36))
            self.register_buffer("times", torch.as_tensor(TIMES, dtype=torch.float32), persistent=False)

        def forward(self, ego, A, M):
            x = ego
            if self.agents:
                A = torch.cat([A[..., :self.hide], torch.zeros_like(A[..., self.hide:])], -1)
                h = self.enc(torch.cat([A, ego[:, None].expand(-1, A.shape[1], -1)], -1))
                h = h.masked_fill(~M[..., None], -1e4).max(1).values
                x = torch.cat([ego, torch.where(M.any(1, keepdim=True), h, torch.zeros_like(h))], -1)
            cv = (ego[:, 0] * 10.0)[:, None] * self.times[None]
            base = torch.stack([cv, torch.zeros_like(cv)], -1)[:, None].expand(-1, 3, -1, -1)
            return base + self.head(x).view(-1, 3, 6, 2)

    return Head()


def train(pool, data: dict, model: str, seed: int, steps: int, batch: int = 256, lr: float = 2e-3):
    import torch

    from model.common import command_l1, seed_everything
    seed_everything(seed)
    rows = data["rows"]
    T = torch.from_numpy
    ego, A, M = (T(data[k]) for k in input_keys(model))
    y = T(pool.ego_fut[rows].astype(np.float32))
    m = T(pool.ego_fut_mask[rows].astype(np.float32))
    cmd = T(pool.command_index[rows].astype(np.int64))
    net = make_net(model)
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(int(seed))
    for _ in range(steps):
        b = torch.randint(0, len(rows), (batch,), generator=g)
        loss = command_l1(net(ego[b], A[b], M[b]), cmd[b], y[b], m[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return net.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--eval-splits", default="val,test")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--detections", help="a lidar-bev checkpoint: add the det-* rows from its detections")
    ap.add_argument("--dataroot", help="a nuScenes-format pool (default: the embedded default pool)")
    ap.add_argument("--version", help="its table folder (with --dataroot)")
    args = ap.parse_args(argv)
    import torch

    from curation.api import open_pool
    from curation.metrics import evaluate
    from curation.oracle import Oracle
    from curation.pool.writer import atomic_write_json
    from model.common import outputs_for_rows, set_threads
    set_threads()
    models = [m for m in args.models.split(",") if m]
    known = MODELS + (PAST_MODEL,) + DET_MODELS
    bad = [m for m in models if m not in known]
    if bad:
        raise ActiveADError(f"--models: unknown model '{bad[0]}' (choose from {', '.join(known)})")
    detector = None
    if args.detections:
        from curation.planner import get_planner
        detector = get_planner("lidar-bev").load(args.detections)
        models += [m for m in DET_MODELS if m not in models]
    elif any(m in DET_MODELS for m in models):
        raise ActiveADError("--models: the det-* rows need --detections CKPT")
    pool = open_pool(args.dataroot, args.version)
    oracle = Oracle(pool)
    past = PAST_MODEL in models
    train_data = split_data(pool, oracle, "train", args.agents, detector, past)
    evals = {s: split_data(pool, oracle, s, args.agents, detector, past) for s in args.eval_splits.split(",") if s}
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        for model in models:
            t0 = time.perf_counter()
            net = train(pool, train_data, model, seed, args.steps)
            train_s = time.perf_counter() - t0
            for split, d in evals.items():
                keys = input_keys(model)
                with torch.no_grad():
                    plan = net(*(torch.from_numpy(d[k]) for k in keys)).numpy().astype(np.float64)
                out = outputs_for_rows(pool, d["rows"], plan)
                for metric in ("vad", "geometric"):
                    r = evaluate(pool, out, d["labels"], metric=metric)
                    rows.append({"model": model, "seed": seed, "eval_split": split, "metric": metric,
                                 **{f"L2_{h}": r["L2"][h] for h in ("1s", "2s", "3s", "avg")},
                                 **{f"col_{h}": r["collision"][h] for h in ("1s", "2s", "3s", "avg")},
                                 "L2_by_category": {k: v["L2"]["avg"] for k, v in r["by_category"].items()},
                                 "frames": r["frames"], "train_s": round(train_s, 1)})
                    print(f"seed {seed} {model:17s} {split:4s} {metric:9s} L2 {r['L2']['avg']:.4f} m  "
                          f"col {r['collision']['avg']:.3f} %  ({train_s:.0f} s)", flush=True)
            atomic_write_json(args.out, {"rows": rows, "config": vars(args)}, indent=1)
    import pandas as pd
    df = pd.DataFrame(rows)
    tab = df.groupby(["eval_split", "metric", "model"], sort=False)[["L2_avg", "col_avg"]].median().reset_index()
    base = tab[tab.model == "ego"].set_index(["eval_split", "metric"])
    tab["L2 / ego"] = [r.L2_avg / base.loc[(r.eval_split, r.metric), "L2_avg"] for r in tab.itertuples()]
    tab["col / ego"] = [r.col_avg / base.loc[(r.eval_split, r.metric), "col_avg"] for r in tab.itertuples()]
    print(tab.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/headroom.py")
