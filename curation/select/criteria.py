"""Planning criteria (DESIGN.md §3): DE, SC, AU as vectorised kernels, then the clip reduction.

Map (frame) and reduce (clip) are separate so that an engine can run :func:`frame_criteria` on shards
and :func:`aggregate_clips` / :func:`normalise_and_rank` on the driver.

Frame kernels take columnar arrays; agents are CSR-ragged: the agents of frame f are rows
``offsets[f]:offsets[f+1]``. Positions are metres in the frame's ego coordinates (ego at the origin).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from curation.errors import OutputsError, SelectionError

CRITERIA = ("DE", "SC", "AU")
EPS_A = 0.5
DELTA_D = 3.0
AGENT_CHUNK = 1 << 18   # agents per pass of the SC/AU kernels (bounds their temporaries to ~65 MB)


# --------------------------------------------------------------------------- frame kernels
def plan_for_command(ego_plan: np.ndarray, command: np.ndarray) -> np.ndarray:
    """The plan of each frame's recorded command: (F, 3, 6, 2), (F,) int in {0 right, 1 left, 2 straight}
    -> (F, 6, 2)."""
    command = np.asarray(command, dtype=np.int64)
    return np.take_along_axis(ego_plan, command[:, None, None, None], axis=1)[:, 0]


def displacement_error(plan: np.ndarray, recorded: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """DE per frame: mean over valid waypoints of ‖plan − recorded‖₂ (m).

    plan, recorded: (F, 6, 2) m; mask: (F, 6) bool. Returns (F,) float64, NaN where no waypoint is valid.
    """
    d = np.sqrt(((np.asarray(plan, np.float64) - np.asarray(recorded, np.float64)) ** 2).sum(-1))
    mask = np.asarray(mask, dtype=bool)
    cnt = mask.sum(1)
    s = np.where(mask, d, 0.0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)


def _frame_of(offsets: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(offsets.size - 1, dtype=np.int64), np.diff(offsets))


def _min_over_steps(a: np.ndarray) -> np.ndarray:
    """Row minimum of (n, T) by column-wise np.minimum (faster than a reduction over a short axis)."""
    m = a[:, 0].copy()
    for t in range(1, a.shape[1]):  # T = 6 waypoints, not a loop over frames or agents
        np.minimum(m, a[:, t], out=m)
    return m


def _modes_major(mode_prob: np.ndarray) -> np.ndarray:
    """(n, K) -> contiguous (K, n) float32/64, so that per-mode passes read contiguous memory."""
    p = np.asarray(mode_prob)
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float64)
    return np.ascontiguousarray(p.T)


def _argmax_modes(pT: np.ndarray) -> np.ndarray:
    """Most probable mode per agent from (K, n), the first on ties: (n,) int64."""
    best = np.zeros(pT.shape[1], dtype=np.int64)
    val = pT[0].copy()
    for k in range(1, pT.shape[0]):  # K modes
        np.copyto(best, k, where=pT[k] > val)
        np.maximum(val, pT[k], out=val)
    return best


def _entropy_modes(pT: np.ndarray) -> np.ndarray:
    """H = −Σ_k p_k log p_k per agent from (K, n), 0·log 0 = 0: (n,) float64."""
    t = np.maximum(pT, np.finfo(pT.dtype).tiny)
    np.log(t, out=t)
    t *= pT                                                     # 0 · log(tiny) = 0
    return -t.sum(0, dtype=np.float64)


def _confident(offsets, agent_score, eps_a):
    """(rows of agents with score ≥ εa, their frame rows)."""
    offsets = np.asarray(offsets, dtype=np.int64)
    conf = np.flatnonzero(np.asarray(agent_score) >= eps_a)
    return conf, _frame_of(offsets)[conf]


def _min_distance(plan, conf, frame, agent_traj, best, n_frames):
    """Per frame min over the confident agents (rows conf, frames frame, modes best) and steps."""
    out = np.full(n_frames, np.inf)
    if conf.size == 0:
        return out
    A, K = agent_traj.shape[:2]
    traj = np.take(agent_traj.reshape(A * K, 6, 2), conf * K + best, axis=0)      # (n, 6, 2)
    p = np.take(np.asarray(plan, dtype=traj.dtype), frame, axis=0)
    dx = traj[..., 0] - p[..., 0]
    dy = traj[..., 1] - p[..., 1]
    dx *= dx
    dy *= dy
    dx += dy
    d = np.sqrt(_min_over_steps(dx).astype(np.float64))          # (n,)
    starts = np.flatnonzero(np.r_[True, frame[1:] != frame[:-1]])
    out[frame[starts]] = np.minimum.reduceat(d, starts)
    return out


def _uncertainty(conf, frame, agent_xy, entropy, delta_d, n_frames):
    """Per frame Σ exp(δd − ‖xy‖)·H over the confident agents (rows conf, frames frame, entropies).
    An extreme δd overflows to inf without a warning; the manifest records such a score as null."""
    if conf.size == 0:
        return np.zeros(n_frames)
    xy = np.take(agent_xy, conf, axis=0).astype(np.float64)
    dist = np.sqrt(xy[:, 0] * xy[:, 0] + xy[:, 1] * xy[:, 1])
    with np.errstate(over="ignore"):
        w = np.exp(delta_d - dist) * entropy
    return np.bincount(frame, weights=w, minlength=n_frames)


def min_agent_distance(plan: np.ndarray, offsets: np.ndarray, agent_score: np.ndarray,
                       agent_traj: np.ndarray, agent_mode_prob: np.ndarray,
                       eps_a: float = EPS_A) -> np.ndarray:
    """d per frame: min over agents with score ≥ εa and over the 6 steps of ‖plan_t − agent_t‖ (m), the
    agent's most probable mode (first on ties). (F,) float64, +inf where no agent is confident.

    plan: (F, 6, 2); offsets: (F+1,) int; agent_score: (A,); agent_traj: (A, K, 6, 2); agent_mode_prob: (A, K).
    """
    conf, frame = _confident(offsets, agent_score, eps_a)
    best = _argmax_modes(_modes_major(np.take(agent_mode_prob, conf, axis=0)))
    return _min_distance(plan, conf, frame, agent_traj, best, np.asarray(offsets).size - 1)


def soft_collision(plan: np.ndarray, offsets: np.ndarray, agent_score: np.ndarray,
                   agent_traj: np.ndarray, agent_mode_prob: np.ndarray,
                   eps_a: float = EPS_A) -> np.ndarray:
    """SC per frame: exp(−d) with d from :func:`min_agent_distance`; 0 with no confident agent. (F,)."""
    return np.exp(-min_agent_distance(plan, offsets, agent_score, agent_traj, agent_mode_prob, eps_a))


def mode_entropy(mode_prob: np.ndarray) -> np.ndarray:
    """H = −Σ_i p_i log p_i (nats) per row, 0·log 0 = 0: (A, K) -> (A,) float64."""
    return _entropy_modes(_modes_major(mode_prob))


def agent_uncertainty(offsets: np.ndarray, agent_xy: np.ndarray, agent_score: np.ndarray,
                      agent_mode_prob: np.ndarray, eps_a: float = EPS_A,
                      delta_d: float = DELTA_D) -> np.ndarray:
    """AU per frame: Σ over agents with score ≥ εa of exp(δd − d_a)·H(a), d_a = ‖agent_xy‖ (m) the
    agent's current distance to the ego. offsets (F+1,), agent_xy (A, 2), agent_score (A,),
    agent_mode_prob (A, K). Returns (F,) float64 (0 for a frame without confident agents)."""
    conf, frame = _confident(offsets, agent_score, eps_a)
    h = mode_entropy(np.take(agent_mode_prob, conf, axis=0))
    return _uncertainty(conf, frame, agent_xy, h, delta_d, np.asarray(offsets).size - 1)


def frame_chunks(offsets: np.ndarray, max_agents: int) -> list[tuple[int, int]]:
    """Consecutive frame ranges [f0, f1) covering offsets' F frames, each with at most
    ``max_agents`` agents (a frame with more is a range of its own)."""
    offsets = np.asarray(offsets, dtype=np.int64)
    n, out, f0 = offsets.size - 1, [], 0
    while f0 < n:
        f1 = int(np.searchsorted(offsets, offsets[f0] + max_agents, side="right")) - 1
        f1 = min(max(f1, f0 + 1), n)
        out.append((f0, f1))
        f0 = f1
    return out


def frame_kernels(ego_plan, command, recorded, mask, offsets, agent_xy, agent_score, agent_traj,
                  agent_mode_prob, eps_a: float = EPS_A, delta_d: float = DELTA_D,
                  max_agents: int = AGENT_CHUNK):
    """(DE, SC, AU) per frame from arrays: ego_plan (F, 3, 6, 2), command (F,), recorded (F, 6, 2),
    mask (F, 6), and the CSR agents. Each (F,) float64.

    SC and AU run over whole-frame ranges of at most ``max_agents`` agents (:func:`frame_chunks`), so
    their temporaries (~250 bytes per agent) stay bounded however many agents the outputs hold; each
    frame is reduced in one pass, so the values are the same bits as in one piece."""
    plan = plan_for_command(ego_plan, command)
    n_frames = plan.shape[0]
    offsets = np.asarray(offsets, dtype=np.int64)
    agent_xy, agent_score = np.asarray(agent_xy), np.asarray(agent_score)
    agent_traj, agent_mode_prob = np.asarray(agent_traj), np.asarray(agent_mode_prob)
    sc, au = np.zeros(n_frames), np.zeros(n_frames)
    for f0, f1 in frame_chunks(offsets, max_agents):
        a0, a1 = int(offsets[f0]), int(offsets[f1])
        conf, frame = _confident(offsets[f0:f1 + 1] - a0, agent_score[a0:a1], eps_a)  # shared by SC and AU
        pT = _modes_major(np.take(agent_mode_prob[a0:a1], conf, axis=0))
        sc[f0:f1] = np.exp(-_min_distance(plan[f0:f1], conf, frame, agent_traj[a0:a1], _argmax_modes(pT), f1 - f0))
        au[f0:f1] = _uncertainty(conf, frame, agent_xy[a0:a1], _entropy_modes(pT), delta_d, f1 - f0)
    return displacement_error(plan, recorded, mask), sc, au


# --------------------------------------------------------------------------- map: frames of a pool
def frame_criteria(pool, outputs, eps_a: float = EPS_A, delta_d: float = DELTA_D) -> pd.DataFrame:
    """One row per outputs frame whose sample token is in the pool, in outputs order.

    Columns sample_token, clip_id, frame_idx, DE, SC, AU. The recorded future, its mask and the
    command come from the pool (joined by sample token); frames of other datasets are dropped.
    """
    _check_params(eps_a, delta_d)
    check_unique_tokens(outputs)
    tokens = outputs.sample_token
    rows = pool.rows_for_tokens(tokens)
    keep = np.flatnonzero(rows >= 0)
    o = outputs if keep.size == outputs.n_frames else outputs.take(keep)
    rows = rows[keep]
    de, sc, au = frame_kernels(o.ego_plan, pool.command_index[rows], pool.ego_fut[rows],
                               pool.ego_fut_mask[rows], o.agent_offsets, o.agent_xy, o.agent_score,
                               o.agent_traj, o.agent_mode_prob, eps_a, delta_d)
    fr = pool.frames
    return pd.DataFrame({"sample_token": o.sample_token.astype(object),
                         "clip_id": fr["clip_id"].to_numpy()[rows],
                         "frame_idx": fr["frame_idx"].to_numpy()[rows],
                         "DE": de, "SC": sc, "AU": au})


def _check_params(eps_a, delta_d):
    if not np.isfinite(eps_a) or not 0 <= eps_a <= 1:
        raise SelectionError(f"eps_a must be in [0, 1], got {eps_a}")
    if not np.isfinite(delta_d):
        raise SelectionError(f"delta_d must be finite, got {delta_d}")


def check_unique_tokens(outputs) -> None:
    """Refuse outputs whose ``sample_token`` (F,) holds a token twice: one OutputsError naming it."""
    uniq, first, counts = np.unique(outputs.sample_token, return_index=True, return_counts=True)
    if (counts > 1).any():
        i = int(np.argmax(counts > 1))
        raise OutputsError(f"outputs: key 'sample_token': '{uniq[i]}' appears {counts[i]} times "
                           f"(first at index {first[i]})")


def check_coverage(pool, frame_df: pd.DataFrame, candidates) -> None:
    """Every candidate clip must have all its key frames scored; otherwise an error naming how many
    clips miss frames and the first one."""
    have = frame_df.groupby("clip_id").size()
    want = pool.clips.loc[list(candidates), "n_frames"]
    got = have.reindex(want.index, fill_value=0)
    bad = want.index[got.to_numpy() < want.to_numpy()]
    if len(bad):
        b = bad[0]
        raise OutputsError(f"outputs miss frames of {len(bad)} candidate clip(s); first {b} "
                           f"({pool.clips.at[b, 'scene_name']}: {int(got[b])} of {int(want[b])} key frames)")


# --------------------------------------------------------------------------- reduce: clips
def aggregate_clips(frame_df: pd.DataFrame, candidates) -> pd.DataFrame:
    """Raw per-clip criteria over the candidates (index clip_id, candidate order): DE = mean over frames
    with a valid waypoint (0 if none), SC = Σ frames, AU = Σ frames, n_frames scored.

    Frames are reduced in (clip_id, frame_idx) order, so shard order does not change the sums.
    """
    cands = pd.Index([str(c) for c in candidates], name="clip_id")
    code = cands.get_indexer(frame_df["clip_id"])
    fidx = frame_df["frame_idx"].to_numpy(np.int64) if "frame_idx" in frame_df else np.zeros(len(code), np.int64)
    order = np.lexsort((fidx, code))                      # (clip, frame) order: shard order is irrelevant
    order = order[code[order] >= 0]
    code = code[order]
    de = frame_df["DE"].to_numpy(np.float64)[order]
    sc = frame_df["SC"].to_numpy(np.float64)[order]
    au = frame_df["AU"].to_numpy(np.float64)[order]
    valid = ~np.isnan(de)
    n = len(cands)
    de_sum = np.bincount(code[valid], weights=de[valid], minlength=n)
    de_cnt = np.bincount(code[valid], minlength=n)
    out = pd.DataFrame({
        "DE": np.where(de_cnt > 0, de_sum / np.maximum(de_cnt, 1), 0.0),
        "SC": np.bincount(code, weights=sc, minlength=n),
        "AU": np.bincount(code, weights=au, minlength=n),
        "n_frames": np.bincount(code, minlength=n).astype(np.int64)}, index=cands)
    return out


def minmax(x: np.ndarray) -> np.ndarray:
    """Min–max to [0, 1]; a constant (or empty) vector gives 0."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x
    lo, hi = x.min(), x.max()
    return (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)


