"""Perception and prediction metrics of planner outputs against labels: nuScenes detection AP and TP
errors, and motion minADE / minFDE / miss rate over the K modes.

Detection follows the nuScenes devkit (``nuscenes/eval/detection/algo.py``: ``accumulate``,
``calc_ap``, ``calc_tp``; ``eval/common/utils.py``: ``cummean``):

- Boxes: labels with at least one LiDAR point; labels and predictions within the class range of the
  ego (nuScenes' ``class_range``: vehicle as car 50 m, pedestrian 40 m, cyclist as bicycle 40 m;
  distance < range). Positions are metres in the ego frame of their key frame.
- Matching per class and distance threshold d ∈ {0.5, 1, 2, 4} m: predictions in descending score
  (ties: the later one first, as the devkit's ``sorted(...)[::-1]``), each takes the nearest untaken
  label of its frame (centre distance in the ground plane; the first on ties) if closer than d.
- AP: precision and confidence interpolated at 101 recall points (``right=0``); AP = mean of
  max(precision − 0.1, 0) over the recall points above 0.1, divided by 0.9. mAP = mean over
  classes and thresholds. A class without labels has AP None and stays out of the mean (the devkit
  would count 0).
- TP errors at d = 2 m: the cumulative mean of the matched error, interpolated to the confidences
  of the recall points, averaged from recall 0.1 to the maximum recall reached (1 if below 0.1).
  ATE (centre distance, m) always; ASE (1 − aligned IoU of length × width), AOE (|yaw difference|,
  rad) and AVE (m/s; the label velocity from its +0.5 s future position) only where the outputs
  carry ``agent_size`` (A, 2), ``agent_yaw`` (A,) or ``agent_velocity`` (A, 2).
- Motion, on the agents matched at 2 m that have at least one recorded future step: per mode the
  mean (ADE) and the last-valid-step (FDE) distance of ``agent_traj`` to the label's future
  centres; minADE and minFDE are minima over the K modes; miss when minFDE > 2 m. Means per class
  and over all classes.
"""

from __future__ import annotations

import numpy as np

from curation.errors import ActiveADError
from curation.outputs import AGENT_CLASSES

DIST_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
TP_THRESHOLD = 2.0
MISS_THRESHOLD = 2.0
CLASS_RANGE = {"vehicle": 50.0, "pedestrian": 40.0, "cyclist": 40.0}
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
N_RECALL = 101
STEP_S = 0.5
CHUNK_CELLS = 1 << 22
TP_FIELDS = {"ATE": None, "ASE": "agent_size", "AOE": "agent_yaw", "AVE": "agent_velocity"}


# ----------------------------------------------------------------------------- kernels
def score_order(score: np.ndarray) -> np.ndarray:
    """(P,) indices by descending score, ties by descending index (the devkit's order)."""
    score = np.asarray(score, dtype=np.float64)
    return np.lexsort((np.arange(score.size), score))[::-1]


def _csr(frame: np.ndarray, n_frames: int, order: np.ndarray):
    """Members of each frame in ``order``: (members sorted by frame, starts (n_frames+1,))."""
    idx = order[np.argsort(frame[order], kind="stable")]
    starts = np.concatenate([[0], np.cumsum(np.bincount(frame, minlength=n_frames))])
    return idx, starts


