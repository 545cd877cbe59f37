"""Initial selection (DESIGN.md §3): Ego-Diversity's two-level γ allocation and its picks, and Random.

Pure kernels first (:func:`largest_remainder`, :func:`allocate`, :func:`regular_picks`), then the
strategies over a Pool.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pyarrow as pa

from curation.errors import SelectionError
from curation.pool import rules
from curation.select.selection import Selection, candidate_ids, candidate_mask, resolve_budget

_REMAINDER_DECIMALS = 9  # remainders equal to this precision tie, and ties go to the earlier leaf
_OFFSET_DENOM = 1 << 20  # regular_picks' offsets in units of 2^-20, so positions are exact integers


# --------------------------------------------------------------------------- kernels
def largest_remainder(values: np.ndarray, total: int) -> np.ndarray:
    """Integers summing to ``total`` from non-negative reals that sum to ``total`` (Hamilton's method).

    values: (L,) float. Each gets its floor, then the ``total - Σ floor`` largest fractional parts get
    one more; ties (to 1e-9) go to the lower index. Returns (L,) int64.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return np.zeros(0, dtype=np.int64)
    fl = np.floor(values + 10.0 ** -_REMAINDER_DECIMALS)
    rem = np.round(values - fl, _REMAINDER_DECIMALS)
    out = fl.astype(np.int64)
    deficit = int(total) - int(out.sum())
    if deficit > 0:
        order = np.lexsort((np.arange(values.size), -rem))
        out[order[:deficit]] += 1
    elif deficit < 0:  # only from float slack: take back from the smallest remainders
        order = np.lexsort((-np.arange(values.size), rem))
        order = order[out[order] > 0]
        out[order[:-deficit]] -= 1
    return out


def _powers(n: np.ndarray, gamma: float) -> np.ndarray:
    """n**γ for n > 0 and 0 for n == 0, normalised to sum 1 (log-space, so large γ cannot overflow)."""
    n = np.asarray(n, dtype=np.float64)
    w = np.zeros_like(n)
    pos = n > 0
    if pos.any():
        lw = gamma * np.log(n[pos])
        e = np.exp(lw - lw.max())
        w[pos] = e / e.sum()
    return w


def _order_key(values, canonical) -> list:
    rank = {v: i for i, v in enumerate(canonical)}
    return sorted(set(values), key=lambda v: (rank.get(v, len(rank)), str(v)))


def allocate(counts: pd.Series, n0: int, gamma: float) -> pd.DataFrame:
    """Ego-Diversity's quotas per (subset, category) leaf.

    counts: available clips per leaf, indexed by (subset, category). First level
    P_x = n_x^γ / Σ_z n_z^γ over non-empty subsets, quotas ``min(n0, Σ n)·P_x`` rounded by largest
    remainder; second level P_{x,y} = P_x · n_{x,y}^γ / Σ_z n_{x,z}^γ, the subset's quota split the same
    way. A leaf never gets more than it holds: the excess goes to the leaves with room in proportion to
    their P (largest remainder again), repeated until placed. Returns one row per leaf in canonical
    order (subsets DS, DR, NS, NR; categories L, R, O, S) with columns subset, category, available,
    P, quota, picked (= quota here).
    """
    if not (isinstance(gamma, int | float | np.floating) and math.isfinite(gamma)) or gamma < 0:
        raise SelectionError(f"gamma must be a finite number >= 0, got {gamma}")
    if n0 < 0:
        raise SelectionError(f"budget n0 must be >= 0, got {n0}")
    counts = pd.Series(counts).astype(np.int64)
    if (counts < 0).any():
        raise SelectionError("allocate: a leaf has a negative count")
    counts = counts.groupby(level=[0, 1]).sum()
    subsets = _order_key(counts.index.get_level_values(0), rules.SUBSETS)
    cats = _order_key(counts.index.get_level_values(1), rules.CATEGORIES)
    s_rank = {s: i for i, s in enumerate(subsets)}
    c_rank = {c: i for i, c in enumerate(cats)}
    leaves = sorted(counts.index, key=lambda k: (s_rank[k[0]], c_rank[k[1]]))
    sub = np.array([s_rank[k[0]] for k in leaves], dtype=np.int64)
    avail = counts.loc[leaves].to_numpy(np.int64) if leaves else np.zeros(0, np.int64)
    total = int(avail.sum())
    target = min(int(n0), total)

    n_x = np.bincount(sub, weights=avail, minlength=len(subsets))
    p_x = _powers(n_x, gamma)
    q_x = largest_remainder(target * p_x, target)
    P = np.zeros(len(leaves))
    q = np.zeros(len(leaves), dtype=np.int64)
    for x in range(len(subsets)):  # at most a handful of subsets
        m = sub == x
        share = _powers(avail[m], gamma)
        P[m] = p_x[x] * share
        q[m] = largest_remainder(q_x[x] * share, int(q_x[x]))

    while (q > avail).any():
        over = q > avail
        excess = int((q[over] - avail[over]).sum())
        q[over] = avail[over]
        room = q < avail
        w = np.where(room, P, 0.0)
        if w.sum() <= 0:  # P underflowed for every leaf with room: fall back to their sizes
            w = np.where(room, avail.astype(np.float64), 0.0)
        q += largest_remainder(excess * w / w.sum(), excess)

    return pd.DataFrame({"subset": [k[0] for k in leaves], "category": [k[1] for k in leaves],
                         "available": avail, "P": P, "quota": q, "picked": q.copy()})


def regular_picks(leaf: np.ndarray, speed: np.ndarray, tiebreak: np.ndarray | None,
                  quota: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """Rows picked inside each leaf: sorted by speed ascending (ties by ``tiebreak``), positions
    ⌊(j + ½)·m/q⌋ for j = 0..q−1 (with ``offset``: ⌊(j + u)·m/q⌋, u the leaf's offset).

    leaf: (N,) int leaf code in [0, L); speed: (N,) m/s; tiebreak: (N,) keys with ``.take`` (an array or
    a pandas Index; compared as str, sorted only where (leaf, speed) ties exist) or None (ties then keep
    row order);
    quota: (L,) int ≤ leaf sizes; offset: (L,) float in [0, 1), the start of each leaf's intervals
    (None: ½ for every leaf, the method's; a random u draws a systematic sample of the same spacing,
    bench/subset_spread.py). Returns row indices, leaf by leaf, slow to fast.
    """
    leaf = np.asarray(leaf, dtype=np.int64)
    speed = np.asarray(speed, dtype=np.float64)
    quota = np.asarray(quota, dtype=np.int64)
    # by speed (stable only when nothing re-sorts the ties), then a stable radix sort by leaf
    o1 = np.argsort(speed, kind="stable" if tiebreak is None else "quicksort")
    order = o1[np.argsort(leaf[o1].astype(np.int32 if quota.size > 32000 else np.int16), kind="stable")]
    if tiebreak is not None and order.size > 1:
        ls, ss = leaf[order], speed[order]
        same = (ls[1:] == ls[:-1]) & ((ss[1:] == ss[:-1]) | (np.isnan(ss[1:]) & np.isnan(ss[:-1])))
        if same.any():  # re-order only the runs of equal (leaf, speed), by their keys
            tied = np.zeros(order.size, dtype=bool)
            tied[1:] |= same
            tied[:-1] |= same
            run = np.cumsum(np.r_[True, ~same])                 # run id of each sorted position
            pos = np.flatnonzero(tied)
            keys = np.asarray(tiebreak.take(order[pos])).astype(str)
            key_rank = np.empty(pos.size, dtype=np.int64)
            key_rank[np.argsort(keys, kind="stable")] = np.arange(pos.size)
            order[pos] = order[pos][np.lexsort((key_rank, run[pos]))]
    m = np.bincount(leaf, minlength=quota.size)
    if (quota > m).any():
        raise SelectionError("regular_picks: a quota exceeds its leaf's size")
    starts = np.concatenate([[0], np.cumsum(m)[:-1]])
    owner = np.repeat(np.arange(quota.size), quota)
    j = np.arange(owner.size) - np.repeat(np.cumsum(quota) - quota, quota)
    if offset is None:
        pos = starts[owner] + ((2 * j + 1) * m[owner]) // (2 * quota[owner])
    else:
        u = np.asarray(offset, dtype=np.float64)
        if u.shape != quota.shape or not ((u >= 0) & (u < 1)).all():
            raise SelectionError(f"regular_picks: offset must be ({quota.size},) floats in [0, 1)")
        U = np.floor(u * _OFFSET_DENOM).astype(np.int64)[owner]   # exact integers: ⌊(j·D + U)·m / (q·D)⌋
        pos = starts[owner] + ((j * _OFFSET_DENOM + U) * m[owner]) // (quota[owner] * _OFFSET_DENOM)
    return order[pos]


class _Rows:
    """``.take`` into ``index`` through a row map (keys of the kept rows without copying them all)."""

    def __init__(self, index, rows):
        self.index, self.rows = index, rows

    def take(self, i):
        return self.index.take(self.rows[i])


def _leaves(clips: pd.DataFrame, keep: np.ndarray | None):
    """The (subset, category) leaves of the kept rows: (rows (n,) int64 into ``clips``, combo (n,)
    int64 leaf key, counts Series by (subset, category), key -> table row function)."""
    s_code, s_uni = pd.factorize(clips["subset"])
    c_code, c_uni = pd.factorize(clips["category"])
    if (s_code < 0).any() or (c_code < 0).any():
        bad = clips.index[(s_code < 0) | (c_code < 0)][0]
        raise SelectionError(f"clip {bad} has no subset or category")
    rows = np.flatnonzero(keep) if keep is not None else np.arange(len(clips))
    if keep is not None:
        s_code, c_code = s_code[rows], c_code[rows]
    n_c = max(len(c_uni), 1)
    combo = s_code.astype(np.int64) * n_c + c_code
    cnt = np.bincount(combo, minlength=len(s_uni) * n_c)
    nz = np.flatnonzero(cnt)
    counts = pd.Series(cnt[nz], index=pd.MultiIndex.from_arrays(
        [np.asarray(s_uni)[nz // n_c], np.asarray(c_uni)[nz % n_c]]))

    def codes_of(table: pd.DataFrame) -> np.ndarray:
        lut = np.full(len(s_uni) * n_c, -1, dtype=np.int64)
        t_combo = (pd.Index(s_uni).get_indexer(table["subset"]) * n_c
                   + pd.Index(c_uni).get_indexer(table["category"]))
        lut[t_combo] = np.arange(len(table))
        return lut[combo]

    return rows, combo, counts, codes_of


def diversity_pick(clips: pd.DataFrame, n: int, gamma: float, keep: np.ndarray | None = None,
                   offset_seed: int | None = None) -> tuple[list[str], pd.DataFrame]:
    """Ego-Diversity over clips (index clip_id; columns subset, category, avg_speed), only the rows
    where ``keep`` (n_clips,) bool is True if given. ``offset_seed``: None for the method's picks;
    an int draws each leaf's start u ~ U[0, 1) (``default_rng(offset_seed)``, leaves in the table's
    order), another subset of the same quotas and spacing (a study's sampler, not a strategy).

    Returns (ids in selection order, allocation table with ``picked`` filled in).
    """
    rows, _, counts, codes_of = _leaves(clips, keep)
    speed = clips["avg_speed"].to_numpy(np.float64)[rows]
    table = allocate(counts, n, gamma)
    codes = codes_of(table)
    offset = None if offset_seed is None else np.random.default_rng(int(offset_seed)).random(len(table))
    picked = regular_picks(codes, speed, _Rows(clips.index, rows), table["quota"].to_numpy(), offset)
    table["picked"] = np.bincount(codes[picked], minlength=len(table)).astype(np.int64)
    return pa.array(clips.index.take(rows[picked]), type=pa.string()).to_pylist(), table


def diversity_pick_cost(clips: pd.DataFrame, cost: np.ndarray, budget: float, gamma: float,
                        keep: np.ndarray | None = None, integral: bool = True) -> tuple[list[str], pd.DataFrame]:
    """Ego-Diversity with a budget in cost (docs/DESIGN.md §11): the leaves' γ-tempered shares P (as in
    :func:`allocate`) split ``budget`` into cost quotas (:func:`curation.cost.cost_quotas`, largest
    remainder when ``integral``); inside a leaf, sorted by speed (ties by clip id), the regular picks
    of the largest count that fits its quota, then its other clips that still fit
    (:func:`curation.cost.leaf_fill`); what the leaves leave is spent where a leaf is furthest below
    its quota (:func:`curation.cost.deficit_topup`). Every leaf ends within one clip's cost of its quota.

    cost: (n_kept,) cost of each kept row, in row order. Returns (ids, table): the table's ``quota``
    and ``picked`` are in cost, ``clips`` the clips picked per leaf.
    """
    from curation.cost import cost_quotas, deficit_topup, leaf_fill

    rows, _, counts, codes_of = _leaves(clips, keep)
    cost = np.asarray(cost, dtype=np.float64)
    speed = clips["avg_speed"].to_numpy(np.float64)[rows]
    table = allocate(counts, 0, gamma)          # the shares P only
    codes = codes_of(table)
    order = regular_picks(codes, speed, _Rows(clips.index, rows), np.bincount(codes, minlength=len(table)))
    # ``order``: every kept row, leaf by leaf, slow to fast (the regular picks of a full quota)
    c_sorted, l_sorted = cost[order], codes[order]
    capacity = np.bincount(codes, weights=cost, minlength=len(table))
    quota = cost_quotas(table["P"].to_numpy(), capacity, budget, integral)
    taken = np.zeros(order.size, dtype=bool)
    starts = np.searchsorted(l_sorted, np.arange(len(table)))
    ends = np.searchsorted(l_sorted, np.arange(len(table)), side="right")
    for lf in range(len(table)):  # a handful of leaves
        taken[starts[lf] + leaf_fill(c_sorted[starts[lf]:ends[lf]], quota[lf])] = True
    taken = deficit_topup(l_sorted, c_sorted, taken, quota, budget - float(c_sorted[taken].sum()))
    picked = order[taken]
    table["quota"] = quota
    table["picked"] = np.bincount(l_sorted[taken], weights=c_sorted[taken], minlength=len(table))
    table["clips"] = np.bincount(l_sorted[taken], minlength=len(table)).astype(np.int64)
    return pa.array(clips.index.take(rows[picked]), type=pa.string()).to_pylist(), table


# --------------------------------------------------------------------------- strategies
def ego_diversity(pool, n: int, gamma: float = 0.5, labeled=(), seed: int = 0,
                  allow_fewer: bool = False) -> Selection:
    """Ego-Diversity (DESIGN.md §3) of n clips among the unlabeled ones, categories for ``pool.tau_c``.

    Deterministic: ``seed`` is recorded for the manifest but the method draws nothing at random.
    """
    if not (isinstance(gamma, int | float | np.floating) and math.isfinite(gamma)) or gamma < 0:
        raise SelectionError(f"gamma must be a finite number >= 0, got {gamma}")
    keep = candidate_mask(pool, labeled)
    k = resolve_budget(n, int(keep.sum()), allow_fewer)
    ids, table = diversity_pick(pool.clips, k, float(gamma), keep=None if keep.all() else keep)
    params = {"n": int(n), "gamma": float(gamma), "tau_c": float(pool.tau_c), "seed": int(seed),
              "allow_fewer": bool(allow_fewer)}
    return Selection(ids=ids, strategy="ego_diversity", params=params, allocation=table)


def random_selection(pool, n: int, labeled=(), seed: int = 0, allow_fewer: bool = False) -> Selection:
    """n unlabeled clips uniformly at random (``numpy.random.default_rng(seed).permutation``)."""
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    perm = np.random.default_rng(int(seed)).permutation(len(cands))[:k]
    params = {"n": int(n), "seed": int(seed), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=[cands[i] for i in perm], strategy="random", params=params)


def ego_diversity_within(pool, cost, budget: float, gamma: float = 0.5, labeled=(), seed: int = 0,
                         integral: bool = True) -> Selection:
    """Ego-Diversity filling a budget in cost among the unlabeled clips (:func:`diversity_pick_cost`).
    cost: a Series of the candidates' costs (index clip_id, the pool's order)."""
    if not (isinstance(gamma, int | float | np.floating) and math.isfinite(gamma)) or gamma < 0:
        raise SelectionError(f"gamma must be a finite number >= 0, got {gamma}")
    keep = candidate_mask(pool, labeled)
    c = pd.Series(cost).reindex(pool.clips.index[keep]).to_numpy(np.float64)
    ids, table = diversity_pick_cost(pool.clips, c, float(budget), float(gamma),
                                     keep=None if keep.all() else keep, integral=integral)
    params = {"n": len(ids), "gamma": float(gamma), "tau_c": float(pool.tau_c), "seed": int(seed),
              "allow_fewer": False}
    return Selection(ids=ids, strategy="ego_diversity", params=params, allocation=table)
