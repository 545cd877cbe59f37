"""ActiveAD-plus: the paper's planning criteria after an Ego-Diversity start, with the repairs that the
benchmark on the default pool called for (docs/DESIGN.md §10).

ActiveAD takes the global top n of L = DE + α·SC + β·AU. On our pool that drifts: DE is largest on
turns and at speed, whose error more labels hardly reduce, so the labeled set leaves the test mix.
ActiveAD-plus keeps the criteria but asks them a narrower question, in three steps per round:

1. **Stratified budget** (:func:`deficit_quotas`). The round's n clips are spread over the
   subset × category leaves so that the labeled set moves towards a target mix: the γ-tempered leaf
   shares of the whole candidate pool (γ = 1: the pool's own mix, which is the test mix when the
   splits are drawn alike). Each leaf gets its deficit (target count at the new budget minus what it
   already holds, at least 0), scaled to n by largest remainder and capped by what it has left.
2. **Speed bins** (:func:`bin_picks`). Inside a leaf with quota q, the unlabeled clips sorted by avg
   speed are cut into q contiguous bins of (almost) equal size, Ego-Diversity's regular picks made
   into intervals, so the batch covers the leaf's speeds instead of piling up on the fastest clips.
3. **Criteria inside the bin**. Each bin gives its clip with the highest score; the criteria are
   min–max normalised within the leaf (``normalise="leaf"``), so DE, SC and AU weigh the same in every
   leaf whatever the leaf's level of irreducible error.

``quotas="proportional"`` replaces step 1 by a γ allocation over the unlabeled clips (Ego-Diversity's
rule), ``bins=False`` replaces step 2 by the leaf's top q, ``pick="centre"`` replaces step 3 by the
bin's middle clip (no criteria: stratified Ego-Diversity, the ablation that tells what the criteria add).

Two picks follow the low-budget finding of Hacohen et al. (ICML 2022, "Active learning on a budget"):
with few labels, typical samples teach more than uncertain ones. ``pick="typical"`` takes the bin's
most typical clip (:func:`typicality` of the planner's clip embeddings, no criteria);
``pick="typical-score"`` takes the best score among the bin's more typical half.

Two batch rules replace the bins by a rule over the leaf's candidates (``bins=False``), against the
redundancy of a top-q batch: ``pick="kcenter"`` (:func:`diverse_top`) takes farthest-first on the
planner's clip embeddings among the leaf's top :data:`KCENTER_TOP` × q scores, the leaf's labeled clips
as the existing centres (Zhdanov 2019; Sener & Savarese 2018); ``pick="sample"`` (:func:`power_sample`)
draws q clips with probability ∝ score (Kirsch et al. 2023), seeded.

Two more batch rules aim at the leaf's mix rather than at its spread (``bins=False``): k-center
covers a leaf's outskirts, which at a low budget are its rarest clips, while a test split is drawn
from its bulk. ``pick="herding"`` (:func:`herding_picks`) grows the leaf's labeled set by kernel herding
on the planner's clip embeddings (Chen, Welling & Smola, UAI 2010): each pick brings the labeled set's
kernel mean closest to the whole leaf's (greedy MMD minimisation), so q picks match the leaf's
distribution better than q random draws do; it reads no criterion. ``pick="herding-top"`` does the
same among the leaf's top :data:`KCENTER_TOP` × q scores, the target still the whole leaf.

``de="epistemic"`` replaces DE by the disagreement of an ensemble (query by committee on the plan;
Seung et al. 1992, Lakshminarayanan et al. 2017): :data:`ENSEMBLE_MEMBERS` ego-status MLPs, each
fitted on its own 80 % of the labeled clips' recorded ego trajectories, plan every candidate frame;
:func:`epistemic_de` is the members' mean distance to their mean plan. It needs no recorded future of
the candidate (total DE does) and is high where the labeled set leaves the plan undetermined, low where
the error is noise that every member shares.

``de="reducible"`` replaces DE by its reducible part, after RHO-LOSS (Mindermann et al., ICML 2022,
"Prioritized training on points that are learnable, worth learning, and not yet learnt"): a clip's DE
under the round's planner minus its DE under a reference planner that had every other fold of the
pool (:func:`reference_de`: the ego-status MLP, 5-fold out-of-fold, trained on the recorded ego
trajectories that DE itself already reads). What the reference also gets wrong is error that more
labels of this kind do not remove; what only the round's planner gets wrong is what a label can teach.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from curation.errors import OutputsError, SelectionError
from curation.select.coreset import clip_embeddings, k_center_greedy
from curation.select.criteria import CRITERIA, DELTA_D, EPS_A, clip_scores, normalise_and_rank
from curation.select.diversity import _powers, allocate, largest_remainder
from curation.select.planning import as_outputs
from curation.select.selection import Selection, candidate_mask, resolve_budget

QUOTAS = ("deficit", "proportional")
NORMALISE = ("leaf", "pool")
PICKS = ("score", "centre", "typical", "typical-score", "kcenter", "sample", "herding", "herding-top")
UNBINNED_PICKS = ("kcenter", "sample", "herding", "herding-top")  # batch rules over a whole leaf: bins=False
CENTRED_PICKS = ("kcenter", "herding", "herding-top")  # they read the leaf's labeled clips' embeddings too
DE_KINDS = ("total", "reducible", "epistemic")
TYPICALITY_K = 20  # neighbours of the typicality density (TypiClust's choice)
REFERENCE_PLANNER = "ego-mlp"  # the reference of de="reducible": no LiDAR, no labels, seconds to fit
REFERENCE_FOLDS = 5
ENSEMBLE_MEMBERS = 5   # de="epistemic": ego-status MLPs, each fitted on a share of the labeled clips
ENSEMBLE_SHARE = 0.8
KCENTER_TOP = 3        # pick="kcenter": farthest-first among a leaf's top KCENTER_TOP × q by score (our choice)
SAMPLE_POWER = 1.0     # pick="sample": P(clip) ∝ score ** SAMPLE_POWER (power acquisition, β = 1)
HERDING_MEDIAN_ROWS = 2048  # pick="herding": the bandwidth's median distance over at most this many rows
HERDING_CHUNK = 1024        # leaf rows per block of kernel values (candidates × HERDING_CHUNK at once)
_REFERENCE_CACHE: dict = {}    # _reference_key(pool, folds) -> (reference outputs, DE of every clip)


# --------------------------------------------------------------------------- kernels
def deficit_quotas(total: np.ndarray, labeled: np.ndarray, available: np.ndarray, n: int,
                   gamma: float = 1.0) -> np.ndarray:
    """Per-leaf quotas of a round that move the labeled mix towards the γ-tempered mix of ``total``.

    total: (L,) clips per leaf in the whole pool (labeled + unlabeled); labeled: (L,) already labeled;
    available: (L,) unlabeled (≤ total − labeled); n: clips to add (≤ Σ available). The target at the
    new budget B = Σ labeled + n is B·w with w = total^γ / Σ total^γ; a leaf's need is
    max(B·w − labeled, 0), capped by ``available``; the needs are scaled to n by largest remainder
    (ties to the lower index) and whatever a capped leaf cannot take goes to the leaves with room in
    proportion to their room (what they can still take). Returns (L,) int64 summing to n.
    """
    total = np.asarray(total, dtype=np.int64)
    labeled = np.asarray(labeled, dtype=np.int64)
    available = np.asarray(available, dtype=np.int64)
    if not (total.shape == labeled.shape == available.shape):
        raise SelectionError("deficit_quotas: total, labeled and available must have the same shape")
    n = int(n)
    if n < 0 or n > int(available.sum()):
        raise SelectionError(f"deficit_quotas: n = {n} outside [0, {int(available.sum())}]")
    q = np.zeros(total.shape, dtype=np.int64)
    if n == 0:
        return q
    w = _powers(total, float(gamma))
    need = np.clip((labeled.sum() + n) * w - labeled, 0.0, None)
    need = np.minimum(need, available)
    left = n
    while left > 0:
        room = available - q
        weight = np.where(room > 0, need, 0.0)
        if weight.sum() <= 0:  # every leaf with a deficit is full: the rest by size of what is left
            weight = room.astype(np.float64)
        add = largest_remainder(left * weight / weight.sum(), left)
        add = np.minimum(add, room)
        if add.sum() == 0:  # rounding gave every clip to full leaves: one to the largest weight with room
            add[int(np.argmax(np.where(room > 0, weight, -1.0)))] = 1
        q += add
        left = n - int(q.sum())
        need = np.zeros_like(need)  # the second pass spreads by room only
    return q


def typicality(emb: np.ndarray, k: int = TYPICALITY_K) -> np.ndarray:
    """(N,) float64: 1 / (mean Euclidean distance to the k nearest other rows + 1e-12) of ``emb`` (N, D);
    k is capped at N − 1 (a single row gets 1). Chunked: never more than 1024 × N distances at once."""
    x = np.asarray(emb, dtype=np.float64)
    n = len(x)
    if n <= 1:
        return np.ones(n)
    k = min(int(k), n - 1)
    sq = (x * x).sum(1)
    out = np.empty(n)
    for a in range(0, n, 1024):
        d2 = sq[a:a + 1024, None] + sq[None, :] - 2.0 * x[a:a + 1024] @ x.T
        np.maximum(d2, 0.0, out=d2)
        d2[np.arange(len(d2)), np.arange(a, a + len(d2))] = np.inf  # not its own neighbour
        nn = np.partition(d2, k - 1, axis=1)[:, :k]
        out[a:a + 1024] = 1.0 / (np.sqrt(nn).mean(1) + 1e-12)
    return out


def bin_picks(speed: np.ndarray, score: np.ndarray, tiebreak: np.ndarray, q: int, pick: str = "score",
              typical: np.ndarray | None = None) -> np.ndarray:
    """q rows of one leaf: sorted by speed (ties by ``tiebreak``), cut into q contiguous bins
    [⌊j·m/q⌋, ⌊(j+1)·m/q⌋), and from each bin the row with the highest ``score`` (ties: the slower,
    then the smaller tiebreak); with ``pick="centre"`` the bin's middle row ⌊(j + ½)·m/q⌋; with
    ``"typical"`` the highest ``typical``; with ``"typical-score"`` the highest score among the rows
    whose ``typical`` is at least the bin's median.

    speed, score, typical: (m,) float; tiebreak: (m,) str keys. Returns (q,) row indices, slow to fast."""
    m = len(speed)
    if not 0 <= q <= m:
        raise SelectionError(f"bin_picks: quota {q} outside [0, {m}]")
    order = np.lexsort((np.asarray(tiebreak).astype(str), np.asarray(speed, dtype=np.float64)))
    if q == 0:
        return np.zeros(0, dtype=np.int64)
    j = np.arange(q)
    if pick == "centre":
        return order[((2 * j + 1) * m) // (2 * q)]
    lo, hi = (j * m) // q, ((j + 1) * m) // q
    if pick in ("typical", "typical-score") and typical is None:
        raise SelectionError(f"bin_picks: pick '{pick}' needs typicality values")
    s = np.asarray(typical if pick == "typical" else score, dtype=np.float64)[order]
    t = None if typical is None else np.asarray(typical, dtype=np.float64)[order]
    out = np.empty(q, dtype=np.int64)
    for b in range(q):  # q ≤ a few hundred per round: a loop over bins, not clips
        seg = s[lo[b]:hi[b]].copy()
        if pick == "typical-score":
            tb = t[lo[b]:hi[b]]
            seg[tb < np.median(tb)] = -np.inf
        out[b] = order[lo[b] + int(np.argmax(seg))]  # argmax takes the first (slowest) of equal scores
    return out


def _leaf_batch(fn: str, emb, centres, score, tiebreak, q: int, top: int | None, dtype):
    """The checked inputs of a batch rule over one leaf (:func:`diverse_top`, :func:`herding_picks`):
    emb (m, D) and centres (c, D) as ``dtype`` (an empty centres becomes (0, D)), and the candidate rows,
    the min(m, top·q) best scores (all m when top is None), best first, ties by tiebreak. A shape or
    quota that does not fit is a SelectionError naming ``fn``."""
    emb = np.asarray(emb, dtype=dtype)
    m = len(score)
    if emb.ndim != 2 or emb.shape[0] != m or np.shape(tiebreak) != (m,):
        raise SelectionError(f"{fn}: emb {emb.shape}, score ({m},) and tiebreak {np.shape(tiebreak)} "
                             "must have the same rows")
    if not 0 <= q <= m:
        raise SelectionError(f"{fn}: quota {q} outside [0, {m}]")
    centres = np.asarray(centres, dtype=dtype)
    if centres.size == 0:
        centres = centres.reshape(0, emb.shape[1])
    elif centres.ndim != 2 or centres.shape[1] != emb.shape[1]:
        raise SelectionError(f"{fn}: centres {centres.shape} must be (c, {emb.shape[1]})")
    best = np.lexsort((np.asarray(tiebreak).astype(str), -np.asarray(score, dtype=np.float64)))
    return emb, centres, best if top is None else best[: min(m, top * q)]


def diverse_top(emb: np.ndarray, centres: np.ndarray, score: np.ndarray, tiebreak: np.ndarray, q: int,
                top: int = KCENTER_TOP) -> np.ndarray:
    """q rows of one leaf: a diverse batch among its best scores (after Zhdanov 2019, "Diverse mini-batch
    active learning": prefilter by score, then cover the embedding). The candidates are the min(m, top·q)
    rows of highest ``score`` (ties by ``tiebreak``); among them farthest-first traversal (squared L2,
    ties to the better score), with ``centres`` as the existing centres, or, when there are none, the
    best-scored row as the first pick.

    emb: (m, D) float, the leaf's candidate clip embeddings; centres: (c, D), the leaf's clips already
    labeled (c may be 0); score: (m,) float; tiebreak: (m,) str keys; top ≥ 1. Returns (q,) row indices
    in selection order."""
    if int(top) < 1:
        raise SelectionError(f"diverse_top: top must be >= 1, got {top}")
    emb, centres, best = _leaf_batch("diverse_top", emb, centres, score, tiebreak, q, int(top), np.float32)
    if q == 0:
        return np.zeros(0, dtype=np.int64)
    first = np.zeros(0, dtype=np.int64)
    if len(centres) == 0:  # no labeled clip in the leaf: start from its best score
        first, centres, best = best[:1], emb[best[:1]], best[1:]
    stack = np.concatenate([centres, emb[best]])
    mask = np.zeros(len(stack), dtype=bool)
    mask[: len(centres)] = True
    got = k_center_greedy(stack, mask, q - len(first)) - len(centres)
    return np.concatenate([first, best[got]]).astype(np.int64)


def _sq_dists(a: np.ndarray, asq: np.ndarray, b: np.ndarray, bsq: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) float64 squared distances ‖a − b‖² from the rows' squared norms asq, bsq;
    what is left of ‖a‖² + ‖b‖² − 2a·b below 1e-12 of ‖a‖² + ‖b‖² is rounding, and is 0 (equal rows)."""
    norms = asq[:, None] + bsq[None, :]
    d2 = norms - 2.0 * (a @ b.T)
    d2[d2 <= 1e-12 * norms] = 0.0
    return d2


def _herding_bandwidth(x: np.ndarray) -> float:
    """h of the Gaussian kernel exp(−‖a − b‖² / h): the median of the non-zero squared distances
    between the rows of x (N, D) float64 (centred: a shift of every row changes nothing), over at
    most :data:`HERDING_MEDIAN_ROWS` rows evenly spaced in the order given (a leaf of more rows gets a
    bandwidth from a subsample that depends on that order); 1.0 when all rows are equal (N < 2 too),
    where every kernel value is 1 whatever h is. Peak memory: HERDING_MEDIAN_ROWS² float64."""
    n = len(x)
    sub = x[np.unique(np.linspace(0, n - 1, min(n, HERDING_MEDIAN_ROWS)).round().astype(np.int64))]
    sq = (sub * sub).sum(1)
    d2 = _sq_dists(sub, sq, sub, sq)[np.triu_indices(len(sub), 1)]
    d2 = d2[d2 > 0]
    return float(np.median(d2)) if d2.size else 1.0


def herding_picks(emb: np.ndarray, centres: np.ndarray, score: np.ndarray, tiebreak: np.ndarray, q: int,
                  top: int | None = None) -> np.ndarray:
    """q rows of one leaf by kernel herding (Chen, Welling & Smola, UAI 2010): the chosen set S, the
    leaf's labeled ``centres`` and the picks so far, grows one row at a time so that its kernel mean
    comes closest to the whole leaf's (greedy MMD minimisation with a constant k(x, x)). Each step takes
    the candidate x of largest μ(x) − Σ_{s∈S} k(x, s) / (|S| + 1), μ(x) the mean of k(x, ·) over the
    leaf's rows (candidates and centres), k(a, b) = exp(−‖a − b‖² / h), h by :func:`_herding_bandwidth`
    over the leaf's rows (candidates, then centres). With ``top`` only the min(m, top·q) best scores
    are candidates (the target is still the whole leaf); None: all m. Ties go to the better score,
    then the smaller tiebreak. The rows are centred on the leaf's mean first.

    emb: (m, D) float, the leaf's candidate clip embeddings; centres: (c, D), its labeled clips (c may
    be 0); score: (m,) float; tiebreak: (m,) str keys; top ≥ 1 or None. Memory: the rows, a block of
    (candidates × :data:`HERDING_CHUNK`) kernel values, and the bandwidth's subsample. Returns (q,) row
    indices in selection order."""
    if top is not None and int(top) < 1:
        raise SelectionError(f"herding_picks: top must be >= 1 or None, got {top}")
    emb, centres, order = _leaf_batch("herding_picks", emb, centres, score, tiebreak, q,
                                      None if top is None else int(top), np.float64)
    if q == 0:
        return np.zeros(0, dtype=np.int64)
    m = len(emb)
    leaf = np.concatenate([emb, centres])
    leaf -= leaf.mean(axis=0)
    h = _herding_bandwidth(leaf)
    cand = leaf[order]
    csq, lsq = (cand * cand).sum(1), (leaf * leaf).sum(1)

    def kernel_sum(rows: np.ndarray, rsq: np.ndarray) -> np.ndarray:  # Σ over rows of k(candidate, row)
        out = np.zeros(len(cand))
        for a in range(0, len(rows), HERDING_CHUNK):
            out += np.exp(-_sq_dists(cand, csq, rows[a:a + HERDING_CHUNK], rsq[a:a + HERDING_CHUNK]) / h).sum(1)
        return out

    mu = kernel_sum(leaf, lsq) / len(leaf)
    acc = kernel_sum(leaf[m:], lsq[m:])
    size = len(centres)
    taken = np.zeros(len(cand), dtype=bool)
    out = np.empty(q, dtype=np.int64)
    for t in range(q):
        gain = np.where(taken, -np.inf, mu - acc / (size + 1))
        u = int(np.argmax(gain))                     # the first of equal gains: the better score
        out[t], taken[u] = order[u], True
        acc += np.exp(-_sq_dists(cand, csq, cand[u:u + 1], csq[u:u + 1])[:, 0] / h)
        size += 1
    return out


def power_sample(score: np.ndarray, tiebreak: np.ndarray, q: int, rng: np.random.Generator,
                 power: float = SAMPLE_POWER) -> np.ndarray:
    """q rows drawn without replacement, each draw among the rows left with P ∝ score ** power
    (stochastic power acquisition, Kirsch et al. 2023, "Stochastic batch acquisition"), by Gumbel-top-k:
    the q largest power·log(score) + Gumbel noise from ``rng``. Only rows with a positive score are
    drawn; rows whose score is 0, negative or NaN come after them, by ``tiebreak``.

    score: (m,) float; tiebreak: (m,) str keys; power ≥ 0. Returns (q,) row indices in draw order."""
    s = np.asarray(score, dtype=np.float64)
    m = len(s)
    if np.shape(tiebreak) != (m,) or not 0 <= q <= m:
        raise SelectionError(f"power_sample: quota {q} outside [0, {m}] or tiebreak {np.shape(tiebreak)} "
                             f"is not ({m},)")
    if not np.isfinite(power) or power < 0:
        raise SelectionError(f"power_sample: power must be a finite number >= 0, got {power}")
    g = rng.gumbel(size=m)  # drawn for every row, so the keys do not depend on which scores are 0
    with np.errstate(divide="ignore"):
        key = np.where(s > 0, power * np.log(np.where(s > 0, s, 1.0)) + g, -np.inf)
    return np.lexsort((np.asarray(tiebreak).astype(str), -key))[:q].astype(np.int64)


def fold_of(ids, folds: int) -> np.ndarray:
    """(N,) int64 fold in [0, folds) of each clip id: a fixed permutation of the sorted ids (seed 0),
    dealt round-robin, so a clip's fold does not depend on the order or the round it is asked in."""
    ids = np.asarray([str(i) for i in ids], dtype=object)
    order = np.argsort(ids.astype(str), kind="stable")
    perm = np.random.default_rng(0).permutation(len(ids))
    out = np.empty(len(ids), dtype=np.int64)
    out[order[perm]] = np.arange(len(ids)) % int(folds)
    return out


def _fit_reference(pool, folds: int):
    from curation.outputs import PlannerOutputs
    from curation.planner import get_planner
    from curation.select.criteria import aggregate_clips, frame_criteria
    ids = np.asarray([str(c) for c in pool.clips.index], dtype=object)
    fold = fold_of(ids, folds)
    parts = []
    for f in range(folds):
        fitted = get_planner(REFERENCE_PLANNER, device="cpu").fit(pool, list(ids[fold != f]), None, seed=f)
        parts.append(fitted.predict(pool, list(ids[fold == f])))
    out = PlannerOutputs.concat(parts)
    return out, aggregate_clips(frame_criteria(pool, out), list(ids))["DE"]


def _reference_key(pool, folds: int) -> tuple:
    """What the reference depends on: the pool's fingerprint (clip metadata), its clip ids, and a
    sha256 of every frame array the reference reads (ego state, recorded future and its mask, command)."""
    import hashlib
    h = hashlib.sha256()
    for col in ("speed", "accel", "yaw_rate"):
        h.update(np.ascontiguousarray(pool.frames[col].to_numpy(np.float64)).tobytes())
    for a in (pool.ego_fut, pool.ego_fut_mask, pool.command_index):
        h.update(np.ascontiguousarray(a).tobytes())
    return pool.fingerprint, tuple(str(c) for c in pool.clips.index), int(folds), h.hexdigest()


def _reference(pool, folds):
    import torch
    folds = int(folds)
    if folds < 2:
        raise SelectionError(f"reference_de: folds must be >= 2, got {folds}")
    key = _reference_key(pool, folds)
    got = _REFERENCE_CACHE.get(key)
    if got is None:
        with torch.random.fork_rng(devices=[]):  # the fits seed torch: leave the caller's RNG as it was
            got = _fit_reference(pool, folds)
        _REFERENCE_CACHE.clear()  # one pool at a time: a long-lived app does not accumulate pools
        _REFERENCE_CACHE[key] = got
    return got


def reference_outputs(pool, folds: int = REFERENCE_FOLDS):
    """PlannerOutputs of every clip of ``pool`` (in fold order) from the reference planner fitted on
    the clips outside its fold (out-of-fold; :func:`fold_of`): ego state and recorded ego trajectory
    only, never a box, which is what DE already reads. The fit of fold f is seeded f, so the result
    depends on the pool alone; cached per pool fingerprint, clip set and folds (one pool at a time:
    the rounds of a loop fit it once), and returned as a copy."""
    out = _reference(pool, folds)[0]
    return out.take(np.arange(out.n_frames))


def reference_de(pool, candidates, folds: int = REFERENCE_FOLDS) -> pd.Series:
    """Each candidate's DE (m, mean over its key frames) under :func:`reference_outputs`: a float64
    Series indexed by the candidates."""
    return _reference(pool, folds)[1].reindex([str(c) for c in candidates]).astype(np.float64)


def ensemble_disagreement(plans: np.ndarray, command: np.ndarray) -> np.ndarray:
    """Per frame, the members' mean distance (m) to their mean plan for the recorded command, averaged
    over the waypoints. plans (M, F, 3, 6, 2) float, command (F,) int in [0, 3). Returns (F,) float64."""
    p = np.asarray(plans, dtype=np.float64)
    if p.ndim != 5 or p.shape[2:] != (3, 6, 2) or np.shape(command) != (p.shape[1],):
        raise SelectionError(f"ensemble_disagreement: plans {p.shape} must be (M, F, 3, 6, 2) with "
                             f"command (F,), got command {np.shape(command)}")
    sel = p[:, np.arange(p.shape[1]), np.asarray(command, dtype=np.int64)]   # (M, F, 6, 2)
    return np.linalg.norm(sel - sel.mean(axis=0), axis=-1).mean(axis=(0, 2))


def epistemic_de(pool, labeled, candidates, members: int = ENSEMBLE_MEMBERS,
                 share: float = ENSEMBLE_SHARE) -> pd.Series:
    """Each candidate's plan disagreement (m, mean over its key frames): :func:`ensemble_disagreement`
    of ``members`` ego-status MLPs, member m fitted (seed m) on round(share × n) of the n labeled
    clips drawn without replacement by ``default_rng(m)`` from the sorted ids. Reads the labeled
    clips' recorded ego trajectories and ego states, never a box; depends on the labeled set alone.
    A float64 Series indexed by the candidates."""
    import torch

    from curation.planner import get_planner
    ids = np.asarray(sorted(str(c) for c in labeled), dtype=object)
    if len(ids) < 2:
        raise SelectionError(f"activead-plus: de='epistemic' needs at least 2 labeled clips, got {len(ids)}")
    cands = [str(c) for c in candidates]
    k = min(len(ids), max(1, int(round(share * len(ids)))))
    plans, tokens = [], None
    with torch.random.fork_rng(devices=[]):  # the fits seed torch: leave the caller's RNG as it was
        for m in range(int(members)):
            sub = sorted(np.random.default_rng(m).choice(ids, size=k, replace=False).tolist())
            out = get_planner(REFERENCE_PLANNER, device="cpu").fit(pool, sub, None, seed=m).predict(pool, cands)
            if tokens is not None and not np.array_equal(out.sample_token, tokens):
                raise SelectionError("epistemic_de: members predicted different frames")
            tokens = out.sample_token
            plans.append(out.ego_plan)
    rows = pool.rows_for_tokens(tokens)
    d = ensemble_disagreement(np.stack(plans), pool.command_index[rows])
    clip = pool.frames["clip_id"].to_numpy()[rows].astype(str)
    return pd.Series(d).groupby(clip).mean().reindex(cands).astype(np.float64)


# --------------------------------------------------------------------------- the strategy
def _leaf_codes(clips: pd.DataFrame) -> tuple[np.ndarray, pd.MultiIndex]:
    """(N,) leaf code per clip and the leaves as a (subset, category) MultiIndex in canonical order."""
    counts = clips.groupby(["subset", "category"]).size()
    table = allocate(counts, 0, 1.0)  # only for the canonical leaf order
    leaves = pd.MultiIndex.from_arrays([table["subset"], table["category"]])
    codes = leaves.get_indexer(pd.MultiIndex.from_arrays([clips["subset"], clips["category"]]))
    return codes.astype(np.int64), leaves


def activead_plus_selection(pool, outputs, n: int, labeled=(), alpha: float = 1.0, beta: float = 1.0,
                            eps_a: float = EPS_A, delta_d: float = DELTA_D, gamma: float = 1.0,
                            quotas: str = "deficit", normalise: str = "leaf", bins: bool = True,
                            pick: str = "score", use=CRITERIA, de: str = "total", seed: int = 0,
                            allow_fewer: bool = False) -> Selection:
    """n unlabeled clips by ActiveAD-plus (module docstring). Deterministic; ``seed`` seeds only
    ``pick="sample"`` (one stream per seed, labeled count and leaf) and is recorded.

    Selection.scores has every candidate's DE, SC, AU, their normalised values, the score and a rank
    (1 = picked first: the picks in leaf order, then the rest by score); with ``de="reducible"`` DE is
    the reducible part and DE_total, DE_ref hold the planner's and the reference's DE (m); with
    ``de="epistemic"`` DE is the ensemble's disagreement (m, also in ``disagreement``)."""
    for name, val, allowed in (("quotas", quotas, QUOTAS), ("normalise", normalise, NORMALISE),
                               ("pick", pick, PICKS), ("de", de, DE_KINDS)):
        if val not in allowed:
            raise SelectionError(f"activead-plus: {name} must be one of {', '.join(allowed)}, got {val!r}")
    if not np.isfinite(gamma) or gamma < 0:
        raise SelectionError(f"activead-plus: gamma must be a finite number >= 0, got {gamma}")
    if bins and pick in UNBINNED_PICKS:
        raise SelectionError(f"activead-plus: pick {pick!r} is a batch rule over the whole leaf; it needs bins=False")
    clips = pool.clips
    keep = candidate_mask(pool, labeled)
    k = resolve_budget(n, int(keep.sum()), allow_fewer)
    cands = list(clips.index[keep])
    use = tuple(use)
    outputs = as_outputs(outputs)
    scores = clip_scores(pool, outputs, cands, alpha, beta, eps_a, delta_d, use)
    extra = None
    if de == "reducible":
        extra = pd.DataFrame({"DE_total": scores["DE"], "DE_ref": reference_de(pool, cands)})
        new_de = extra["DE_total"] - extra["DE_ref"]
    elif de == "epistemic":
        extra = pd.DataFrame({"DE_total": scores["DE"], "disagreement": epistemic_de(pool, labeled, cands)})
        new_de = extra["disagreement"]
    if extra is not None:  # the DE in the score is replaced, the raw SC and AU kept
        raw = scores[list(CRITERIA) + ["n_frames"]].copy()
        raw["DE"] = new_de
        scores = normalise_and_rank(raw, alpha, beta, use)
    codes, leaves = _leaf_codes(clips)
    n_leaf = len(leaves)
    cand_codes = codes[keep]
    if normalise == "leaf":
        parts = []
        for c in range(n_leaf):
            idx = scores.index[cand_codes == c]
            if len(idx):
                parts.append(normalise_and_rank(scores.loc[idx, list(CRITERIA)], alpha, beta, use))
        scores = pd.concat(parts).reindex(scores.index) if parts else scores
    if extra is not None:
        scores = scores.join(extra)
    total = np.bincount(codes, minlength=n_leaf)
    avail = np.bincount(cand_codes, minlength=n_leaf)
    if quotas == "deficit":
        q = deficit_quotas(total, total - avail, avail, k, gamma)
    else:
        counts = pd.Series(avail, index=leaves)
        q = allocate(counts[counts > 0], k, gamma).set_index(["subset", "category"])["quota"] \
            .reindex(leaves, fill_value=0).to_numpy(np.int64)
    speed = clips["avg_speed"].to_numpy(np.float64)[keep]
    sc = scores["score"].to_numpy(np.float64)
    typ = None
    if pick in ("typical", "typical-score"):
        typ = typicality(clip_embeddings(pool, outputs, cands))
        scores["typicality"] = typ
    ids = np.asarray(cands, dtype=object)
    emb = lab_emb = lab_codes = None
    if pick in CENTRED_PICKS:  # the leaf's labeled clips are the existing centres: their embeddings too
        emb, lab_codes = clip_embeddings(pool, outputs, cands), codes[~keep]
        try:
            lab_emb = clip_embeddings(pool, outputs, [str(c) for c in clips.index[~keep]])
        except OutputsError as e:
            raise OutputsError(f"activead-plus: pick '{pick}' reads the embeddings of the labeled clips too "
                               f"(predict on every clip of the pool): {e}") from None
    n_labeled = int((~keep).sum())
    picked: list[str] = []
    for c in range(n_leaf):
        if q[c] == 0:
            continue
        rows = np.flatnonzero(cand_codes == c)
        if bins:
            sel = bin_picks(speed[rows], sc[rows], ids[rows].astype(str), int(q[c]), pick,
                            None if typ is None else typ[rows])
        elif pick == "kcenter":
            sel = diverse_top(emb[rows], lab_emb[lab_codes == c], sc[rows], ids[rows].astype(str), int(q[c]))
        elif pick in ("herding", "herding-top"):
            sel = herding_picks(emb[rows], lab_emb[lab_codes == c], sc[rows], ids[rows].astype(str), int(q[c]),
                                KCENTER_TOP if pick == "herding-top" else None)
        elif pick == "sample":  # one stream per (seed, round, leaf): the labeled count tells the round
            rng = np.random.default_rng([int(seed), n_labeled, c])
            sel = power_sample(sc[rows], ids[rows].astype(str), int(q[c]), rng)
        else:
            key = {"score": -sc[rows], "centre": speed[rows]}.get(pick, None if typ is None else -typ[rows])
            sel = np.lexsort((ids[rows].astype(str), key))[: int(q[c])]
        picked += [str(x) for x in ids[rows][sel]]
    rest = scores.drop(index=picked).sort_values(["score"], ascending=False, kind="stable")
    order = picked + [str(x) for x in rest.index]
    scores = scores.copy()
    scores["rank"] = pd.Series(np.arange(1, len(order) + 1), index=order).reindex(scores.index).to_numpy()
    params = {"n": int(n), "alpha": float(alpha), "beta": float(beta), "eps_a": float(eps_a),
              "delta_d": float(delta_d), "gamma": float(gamma), "quotas": quotas, "normalise": normalise,
              "bins": bool(bins), "pick": pick, "use": list(use), "de": de,
              "tau_c": float(pool.tau_c),
              "seed": int(seed), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=picked, strategy="activead-plus", params=params, scores=scores)