def greedy_match(pred_frame, pred_xy, pred_score, gt_frame, gt_xy, threshold: float, n_frames: int | None = None):
    """nuScenes' greedy centre-distance matching within each frame.

    pred_frame (P,) int, pred_xy (P, 2) m, pred_score (P,); gt_frame (G,) int, gt_xy (G, 2) m.
    Returns (match (P,) int64: the label index or -1, dist (P,) float64: distance to it, NaN if none).
    Predictions go in :func:`score_order`; each takes the nearest untaken label of its frame (the
    lowest index on ties) when the distance is < threshold. Vectorised over frames: step j matches
    every frame's j-th prediction at once.
    """
    pred_frame = np.asarray(pred_frame, np.int64)
    gt_frame = np.asarray(gt_frame, np.int64)
    pred_xy = np.asarray(pred_xy, np.float64).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, np.float64).reshape(-1, 2)
    P = pred_frame.size
    match = np.full(P, -1, np.int64)
    dist = np.full(P, np.nan)
    if P == 0 or gt_frame.size == 0:
        return match, dist
    F = int(max(pred_frame.max(), gt_frame.max()) + 1) if n_frames is None else int(n_frames)
    p_idx, p_start = _csr(pred_frame, F, score_order(pred_score))
    g_idx, g_start = _csr(gt_frame, F, np.arange(gt_frame.size))
    p_cnt, g_cnt = np.diff(p_start), np.diff(g_start)
    frames = np.flatnonzero((p_cnt > 0) & (g_cnt > 0))
    frames = frames[np.argsort(p_cnt[frames], kind="stable")]      # similar counts share a padded chunk
    for fs in _chunks(frames, p_cnt, g_cnt):
        pm, gm = int(p_cnt[fs].max()), int(g_cnt[fs].max())
        pj = np.arange(pm)[None, :]
        gj = np.arange(gm)[None, :]
        p_ok = pj < p_cnt[fs, None]
        g_ok = gj < g_cnt[fs, None]
        pid = np.where(p_ok, p_idx[np.minimum(p_start[fs, None] + pj, P - 1)], -1)
        gid = np.where(g_ok, g_idx[np.minimum(g_start[fs, None] + gj, gt_frame.size - 1)], -1)
        d = np.linalg.norm(pred_xy[pid][:, :, None, :] - gt_xy[gid][:, None, :, :], axis=-1)   # (n, pm, gm)
        d[~np.broadcast_to(g_ok[:, None, :], d.shape)] = np.inf
        taken = np.zeros((fs.size, gm), bool)
        rows = np.arange(fs.size)
        for j in range(pm):                  # the j-th prediction of every frame (pm = max per frame)
            dj = np.where(taken, np.inf, d[:, j, :])
            g = dj.argmin(1)
            dm = dj[rows, g]
            ok = p_ok[:, j] & (dm < threshold)
            taken[rows[ok], g[ok]] = True
            match[pid[ok, j]] = gid[ok, g[ok]]
            dist[pid[ok, j]] = dm[ok]
    return match, dist


def _chunks(frames, p_cnt, g_cnt, cells: int = CHUNK_CELLS):
    """Consecutive runs of ``frames`` whose padded (frames × max preds × max labels) stays <= cells."""
    s = 0
    while s < frames.size:
        pm = gm = 0
        e = s
        while e < frames.size:
            pm2, gm2 = max(pm, int(p_cnt[frames[e]])), max(gm, int(g_cnt[frames[e]]))
            if e > s and (e - s + 1) * pm2 * gm2 > cells:
                break
            pm, gm, e = pm2, gm2, e + 1
        yield frames[s:e]
        s = e


def cummean(x: np.ndarray) -> np.ndarray:
    """Cumulative mean ignoring NaN; all ones if every value is NaN (the devkit's ``cummean``)."""
    x = np.asarray(x, dtype=np.float64)
    if np.isnan(x).all():
        return np.ones(x.size)
    s = np.nancumsum(x)
    c = np.cumsum(~np.isnan(x))
    return np.divide(s, c, out=np.zeros_like(s), where=c != 0)


def precision_recall(tp_sorted: np.ndarray, conf_sorted: np.ndarray, npos: int):
    """(recall (101,), precision (101,), confidence (101,)) from the TP flags and scores in score order;
    all-zero precision and confidence when nothing matched (the devkit's ``no_predictions``)."""
    rec_i = np.linspace(0, 1, N_RECALL)
    tp_sorted = np.asarray(tp_sorted, bool)
    if npos == 0 or not tp_sorted.any():
        return rec_i, np.zeros(N_RECALL), np.zeros(N_RECALL)
    tp = np.cumsum(tp_sorted).astype(np.float64)
    fp = np.cumsum(~tp_sorted).astype(np.float64)
    prec = tp / (tp + fp)
    rec = tp / float(npos)
    return (rec_i, np.interp(rec_i, rec, prec, right=0),
            np.interp(rec_i, rec, np.asarray(conf_sorted, np.float64), right=0))


def average_precision(precision: np.ndarray, min_recall: float = MIN_RECALL,
                      min_precision: float = MIN_PRECISION) -> float:
    """nuScenes' AP of a 101-point interpolated precision curve (the devkit's ``calc_ap``)."""
    p = np.asarray(precision, np.float64)[round(100 * min_recall) + 1:] - min_precision
    return float(np.maximum(p, 0).mean()) / (1.0 - min_precision)


