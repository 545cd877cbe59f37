"""Open-loop planning metrics (DESIGN.md §3, Evaluation): ``evaluate(..., metric="vad"|"geometric")``.

``metric="vad"`` (the default) is VAD's own computation, step by step: :mod:`curation.metrics_vad`.
``metric="geometric"`` is the kernel of this module, exact box geometry in our ego frame:

Everything is in the current ego frame (x forward, y left), metres. Key frames count only if all 6
future steps are recorded. L2@k s is the mean over the first 2k waypoints of ‖plan − recorded‖.
Collision: the labeled vehicle and pedestrian boxes (cyclists are nuScenes ``vehicle.*``) at each
future step are drawn as rotated rectangles on a 200 × 200 grid at 0.5 m centred on the ego (a cell
is occupied when its centre lies inside a box); the ego box 4.084 m × 1.85 m, shifted 0.5 m forward,
is rasterised once and translated (not rotated) to each waypoint by whole cells, indices clipped to
the grid, as VAD does. A step collides when any cell under the ego box is occupied; steps where the
recorded trajectory itself collides count as 0; collision@k s is the mean over steps 1..2k, in %.
``collision_rotated`` turns the ego box with the plan's heading (exact cell-centre test, no clipping).
"""

from __future__ import annotations

import numpy as np

from curation.errors import ActiveADError
from curation.outputs import PlannerOutputs
from curation.pool import Pool

GRID_MIN = -50.0
GRID_RES = 0.5
GRID_SIZE = 200
EGO_LENGTH = 4.084
EGO_WIDTH = 1.85
EGO_SHIFT = 0.5
HORIZONS = (1, 2, 3)
VAD_BOX_RANGE = (30.0, 15.0)  # VAD's test-time object range filter: |forward| <= 30 m, |lateral| <= 15 m
CHUNK_FRAMES = 128


# ----------------------------------------------------------------------------- kernels
def l2_by_horizon(plan: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(F, 6, 2), (F, 6, 2) -> (F, 3): mean error over the first 2, 4, 6 waypoints."""
    err = np.linalg.norm(plan - gt, axis=-1)
    c = np.cumsum(err, axis=1)
    return np.stack([c[:, 2 * k - 1] / (2 * k) for k in HORIZONS], axis=1)


def rect_cells(center: np.ndarray, size: np.ndarray, yaw: np.ndarray):
    """Grid cells whose centres lie inside rotated rectangles.

    center (N, 2) m, size (N, 2) [length, width] m, yaw (N,) rad. Returns (rect index, i, j) int64
    arrays; i indexes x (forward), j indexes y (left); cells outside the grid are dropped.
    """
    center, size, yaw = (np.asarray(a, dtype=np.float64) for a in (center, size, yaw))
    n = center.shape[0]
    if n == 0:
        e = np.zeros(0, np.int64)
        return e, e, e
    half_diag = 0.5 * np.hypot(size[:, 0], size[:, 1])
    win = (2 * np.ceil(half_diag / GRID_RES) + 2).astype(np.int64)
    out_r, out_i, out_j = [], [], []
    for w in np.unique(win):
        sel = np.flatnonzero(win == w)
        for s in range(0, len(sel), max(1, 400_000 // int(w * w))):
            idx = sel[s:s + max(1, 400_000 // int(w * w))]
            c = center[idx]
            i0 = np.floor((c - GRID_MIN) / GRID_RES).astype(np.int64) - w // 2       # (n, 2)
            ar = np.arange(w)
            ii = i0[:, 0, None, None] + ar[None, :, None]                             # (n, w, 1)
            jj = i0[:, 1, None, None] + ar[None, None, :]                             # (n, 1, w)
            dx = GRID_MIN + (ii + 0.5) * GRID_RES - c[:, 0, None, None]
            dy = GRID_MIN + (jj + 0.5) * GRID_RES - c[:, 1, None, None]
            cs, sn = np.cos(yaw[idx])[:, None, None], np.sin(yaw[idx])[:, None, None]
            u = cs * dx + sn * dy
            v = -sn * dx + cs * dy
            inside = (np.abs(u) <= size[idx, 0, None, None] / 2) & (np.abs(v) <= size[idx, 1, None, None] / 2)
            inside &= (ii >= 0) & (ii < GRID_SIZE) & (jj >= 0) & (jj < GRID_SIZE)
            r, a, b = np.nonzero(inside)
            out_r.append(idx[r])
            out_i.append(i0[r, 0] + a)
            out_j.append(i0[r, 1] + b)
    return np.concatenate(out_r), np.concatenate(out_i), np.concatenate(out_j)


def ego_box_cells() -> np.ndarray:
    """(M, 2) cell indices (i, j) of the ego box at the origin: centres inside 4.084 × 1.85 m,
    shifted 0.5 m forward (32 cells)."""
    r, i, j = rect_cells(np.array([[EGO_SHIFT, 0.0]]), np.array([[EGO_LENGTH, EGO_WIDTH]]), np.zeros(1))
    return np.stack([i, j], axis=1)


def occupancy(fut: np.ndarray, fut_mask: np.ndarray, size: np.ndarray, fut_yaw: np.ndarray,
              frame: np.ndarray, n_frames: int) -> np.ndarray:
    """Occupancy (n_frames, 6, 200, 200) bool from agent futures.

    fut (A, 6, 2) centres, fut_mask (A, 6), size (A, 2) [l, w], fut_yaw (A, 6), frame (A,) row in
    0..n_frames-1.
    """
    T = fut.shape[1] if fut.ndim == 3 else 6
    occ = np.zeros((n_frames, T, GRID_SIZE, GRID_SIZE), dtype=bool)
    a, t = np.nonzero(fut_mask)
    r, i, j = rect_cells(fut[a, t], size[a], fut_yaw[a, t])
    occ[frame[a[r]], t[r], i, j] = True
    return occ


def collide_translated(traj: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """VAD's box test: traj (F, T, 2), occ (F, T, H, W) -> (F, T) bool."""
    cells = ego_box_cells()                                                   # (M, 2)
    shift = np.floor(traj / GRID_RES).astype(np.int64)                        # (F, T, 2)
    ij = np.clip(cells[None, None] + shift[:, :, None, :], 0, GRID_SIZE - 1)  # (F, T, M, 2)
    F, T = traj.shape[:2]
    f = np.arange(F)[:, None, None]
    t = np.arange(T)[None, :, None]
    return occ[f, t, ij[..., 0], ij[..., 1]].any(axis=-1)


def plan_heading(traj: np.ndarray, min_step: float = 0.05) -> np.ndarray:
    """(F, T, 2) -> (F, T) heading of each segment from the previous waypoint (origin first);
    segments shorter than ``min_step`` m keep the previous heading (0 at the start)."""
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], axis=1)
    d = traj - prev
    ok = np.hypot(d[..., 0], d[..., 1]) >= min_step
    raw = np.arctan2(d[..., 1], d[..., 0])
    T = traj.shape[1]
    last = np.maximum.accumulate(np.where(ok, np.arange(T)[None, :], -1), axis=1)
    return np.where(last >= 0, np.take_along_axis(raw, np.maximum(last, 0), axis=1), 0.0)


