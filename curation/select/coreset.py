"""Coreset baseline (Sener & Savarese 2018): k-center greedy on clip embeddings.

Distances to the chosen centres are kept as one (N,) vector updated per step with a GEMV
(‖x‖² − 2x·c + ‖c‖², float32, clamped at 0); the labeled set is folded in by chunks. Memory
O(N·D); no N×N matrix.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from curation.errors import OutputsError, SelectionError
from curation.select.planning import as_outputs
from curation.select.selection import Selection, candidate_ids, resolve_budget

CHUNK_ROWS = 1 << 14


def _sq_dist_to_set(emb: np.ndarray, sq: np.ndarray, centres: np.ndarray, chunk: int = CHUNK_ROWS
                    ) -> np.ndarray:
    """min over ``centres`` (M, D) of the squared distance of each row of emb (N, D): (N,) float32,
    computed in (chunk × chunk) tiles."""
    out = np.full(emb.shape[0], np.inf, dtype=np.float32)
    csq = (centres * centres).sum(1)
    for j in range(0, centres.shape[0], chunk):
        c, cs = centres[j:j + chunk], csq[j:j + chunk]
        for i in range(0, emb.shape[0], chunk):
            d = sq[i:i + chunk, None] - 2.0 * (emb[i:i + chunk] @ c.T) + cs[None, :]
            np.minimum(out[i:i + chunk], d.min(1), out=out[i:i + chunk])
    return np.maximum(out, 0.0, out=out)


def k_center_greedy(emb: np.ndarray, labeled_mask: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n new centres by farthest-first traversal.

    emb: (N, D) float; labeled_mask: (N,) bool, the existing centres. With no labeled row the first
    centre is drawn with ``numpy.random.default_rng(seed)``; then each step takes the row farthest
    (squared L2) from its nearest centre, the lowest index on ties. Returns (n,) int64 row indices in
    selection order, never a labeled row.
    """
    emb = np.ascontiguousarray(emb, dtype=np.float32)
    labeled_mask = np.asarray(labeled_mask, dtype=bool)
    N = emb.shape[0]
    if emb.ndim != 2 or labeled_mask.shape != (N,):
        raise ValueError(f"emb must be (N, D) and labeled_mask (N,), got {emb.shape} and {labeled_mask.shape}")
    free = int(N - labeled_mask.sum())
    if n > free:
        raise SelectionError(f"k-center: n = {n} is larger than the {free} unlabeled rows")
    out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    sq = np.einsum("ij,ij->i", emb, emb)
    if labeled_mask.any():
        min_d = _sq_dist_to_set(emb, sq, emb[labeled_mask])
        min_d[labeled_mask] = -np.inf
        start = 0
    else:
        first = int(np.random.default_rng(int(seed)).integers(N))
        out[0] = first
        min_d = np.maximum(sq - 2.0 * (emb @ emb[first]) + sq[first], 0.0)
        min_d[first] = -np.inf
        start = 1
    for t in range(start, n):
        u = int(np.argmax(min_d))
        out[t] = u
        d = emb @ emb[u]
        d *= -2.0
        d += sq
        d += sq[u]
        np.minimum(min_d, d, out=min_d)
        min_d[u] = -np.inf
    return out


def clip_embeddings(pool, outputs, clip_ids) -> np.ndarray:
    """(N, D) float32: per clip the mean of its key frames' ``embedding`` rows (joined by sample token).

    Every key frame of every clip must be in the outputs."""
    o = as_outputs(outputs)
    if o.embedding is None:
        raise OutputsError("outputs: key 'embedding' is missing (the clip embeddings are read from it)")
    clip_ids = list(clip_ids)
    rows = pool.frame_rows(clip_ids)
    tok = pool.frames["sample_token"].to_numpy()[rows]
    pos = _token_index(o.sample_token).get_indexer(tok)
    if (pos < 0).any():
        owner = np.repeat(np.arange(len(clip_ids)), pool.clips.loc[clip_ids, "n_frames"].to_numpy())
        bad = np.unique(owner[pos < 0])
        first = clip_ids[bad[0]]
        raise OutputsError(f"outputs miss frames of {bad.size} clip(s) whose embeddings are read; first {first} "
                           f"({pool.clips.at[first, 'scene_name']})")
    counts = pool.clips.loc[clip_ids, "n_frames"].to_numpy()
    D = o.embedding.shape[1]
    acc = np.zeros((len(clip_ids), D), dtype=np.float64)
    has = counts > 0
    if rows.size:
        starts = (np.cumsum(counts) - counts)[has]
        acc[has] = np.add.reduceat(o.embedding[pos].astype(np.float64), starts, axis=0)
    return (acc / np.maximum(counts, 1)[:, None]).astype(np.float32)


def _token_index(values) -> pd.Index:
    idx = pd.Index(np.asarray(values, dtype=object))
    if not idx.is_unique:
        dup = idx[idx.duplicated()][0]
        raise OutputsError(f"outputs: key 'sample_token': '{dup}' appears more than once")
    return idx


def coreset_selection(pool, outputs, n: int, labeled=(), seed: int = 0,
                      allow_fewer: bool = False) -> Selection:
    """Coreset: k-center greedy over clip embeddings, the labeled clips as the existing centres."""
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    unlabeled = set(cands)
    lab = [c for c in pool.clip_ids if c not in unlabeled]
    ids = lab + cands
    emb = clip_embeddings(pool, outputs, ids)
    mask = np.zeros(len(ids), dtype=bool)
    mask[:len(lab)] = True
    picked = k_center_greedy(emb, mask, k, seed)
    params = {"n": int(n), "seed": int(seed), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=[ids[i] for i in picked], strategy="coreset", params=params)
