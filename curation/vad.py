"""Reading VAD's outputs and infos, and writing VAD infos restricted to a selection.

VAD (hustvl/VAD) test results (``tools/test.py --out``) are a list, one entry per sample in the
dataset's order (infos sorted by timestamp), each ``{'pts_bbox': {...}}`` with ``boxes_3d``
(mmdet3d ``LiDARInstance3DBoxes``), ``scores_3d``, ``labels_3d`` (10 detection classes),
``trajs_3d`` (N, 6 modes, 12 per-step offsets), ``ego_fut_preds`` (3, 6, 2) per-step offsets in
[right, left, straight] order, and optionally ``traj_scores`` (N, 6). All in the LiDAR frame
(x right, y forward); we convert to the ego frame (x forward, y left) with each sample's
``lidar2ego`` transform: boxes and agent paths as points, the ego plan (a path of the LiDAR
sensor) with the lever arm turned along the plan (:func:`lidar_plan_to_ego`), so that it is a path
of the ego origin like ours.

Pickles are read with :mod:`curation.safe_pickle`: only numpy arrays (plain dtypes, built from
validated parts), torch tensors and builtin containers; mmdet3d box classes become
:class:`BoxHolder`; anything else is refused, naming it.
"""

from __future__ import annotations

import math
import os
import pickle

import numpy as np

from curation import safe_pickle
from curation.errors import ActiveADError
from curation.outputs import PlannerOutputs
from curation.pool.nuscenes import ROTATION_NORM_TOL
from curation.pool.rules import quat_matrix  # the one definition (re-exported here)
from curation.safe_pickle import BoxHolder

VAD_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
               "pedestrian", "traffic_cone")
VAD_TO_CLASS = np.array([0, 0, 0, 0, 0, -1, 2, 2, 1, -1], dtype=np.int8)


class VADError(ActiveADError):
    """A VAD pickle that is unsafe, malformed or does not match its infos."""


def load_pickle(path: str):
    """Read an untrusted pickle (VAD results or infos) with :mod:`curation.safe_pickle`: no code runs,
    arrays come only from validated parts, depth and size are bounded; refusals raise VADError."""
    return safe_pickle.load(path, error=VADError)


def _np(x) -> np.ndarray:
    if isinstance(x, BoxHolder):
        return x.array
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ----------------------------------------------------------------------------- plan frames
# VAD's plans and recorded futures are positions of the LiDAR sensor in the current LIDAR_TOP frame
# (x right, y forward; converter get_global_sensor_pose), ours are positions of the ego origin in
# the current ego frame (x forward, y left). The LiDAR sits at the calibration's lever arm l (in
# our simulated pool 0.944 m ahead of the ego origin), which turns with the vehicle: at waypoint t
# the LiDAR is at o_t + R(θ_t)·l, θ_t the plan's heading there (curation.metrics.plan_heading).
# In the current LiDAR frame that is q_t = A·(o_t + R(θ_t)·l − l), A the xy block of the
# calibration rotation's inverse. Converting back solves o_t = A⁻¹·q_t + l − R(θ_t)·l step by step
# in closed form, so that the two functions are inverses of each other.


def _calibration(l2e_t, l2e_q, n: int):
    l2e_t = np.broadcast_to(np.asarray(l2e_t, dtype=np.float64), (n, 3))
    R = quat_matrix(np.broadcast_to(np.asarray(l2e_q, dtype=np.float64), (n, 4)))
    return np.swapaxes(R, -1, -2)[:, :2, :2], l2e_t[:, :2]