def normalise_and_rank(clip_df: pd.DataFrame, alpha: float = 1.0, beta: float = 1.0,
                       use=CRITERIA) -> pd.DataFrame:
    """Add DE_norm, SC_norm, AU_norm (min–max over these clips), score = DE_norm + α·SC_norm + β·AU_norm
    over the criteria in ``use`` and rank (1 = highest score, ties by clip id)."""
    use = tuple(use)
    bad = [u for u in use if u not in CRITERIA]
    if bad or not use:
        raise SelectionError(f"use must be a non-empty subset of {list(CRITERIA)}, got {list(use)}")
    for w, name in ((alpha, "alpha"), (beta, "beta")):
        if not np.isfinite(w):
            raise SelectionError(f"{name} must be finite, got {w}")
    out = clip_df.copy()
    for c in CRITERIA:
        out[f"{c}_norm"] = minmax(out[c].to_numpy())
    weight = {"DE": 1.0, "SC": float(alpha), "AU": float(beta)}
    score = np.zeros(len(out))
    for c in use:
        score = score + weight[c] * out[f"{c}_norm"].to_numpy()
    out["score"] = score
    order = np.lexsort((out.index.to_numpy().astype(str), -score))
    rank = np.empty(len(out), dtype=np.int64)
    rank[order] = np.arange(1, len(out) + 1)
    out["rank"] = rank
    return out


def clip_scores(pool, outputs, candidates, alpha: float = 1.0, beta: float = 1.0,
                eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA) -> pd.DataFrame:
    """Scores of the candidate clips: frame criteria, coverage check, per-clip reduction, ranking.

    Index clip_id; columns DE, SC, AU, n_frames, DE_norm, SC_norm, AU_norm, score, rank."""
    fdf = frame_criteria(pool, outputs, eps_a, delta_d)
    check_coverage(pool, fdf, candidates)
    return normalise_and_rank(aggregate_clips(fdf, candidates), alpha, beta, use)