def tp_error(err_matched: np.ndarray, conf_matched: np.ndarray, confidence: np.ndarray,
             min_recall: float = MIN_RECALL) -> float:
    """A TP error (the devkit's match-data interpolation and ``calc_tp``): err_matched and
    conf_matched of the matched predictions in score order, confidence (101,) of the recall points."""
    confidence = np.asarray(confidence, np.float64)
    if len(err_matched) == 0:
        return 1.0
    tmp = cummean(err_matched)
    err_i = np.interp(confidence[::-1], np.asarray(conf_matched, np.float64)[::-1], tmp[::-1])[::-1]
    nz = np.flatnonzero(confidence)
    last = int(nz[-1]) if nz.size else 0
    first = round(100 * min_recall) + 1
    return 1.0 if last < first else float(np.mean(err_i[first:last + 1]))


def wrap_angle(a: np.ndarray, period: float = 2 * np.pi) -> np.ndarray:
    """Smallest absolute angle difference (rad) for a difference ``a``."""
    a = np.mod(np.asarray(a, np.float64) + period / 2, period) - period / 2
    return np.abs(a)


def scale_error(size_gt: np.ndarray, size_pred: np.ndarray) -> np.ndarray:
    """1 − IoU of boxes aligned at the same centre and heading, (M, 2) [length, width] m -> (M,)."""
    a, b = np.asarray(size_gt, np.float64), np.asarray(size_pred, np.float64)[:, :2]
    inter = np.prod(np.minimum(a, b), axis=1)
    union = np.prod(a, axis=1) + np.prod(b, axis=1) - inter
    return 1.0 - inter / np.maximum(union, 1e-12)