def _turned_lever(o: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """(N, K, T, 2) ego-frame paths, (N, 2) lever arms -> R(θ_t)·l (N, K, T, 2)."""
    from curation.metrics import plan_heading

    N, K, T, _ = o.shape
    th = plan_heading(o.reshape(N * K, T, 2)).reshape(N, K, T)
    c, s = np.cos(th), np.sin(th)
    lx, ly = lever[:, None, None, 0], lever[:, None, None, 1]
    return np.stack([c * lx - s * ly, s * lx + c * ly], -1)


def ego_plan_to_lidar(plan, l2e_t, l2e_q) -> np.ndarray:
    """Ego-origin plans (N, [K,] T, 2) in the current ego frame -> LiDAR paths in the current
    LIDAR_TOP frame, VAD's convention, same shape. l2e_t (N, 3) or (3,), l2e_q (N, 4) or (4,) wxyz."""
    plan = np.asarray(plan, dtype=np.float64)
    N, T = plan.shape[0], plan.shape[-2]
    o = plan.reshape(N, -1, T, 2)
    A, lever = _calibration(l2e_t, l2e_q, N)
    d = o + _turned_lever(o, lever) - lever[:, None, None, :]
    return np.einsum("nij,nktj->nkti", A, d).reshape(plan.shape)


def lidar_plan_to_ego(plan, l2e_t, l2e_q, min_step: float = 0.05) -> np.ndarray:
    """Inverse of :func:`ego_plan_to_lidar`: LiDAR paths (N, [K,] T, 2) in the current LIDAR_TOP
    frame -> ego-origin plans in the current ego frame.

    Step by step: with the LiDAR at L_t (ego frame) and the previous origin o_{t-1}, the segment
    o_{t-1} -> o_t of length s and heading θ satisfies L_t - o_{t-1} = R(θ)·(s + l_x, l_y), which
    gives s and θ in closed form; a segment shorter than ``min_step`` keeps the previous heading, as
    :func:`curation.metrics.plan_heading` does (the default is that function's).
    """
    plan = np.asarray(plan, dtype=np.float64)
    N, T = plan.shape[0], plan.shape[-2]
    q = plan.reshape(N, -1, T, 2)
    K = q.shape[1]
    A, lever = _calibration(l2e_t, l2e_q, N)
    L = np.einsum("nij,nktj->nkti", np.linalg.inv(A), q) + lever[:, None, None, :]
    lx, ly = (np.broadcast_to(lever[:, None, i], (N, K)) for i in (0, 1))
    o = np.empty_like(L)
    prev, th_prev = np.zeros((N, K, 2)), np.zeros((N, K))
    for t in range(T):
        D = L[:, :, t] - prev
        s = np.sqrt(np.maximum(D[..., 0] ** 2 + D[..., 1] ** 2 - ly ** 2, 0.0)) - lx
        th = np.arctan2(D[..., 1], D[..., 0]) - np.arctan2(ly, s + lx)
        th = np.where(s >= min_step, th, th_prev)
        c, sn = np.cos(th), np.sin(th)
        o[:, :, t] = L[:, :, t] - np.stack([c * lx - sn * ly, sn * lx + c * ly], -1)
        prev, th_prev = o[:, :, t], th
    return o.reshape(plan.shape)


def infos_list(infos, path: str = "<infos>") -> list[dict]:
    """The per-sample records of a VAD infos pickle, in VAD's dataset order (sorted by timestamp)."""
    recs = infos.get("infos") if isinstance(infos, dict) else infos
    if not isinstance(recs, list) or not all(isinstance(r, dict) for r in recs):
        raise VADError(f"{path}: expected dict(infos=[...]) or a list of sample dicts")
    seen: dict = {}
    for i, r in enumerate(recs):
        for k in ("token", "lidar2ego_translation", "lidar2ego_rotation"):
            if k not in r:
                raise VADError(f"{path}: infos record {i} lacks field '{k}'")
        tok = str(r["token"])
        if tok in seen:
            raise VADError(f"{path}: infos records {seen[tok]} and {i} share the token '{tok[:60]}'")
        seen[tok] = i
        ts = r.get("timestamp", 0)
        if isinstance(ts, bool) or not isinstance(ts, (int, float, np.integer, np.floating)) or not math.isfinite(ts):
            raise VADError(f"{path}: infos record {i} ('{tok[:60]}') field 'timestamp' is {str(ts)[:40]!r}, "
                           "not a finite number (µs)")
    return sorted(recs, key=lambda r: r.get("timestamp", 0)) if all("timestamp" in r for r in recs) else list(recs)


def _calibration_of(info: dict, i: int, path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,), q (4,)) of an infos record's lidar2ego, checked: finite, a 3-vector and a
    unit wxyz quaternion (within ROTATION_NORM_TOL); else one VADError naming the record and field."""
    for k, n in (("lidar2ego_translation", 3), ("lidar2ego_rotation", 4)):
        try:
            a = np.asarray(info[k], dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (n,) or not np.isfinite(a).all() or np.abs(a).max() > MAX_ABS or (
                n == 4 and abs(np.linalg.norm(a) - 1.0) > ROTATION_NORM_TOL):
            want = "3 finite numbers (m)" if n == 3 else "a unit quaternion (4 numbers, wxyz)"
            raise VADError(f"{path}: infos record {i} ('{str(info['token'])[:60]}') field '{k}' is not {want}: "
                           f"{str(info[k])[:60]}")
        if n == 3:
            t = a
        else:
            q = a
    return quat_matrix(q), t, q


def _array(pb: dict, key: str, i: int, token, path: str, shape=None) -> np.ndarray:
    """``pts_bbox[key]`` as float64 (reshaped to ``shape`` if given); a value that is not numeric or
    does not fit is one VADError naming the file, sample, token and field."""
    try:
        a = _np(pb[key]).astype(np.float64)
        return a if shape is None else a.reshape(shape)
    except (TypeError, ValueError) as e:
        shape_of = getattr(_np(pb[key]), "shape", "?") if not isinstance(e, TypeError) else "?"
        raise VADError(f"{path}: sample {i} ('{str(token)[:60]}') field 'pts_bbox.{key}' (shape {shape_of}) "
                       f"does not fit: {str(e).splitlines()[0][:80]}") from None


MAX_ABS = 1e6  # m (or a score): a VAD output beyond this is not a measurement (it would overflow the frame changes)


def _check_finite(a: np.ndarray, path: str, i: int, token, key: str) -> None:
    """A VADError naming the file, sample, token, field and index of the first NaN, infinity or value
    beyond ±MAX_ABS in ``a``."""
    bad = ~np.isfinite(a) | (np.abs(np.nan_to_num(a)) > MAX_ABS) if a.size else np.zeros(0, bool)
    if bad.any():
        at = tuple(int(j) for j in np.argwhere(bad)[0])
        raise VADError(f"{path}: sample {i} ('{token}') 'pts_bbox.{key}' holds {float(a[at])} at {at}, not a finite "
                       f"number within ±{MAX_ABS:g}")


def vad_to_outputs(results, infos, results_path: str = "<results>", infos_path: str = "<infos>",
                   score_min: float = 0.0) -> tuple[PlannerOutputs, bool]:
    """VAD test results + infos -> (PlannerOutputs in our ego frame, whether mode scores were present)."""
    if not isinstance(results, list):
        raise VADError(f"{results_path}: expected a list with one entry per sample, got {type(results).__name__}")
    recs = infos_list(infos, infos_path)
    if len(recs) != len(results):
        raise VADError(f"{results_path}: {len(results)} samples, but {infos_path} has {len(recs)} infos records")
    tokens, plans, counts, xy_l, score_l, cls_l, traj_l, prob_l, vel_l = [], [], [], [], [], [], [], [], []
    had_scores = True
    for i, (res, info) in enumerate(zip(results, recs, strict=True)):
        pb = res.get("pts_bbox", res) if isinstance(res, dict) else None
        if not isinstance(pb, dict):
            raise VADError(f"{results_path}: sample {i} is not a dict with 'pts_bbox'")
        for k in ("boxes_3d", "scores_3d", "labels_3d", "trajs_3d", "ego_fut_preds"):
            if k not in pb:
                raise VADError(f"{results_path}: sample {i} ('{info['token']}') lacks 'pts_bbox.{k}'")
        R, t, q = _calibration_of(info, i, infos_path)
        tok = info["token"]
        ego = _array(pb, "ego_fut_preds", i, tok, results_path)
        if ego.shape != (3, 6, 2):
            raise VADError(f"{results_path}: sample {i} 'ego_fut_preds' has shape {ego.shape}, expected (3, 6, 2)")
        _check_finite(ego, results_path, i, tok, "ego_fut_preds")
        plans.append(lidar_plan_to_ego(np.cumsum(ego, axis=1)[None], t, q)[0])
        scores = _array(pb, "scores_3d", i, tok, results_path, (-1,))
        boxes = _array(pb, "boxes_3d", i, tok, results_path)
        if boxes.ndim != 2:
            boxes = _array(pb, "boxes_3d", i, tok, results_path, (0, 9) if boxes.size == 0 else (1, -1))
        if boxes.shape[1] < 7:
            raise VADError(f"{results_path}: sample {i} ('{str(tok)[:60]}') field 'pts_bbox.boxes_3d' has "
                           f"{boxes.shape[1]} columns, expected 7 or 9 (x, y, z, w, l, h, yaw[, vx, vy])")
        labels_f = _array(pb, "labels_3d", i, tok, results_path, (-1,))
        n = len(scores)
        trajs = _array(pb, "trajs_3d", i, tok, results_path, (n, -1, 12)) if n else np.zeros((0, 6, 12))
        if boxes.shape[0] != n or labels_f.shape[0] != n or trajs.shape[0] != n:
            raise VADError(f"{results_path}: sample {i} has {boxes.shape[0]} boxes, {n} scores, {labels_f.shape[0]} "
                           f"labels and {trajs.shape[0]} trajectories")
        bad = ~np.isfinite(labels_f) | (labels_f != np.round(labels_f)) | (labels_f < 0) | (labels_f >= len(VAD_CLASSES))
        if bad.any():
            raise VADError(f"{results_path}: sample {i} 'labels_3d' holds {labels_f[bad][0]}, not a class 0..9")
        labels = labels_f.astype(np.int64)
        if n and trajs.shape[1] == 0:
            raise VADError(f"{results_path}: sample {i} ('{str(tok)[:60]}') field 'pts_bbox.trajs_3d' holds no "
                           "modes (shape (n, 0)); expected (n, modes × 12)")
        # (a box's velocity may be NaN: the import then carries no velocities)
        for k, a in (("boxes_3d", boxes[:, :7]), ("scores_3d", scores), ("trajs_3d", trajs)):
            _check_finite(a, results_path, i, info["token"], k)
        K = trajs.shape[1]
        if "traj_scores" in pb and pb["traj_scores"] is not None:
            ts = _array(pb, "traj_scores", i, tok, results_path, (n, K))
            _check_finite(ts, results_path, i, info["token"], "traj_scores")
            if ts.size and ts.min() >= 0 and ts.max() <= 1:
                prob = ts / np.maximum(ts.sum(1, keepdims=True), 1e-12)
                prob[ts.sum(1) <= 0] = 1.0 / K
            else:
                e = np.exp(ts - ts.max(1, keepdims=True)) if ts.size else ts
                prob = e / e.sum(1, keepdims=True) if ts.size else ts
        else:
            had_scores = False
            prob = np.full((n, K), 1.0 / K)
        cls = VAD_TO_CLASS[labels] if n else np.zeros(0, np.int8)
        keep = (cls >= 0) & (scores >= score_min)
        centre = boxes[keep, :3] @ R.T + t
        pos_l = boxes[keep, None, None, :2] + np.cumsum(trajs[keep].reshape(-1, K, 6, 2), axis=2)
        pos3 = np.concatenate([pos_l, np.broadcast_to(boxes[keep, None, None, 2:3], pos_l.shape[:-1] + (1,))], -1)
        traj_e = (pos3 @ R.T + t)[..., :2]
        if vel_l is not None:  # vx, vy (m/s, LiDAR frame, horizontal): rotated, not moved
            if boxes.shape[1] >= 9:
                vel_l.append(boxes[keep, 7:9] @ R[:2, :2].T)
            elif n:
                vel_l = None  # a sample's boxes without velocities: the import carries none
            else:
                vel_l.append(np.zeros((0, 2)))
        tokens.append(str(info["token"]))
        counts.append(int(keep.sum()))
        xy_l.append(centre[:, :2])
        score_l.append(np.clip(scores[keep], 0.0, 1.0))
        cls_l.append(cls[keep])
        traj_l.append(traj_e)
        prob_l.append(prob[keep])
    K = traj_l[0].shape[1] if traj_l and traj_l[0].size else 6
    vel = np.concatenate(vel_l) if vel_l else None
    if vel is not None and not np.isfinite(vel).all():
        vel = None  # a NaN velocity (a box without a neighbour): none imported
    out = PlannerOutputs(
        sample_token=np.asarray(tokens, dtype=str), ego_plan=np.asarray(plans).reshape(-1, 3, 6, 2),
        agent_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        agent_xy=np.concatenate(xy_l) if xy_l else np.zeros((0, 2)),
        agent_score=np.concatenate(score_l) if score_l else np.zeros(0),
        agent_class=np.concatenate(cls_l) if cls_l else np.zeros(0),
        agent_traj=np.concatenate([x.reshape(-1, K, 6, 2) for x in traj_l]) if traj_l else np.zeros((0, 6, 6, 2)),
        agent_mode_prob=np.concatenate([x.reshape(-1, K) for x in prob_l]) if prob_l else np.zeros((0, 6)),
        agent_velocity=vel)
    return out, had_scores


def infos_subset(infos, clip_ids, path: str = "<infos>"):
    """The same infos structure (metadata kept) with only the samples whose ``scene_token`` is in
    ``clip_ids``."""
    want = set(map(str, clip_ids))
    recs = infos.get("infos") if isinstance(infos, dict) else infos
    if not isinstance(recs, list):
        raise VADError(f"{path}: expected dict(infos=[...]) or a list of sample dicts")
    for i, r in enumerate(recs):
        if not isinstance(r, dict) or "scene_token" not in r:
            raise VADError(f"{path}: infos record {i} lacks field 'scene_token'")
    kept = [r for r in recs if str(r["scene_token"]) in want]
    found = {str(r["scene_token"]) for r in kept}
    missing = sorted(want - found)
    if missing:
        raise VADError(f"{path}: {len(missing)} selected clip(s) have no sample in the infos, first {missing[0]}")
    if isinstance(infos, dict):
        out = dict(infos)
        out["infos"] = kept
        return out
    return kept


def write_pickle(path: str, obj) -> None:
    """Atomic pickle write (protocol 4)."""
    from curation.io import atomic_write_bytes
    atomic_write_bytes(os.path.abspath(path), pickle.dumps(obj, protocol=4))