def collide_rotated(traj: np.ndarray, occ: np.ndarray) -> np.ndarray:
    """Ego box turned with the plan's heading: traj (F, T, 2), occ (F, T, H, W) -> (F, T) bool."""
    F, T = traj.shape[:2]
    th = plan_heading(traj).reshape(-1)
    p = traj.reshape(-1, 2)
    c = p + EGO_SHIFT * np.stack([np.cos(th), np.sin(th)], axis=1)
    n = F * T
    r, i, j = rect_cells(c, np.tile([EGO_LENGTH, EGO_WIDTH], (n, 1)), th)
    hit = occ.reshape(n, GRID_SIZE, GRID_SIZE)[r, i, j]
    out = np.zeros(n, dtype=bool)
    np.logical_or.at(out, r[hit], True)
    return out.reshape(F, T)


def collision_by_horizon(pred_coll: np.ndarray, gt_coll: np.ndarray) -> np.ndarray:
    """(F, 6), (F, 6) bool -> (F, 3) float: mean over steps 1..2k of (pred & not gt)."""
    ind = (pred_coll & ~gt_coll).astype(np.float64)
    c = np.cumsum(ind, axis=1)
    return np.stack([c[:, 2 * k - 1] / (2 * k) for k in HORIZONS], axis=1)