def motion_errors(traj: np.ndarray, fut: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """minADE and minFDE over the modes: traj (M, K, T, 2), fut (M, T, 2), mask (M, T) bool with at
    least one True per row. ADE: mean distance over the valid steps; FDE: distance at the last valid
    step. Returns ((M,), (M,)) m."""
    mask = np.asarray(mask, bool)
    err = np.linalg.norm(np.asarray(traj, np.float64) - np.asarray(fut, np.float64)[:, None], axis=-1)   # (M,K,T)
    n = mask.sum(1)
    ade = np.where(mask[:, None], err, 0.0).sum(-1) / np.maximum(n, 1)[:, None]
    last = mask.shape[1] - 1 - np.argmax(mask[:, ::-1], axis=1)
    fde = np.take_along_axis(err, last[:, None, None], axis=2)[..., 0]
    return ade.min(1), fde.min(1)


# ----------------------------------------------------------------------------- orchestration
def _agent_rows(offsets: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(agent indices of these frame rows in row order, the position of each one's row in ``rows``)."""
    starts, counts = offsets[rows], np.diff(offsets)[rows]
    csr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    idx = np.repeat(starts - csr[:-1], counts) + np.arange(csr[-1])
    return idx.astype(np.int64), np.repeat(np.arange(rows.size), counts)


def _boxes(outputs, labels, o_rows, l_rows):
    """Predictions and labels of the common frames (frame = position in ``o_rows``), as dicts of arrays."""
    ai, af = _agent_rows(outputs.agent_offsets, o_rows)
    pred = {"frame": af, "xy": outputs.agent_xy[ai].astype(np.float64), "score": outputs.agent_score[ai],
            "cls": outputs.agent_class[ai].astype(np.int64), "traj": outputs.agent_traj[ai]}
    for key in ("agent_size", "agent_yaw", "agent_velocity"):
        v = getattr(outputs, key, None)
        if v is not None:
            pred[key] = np.asarray(v, np.float64)[ai]
    gi, gf = _agent_rows(labels.offsets, l_rows)
    keep = (labels.cls[gi] >= 0) & (labels.num_lidar_pts[gi] > 0)
    gi, gf = gi[keep], gf[keep]
    vel = (labels.fut[gi, 0] - labels.xy[gi]) / STEP_S
    gt = {"frame": gf, "xy": labels.xy[gi], "cls": labels.cls[gi].astype(np.int64), "size": labels.size[gi],
          "yaw": labels.yaw[gi], "fut": labels.fut[gi], "fut_mask": labels.fut_mask[gi],
          "velocity": np.where(labels.fut_mask[gi, :1], vel, np.nan)}
    return pred, gt


def _sel(d: dict, m: np.ndarray) -> dict:
    return {k: v[m] for k, v in d.items()}


def _motion_summary(ade, fde):
    n = int(ade.size)
    if n == 0:
        return {"minADE": None, "minFDE": None, "MR": None, "agents": 0}
    return {"minADE": float(ade.mean()), "minFDE": float(fde.mean()),
            "MR": float((fde > MISS_THRESHOLD).mean()), "agents": n}


def perception_metrics(outputs, labels, thresholds=DIST_THRESHOLDS, class_range=None) -> dict:
    """Detection AP / TP errors and motion metrics of ``outputs`` on the frames ``labels`` cover.

    Returns ``{"frames", "detection": {"AP": {class: {"0.5", "1.0", "2.0", "4.0", "mean"}}, "mAP",
    "TP": {class: {"ATE", ...}}, "mATE", ..., "labels": {class: n}, "predictions": {class: n}},
    "motion": {class | "all": {"minADE", "minFDE", "MR", "agents"}, "modes": K}}``; values None
    where a class has no labels."""
    class_range = CLASS_RANGE if class_range is None else class_range
    lrow = labels.rows_for_tokens(outputs.sample_token)
    o_rows = np.flatnonzero(lrow >= 0)
    if o_rows.size == 0:
        raise ActiveADError(f"none of the {outputs.n_frames} output frames has labels")
    pred, gt = _boxes(outputs, labels, o_rows, lrow[o_rows])
    F = int(o_rows.size)
    fields = [k for k, f in TP_FIELDS.items() if f is None or f in pred]
    det = {"AP": {}, "TP": {}, "labels": {}, "predictions": {}}
    motion = {}
    all_ade, all_fde = [], []
    for c, name in enumerate(AGENT_CLASSES):
        rng = class_range[name]
        p = _sel(pred, (pred["cls"] == c) & (np.linalg.norm(pred["xy"], axis=1) < rng))
        g = _sel(gt, (gt["cls"] == c) & (np.linalg.norm(gt["xy"], axis=1) < rng))
        npos = int(g["frame"].size)
        det["labels"][name], det["predictions"][name] = npos, int(p["frame"].size)
        order = score_order(p["score"])
        aps = {}
        for th in thresholds:
            match, dist = greedy_match(p["frame"], p["xy"], p["score"], g["frame"], g["xy"], th, F)
            rec, prec, conf = precision_recall(match[order] >= 0, p["score"][order], npos)
            aps[str(float(th))] = average_precision(prec) if npos else None
            if th == TP_THRESHOLD:
                tp_match, tp_conf = match, conf
        if TP_THRESHOLD not in thresholds:
            tp_match, _ = greedy_match(p["frame"], p["xy"], p["score"], g["frame"], g["xy"], TP_THRESHOLD, F)
            _, _, tp_conf = precision_recall(tp_match[order] >= 0, p["score"][order], npos)
        vals = [v for v in aps.values() if v is not None]
        aps["mean"] = float(np.mean(vals)) if vals else None
        det["AP"][name] = aps
        mo = order[tp_match[order] >= 0]                       # matched predictions, in score order
        gi = tp_match[mo]
        errs = {"ATE": np.linalg.norm(p["xy"][mo] - g["xy"][gi], axis=1)}
        if "ASE" in fields:
            errs["ASE"] = scale_error(g["size"][gi], p["agent_size"][mo])
        if "AOE" in fields:
            errs["AOE"] = wrap_angle(g["yaw"][gi] - p["agent_yaw"][mo])
        if "AVE" in fields:
            errs["AVE"] = np.linalg.norm(g["velocity"][gi] - p["agent_velocity"][mo], axis=1)
        det["TP"][name] = {k: (tp_error(errs[k], p["score"][mo], tp_conf) if npos else None) for k in fields}
        has_fut = g["fut_mask"][gi].any(1)
        ade, fde = motion_errors(p["traj"][mo][has_fut], g["fut"][gi][has_fut], g["fut_mask"][gi][has_fut])
        motion[name] = _motion_summary(ade, fde)
        all_ade.append(ade)
        all_fde.append(fde)
    means = [a["mean"] for a in det["AP"].values() if a["mean"] is not None]
    det["mAP"] = float(np.mean(means)) if means else None
    for k in fields:
        v = [t[k] for t in det["TP"].values() if t[k] is not None]
        det[f"m{k}"] = float(np.mean(v)) if v else None
    det["thresholds_m"] = [float(t) for t in thresholds]
    motion["all"] = _motion_summary(np.concatenate(all_ade), np.concatenate(all_fde))
    motion["modes"] = int(outputs.n_modes)
    return {"frames": F, "detection": det, "motion": motion}


def format_perception(res: dict) -> str:
    """Text tables of :func:`perception_metrics`."""
    det, mo = res["detection"], res["motion"]
    ths = [str(float(t)) for t in det["thresholds_m"]]
    tp = [k for k in TP_FIELDS if f"m{k}" in det]

    def f(v, w=8, p=3):
        return f"{'-':>{w}}" if v is None else f"{v:>{w}.{p}f}"

    lines = [f"detection AP (nuScenes centre distance){'':>2}" + "".join(f"{t + ' m':>8}" for t in ths)
             + f"{'mean':>8}" + "".join(f"{k:>8}" for k in tp) + f"{'labels':>8}{'preds':>8}"]
    for name in AGENT_CLASSES:
        a = det["AP"][name]
        lines.append(f"  {name:<39}" + "".join(f(a[t]) for t in ths) + f(a["mean"])
                     + "".join(f(det["TP"][name][k]) for k in tp)
                     + f"{det['labels'][name]:>8}{det['predictions'][name]:>8}")
    lines.append(f"  {'mean (mAP)':<39}" + "".join(f"{'':>8}" for _ in ths) + f(det["mAP"])
                 + "".join(f(det[f'm{k}']) for k in tp))
    lines.append(f"motion over K = {mo['modes']} modes (agents matched at {TP_THRESHOLD:g} m)"
                 f"{'minADE':>9}{'minFDE':>8}{'MR':>8}{'agents':>8}")
    for name in (*AGENT_CLASSES, "all"):
        m = mo[name]
        lines.append(f"  {name:<46}" + f(m["minADE"]) + f(m["minFDE"]) + f(m["MR"]) + f"{m['agents']:>8}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the benchmark's scalars
def perception_summary(res: dict, where: str = "perception metrics") -> dict[str, float]:
    """The scalars of a :func:`perception_metrics` dict that the benchmark keeps (its appendix table),
    metric name -> value, metrics without a value (a class without labels) left out:

    ``mAP``; ``AP_<class>`` (mean over the distance thresholds); ``AP@<d>m`` (mean over the classes
    with labels); ``mATE`` (m) and the other mean TP errors present; ``minADE``, ``minFDE`` (m) and
    ``MR`` (fraction) over every matched agent, and ``minADE@<class>`` etc.; ``agents`` (matched,
    with a future) and ``frames``. A missing or non-numeric field raises ActiveADError naming
    ``where`` and the field (the dict may come from a file)."""
    def get(*keys, optional=False):
        v = res
        for i, k in enumerate(keys):
            if not isinstance(v, dict) or k not in v:
                if optional:
                    return None
                raise ActiveADError(f"{where}: field '{'.'.join(keys[:i + 1])}' is missing")
            v = v[k]
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ActiveADError(f"{where}: field '{'.'.join(keys)}' is {v!r}, not a number or null")
        return v

    out = {"mAP": get("detection", "mAP")}
    ths = [str(float(t)) for t in DIST_THRESHOLDS]
    for name in AGENT_CLASSES:
        out[f"AP_{name}"] = get("detection", "AP", name, "mean")
    for t in ths:
        vals = [get("detection", "AP", name, t) for name in AGENT_CLASSES]
        vals = [v for v in vals if v is not None]
        out[f"AP@{float(t):g}m"] = float(np.mean(vals)) if vals else None
    for k in TP_FIELDS:
        out[f"m{k}"] = get("detection", f"m{k}", optional=k != "ATE")
    for group in ("all", *AGENT_CLASSES):
        suffix = "" if group == "all" else f"@{group}"
        for k in ("minADE", "minFDE", "MR"):
            out[f"{k}{suffix}"] = get("motion", group, k)
    out["agents"] = get("motion", "all", "agents")
    out["frames"] = get("frames")
    return {k: float(v) for k, v in out.items() if v is not None and np.isfinite(v)}


def read_perception(path: str) -> dict:
    """A stored :func:`perception_metrics` dict (``perception_<split>.json`` of a round), checked:
    standard JSON, every field :func:`perception_summary` reads present and numeric; else
    ActiveADError naming the file and the field."""
    from curation.pool.jsontable import load_json
    res = load_json(path, "perception metrics file")
    if not isinstance(res, dict):
        raise ActiveADError(f"{path}: expected a JSON object, got {type(res).__name__}")
    perception_summary(res, where=path)
    return res