# ----------------------------------------------------------------------------- orchestration
def frame_metrics(plan: np.ndarray, gt: np.ndarray, labels_rows, labels, box_range=VAD_BOX_RANGE,
                  min_lidar_pts: int = 1) -> dict[str, np.ndarray]:
    """Per-frame L2 (F, 3) and collision indicators (F, 3) for plans (F, 6, 2) against recorded
    futures gt (F, 6, 2) and the labels of each frame (``labels_rows`` (F,) rows into ``labels``)."""
    F = plan.shape[0]
    out = {"L2": l2_by_horizon(plan, gt), "collision": np.zeros((F, 3)), "collision_rotated": np.zeros((F, 3))}
    sub = labels.take(labels_rows)
    keep = np.isin(sub.cls, (0, 1, 2)) & (sub.num_lidar_pts >= min_lidar_pts)
    if box_range is not None:
        keep &= (np.abs(sub.xy[:, 0]) <= box_range[0]) & (np.abs(sub.xy[:, 1]) <= box_range[1])
    fa = sub.frame_of_agent()
    for s in range(0, F, CHUNK_FRAMES):
        e = min(F, s + CHUNK_FRAMES)
        a = np.flatnonzero(keep & (fa >= s) & (fa < e))
        occ = occupancy(sub.fut[a], sub.fut_mask[a], sub.size[a], sub.fut_yaw[a], fa[a] - s, e - s)
        p, g = plan[s:e], gt[s:e]
        out["collision"][s:e] = collision_by_horizon(collide_translated(p, occ), collide_translated(g, occ))
        out["collision_rotated"][s:e] = collision_by_horizon(collide_rotated(p, occ), collide_rotated(g, occ))
    return out


def _summary(per: dict[str, np.ndarray], sel: np.ndarray) -> dict:
    n = int(sel.sum())
    res = {}
    for key, scale in (("L2", 1.0), ("collision", 100.0), ("collision_rotated", 100.0)):
        if n == 0:
            res[key] = {"1s": None, "2s": None, "3s": None, "avg": None}
            continue
        m = per[key][sel].mean(axis=0) * scale
        res[key] = {"1s": float(m[0]), "2s": float(m[1]), "3s": float(m[2]), "avg": float(m.mean())}
    res["frames"] = n
    return res


METRICS = ("vad", "geometric")


def evaluate(pool: Pool, outputs: PlannerOutputs, labels, box_range=VAD_BOX_RANGE,
             min_lidar_pts: int = 1, metric: str = "vad") -> dict:
    """Planning metrics for ``outputs`` on the frames of ``pool`` it covers.

    ``metric``: "vad" (VAD's computation in the LiDAR frame, :mod:`curation.metrics_vad`; the plan
    of VAD's LiDAR-path command is scored; ``box_range`` is VAD's own there) or "geometric" (this
    module's exact boxes in the ego frame; the plan of the pool's command is scored). Only frames
    with 6 valid future steps count. ``labels`` (curation.oracle.Labels) must cover those frames.
    Returns ``{"metric", "L2", "collision", "collision_rotated": {"1s","2s","3s","avg"}, "frames",
    "by_condition": {day, night, sunny, rainy}, "by_category": {S, L, R, O}}``; L2 in m, collision
    in %; groups without frames hold None.
    """
    if metric not in METRICS:
        raise ActiveADError(f"unknown metric '{metric}' (choose from {', '.join(METRICS)})")
    prow = pool.rows_for_tokens(outputs.sample_token)
    inpool = prow >= 0
    if not inpool.any():
        raise ActiveADError(f"none of the {outputs.n_frames} output frames belongs to the pool "
                            f"({pool.source.dataroot}, split {pool.source.split})")
    orow = np.flatnonzero(inpool)
    prow = prow[inpool]
    valid = pool.ego_fut_mask[prow].all(axis=1)
    orow, prow = orow[valid], prow[valid]
    lrow = labels.rows_for_tokens(outputs.sample_token[orow])
    if (lrow < 0).any():
        tok = outputs.sample_token[orow][np.flatnonzero(lrow < 0)[0]]
        raise ActiveADError(f"labels lack frame with sample_token {tok}")
    if metric == "vad":
        from curation.metrics_vad import frame_metrics as vad_frame_metrics
        per = vad_frame_metrics(pool, prow, outputs.ego_plan[orow], labels, lrow, min_lidar_pts)
    else:
        cmd = pool.command_index[prow].astype(np.int64)
        plan = outputs.ego_plan[orow, cmd].astype(np.float64)
        per = frame_metrics(plan, pool.ego_fut[prow], lrow, labels, box_range, min_lidar_pts)
    clips = pool.clips.loc[pool.frames["clip_id"].to_numpy()[prow]]
    res = {"metric": metric, **_summary(per, np.ones(len(prow), bool))}
    light, weather, cat = (clips[c].to_numpy() for c in ("lighting", "weather", "category"))
    res["by_condition"] = {"day": _summary(per, light == "day"), "night": _summary(per, light == "night"),
                           "sunny": _summary(per, weather == "sunny"), "rainy": _summary(per, weather == "rainy")}
    res["by_category"] = {c: _summary(per, cat == c) for c in ("S", "L", "R", "O")}
    return res
