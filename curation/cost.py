"""Annotation-cost budgets (docs/DESIGN.md §11): a cost per clip estimated before labeling, and every
strategy's selection filled up to a budget in that unit.

Units (:data:`UNITS`): ``clips`` (1 a clip: today's budgets, which never come through here),
``frames`` (the clip's key frames), ``boxes`` (the planner's detections with a score of at least
``box_score``, summed over the clip's key frames) and ``cost`` (a constant per clip, or a user's CSV
``clip_id,cost`` in the user's currency).

How a strategy fills a budget (:func:`select_within_budget`):

- Ego-Diversity allocates cost, not counts, over its subset × category leaves
  (:func:`curation.select.diversity.ego_diversity_within`);
- the planning criteria (activead and its ablations) order the candidates by score per unit cost
  (``fill="ratio"``) or by score (``fill="score"``) and fill greedily (:func:`fill_order`,
  :func:`greedy_fill`): a clip that does not fit is skipped and the next one is tried, so no clip that
  still fits is left out;
- strategies whose picks form a ranking (random, coreset, vaal) fill greedily in their own order;
- the others (activead-plus and its ablations, activeft) are asked for the largest number of clips
  whose selection fits, then topped up greedily in their order over what is left.

Pure numpy kernels are at the bottom of this file.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from curation.errors import SelectionError
from curation.io import input_file
from curation.select.criteria import EPS_A

UNITS = ("clips", "frames", "boxes", "cost")
FILLS = ("ratio", "score")
#: how the criteria strategies fill a budget: measured on the default pool (docs/DESIGN.md §11)
DEFAULT_FILL = "ratio"
#: a detection counts as a box to label from this score up (the criteria's εa)
BOX_SCORE = EPS_A
MAX_COST = 1e12  # a per-clip cost above this is a typo, and sums of 1e308 overflow to inf
_TOL = 1e-9  # relative slack of "fits" for float costs (sums of CSV costs)


class CostError(SelectionError):
    """A bad cost model or budget: an unknown unit, a bad cost CSV, a budget no clip fits."""


# ---------------------------------------------------------------------------- the cost model
@dataclass(frozen=True)
class CostModel:
    """How a clip's cost is estimated before labeling. ``unit`` one of :data:`UNITS`; ``box_score``
    the detection score from which a detection counts (unit ``boxes``); ``constant`` or ``csv`` (a
    path) the per-clip cost of unit ``cost`` (exactly one of them)."""

    unit: str = "clips"
    box_score: float = BOX_SCORE
    constant: float | None = None
    csv: str | None = None

    def __post_init__(self):
        if self.unit not in UNITS:
            raise CostError(f"--budget-unit must be one of {', '.join(UNITS)}, got {self.unit!r}")
        if not (isinstance(self.box_score, int | float) and math.isfinite(self.box_score)
                and 0 <= self.box_score <= 1):
            raise CostError(f"--box-score must be in [0, 1], got {self.box_score}")
        if self.unit == "cost" and (self.constant is None) == (self.csv is None):
            raise CostError("--budget-unit cost needs exactly one of --cost-csv FILE and --cost-constant C")
        if self.unit != "cost" and (self.constant is not None or self.csv is not None):
            raise CostError(f"--cost-csv and --cost-constant go with --budget-unit cost, not {self.unit}")
        if self.constant is not None and not (isinstance(self.constant, int | float)
                                              and 0 < self.constant <= MAX_COST):  # NaN fails too
            raise CostError(f"--cost-constant must be a number in (0, {MAX_COST:g}], got {self.constant}")

    @property
    def integral(self) -> bool:
        """Whether every cost is a whole number (clips, frames, boxes)."""
        return self.unit != "cost"

    def record(self) -> dict:
        """What a manifest records of the model (the CSV as {"path", "sha256"}, absolute)."""
        from curation.manifest import file_record

        rec: dict = {"unit": self.unit}
        if self.unit == "boxes":
            rec["box_score"] = float(self.box_score)
        if self.constant is not None:
            rec["constant"] = float(self.constant)
        if self.csv is not None:
            rec["csv"] = file_record(self.csv)
        return rec

    def estimate(self, pool, clip_ids, outputs=None) -> pd.Series:
        """(n,) float64 cost of each clip of ``clip_ids`` (index clip_id, in the order given)."""
        ids = pd.Index([str(c) for c in clip_ids], name="clip_id")
        if self.unit == "clips":
            v = np.ones(len(ids))
        elif self.unit == "frames":
            v = pool.clips.loc[ids, "n_frames"].to_numpy(np.float64)
        elif self.unit == "boxes":
            if outputs is None:
                raise CostError("--budget-unit boxes needs --outputs (the planner's detections estimate each "
                                "clip's boxes)")
            v = clip_detections(pool, outputs, ids, self.box_score).astype(np.float64)
        elif self.constant is not None:
            v = np.full(len(ids), float(self.constant))
        else:
            table = read_cost_csv(self.csv, pool)
            got = table.reindex(ids)
            if got.isna().any():
                miss = got.index[got.isna().to_numpy()][0]
                raise CostError(f"{self.csv}: field 'clip_id': no row for clip {miss} "
                                f"({pool.clips.at[miss, 'scene_name']}), and every candidate clip needs a cost")
            v = got.to_numpy(np.float64)
        return pd.Series(v, index=ids, dtype=np.float64, name=self.unit)


def read_cost_csv(path: str, pool) -> pd.Series:
    """A user's cost table ``clip_id,cost`` (a header row; other columns ignored) as a Series indexed
    by clip id; a UTF-8 byte-order mark is allowed. A missing or repeated column, a clip not in
    ``pool``, a repeated clip, or a cost that is not a number in [0, MAX_COST] is a
    :class:`CostError` naming the file, the line, the field and the value."""
    input_file(path, CostError, "cost CSV")
    known = pool.clip_slices
    ids, vals = [], []
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            rows = csv.reader(f)
            header = [h.strip() for h in next(rows, [])]
            for col in ("clip_id", "cost"):
                if col not in header:
                    raise CostError(f"{path}: column '{col}' is missing (header: {','.join(header)[:80]!r})")
                if header.count(col) > 1:
                    raise CostError(f"{path}: line 1: column '{col}' appears {header.count(col)} times")
            ci, vi = header.index("clip_id"), header.index("cost")
            seen: set[str] = set()
            for line, row in enumerate(rows, start=2):
                if not row or not any(c.strip() for c in row):
                    continue
                if len(row) <= max(ci, vi):
                    raise CostError(f"{path}: line {line}: field 'cost' is missing ({len(row)} cells)")
                cid, raw = row[ci].strip(), row[vi].strip()
                if cid not in known:
                    raise CostError(f"{path}: line {line}: field 'clip_id': {cid[:60]!r} is not a clip of this pool")
                if cid in seen:
                    raise CostError(f"{path}: line {line}: field 'clip_id': {cid!r} appears twice")
                try:
                    v = float(raw)
                except ValueError:
                    v = math.nan
                if not 0 <= v <= MAX_COST:  # NaN fails too
                    raise CostError(f"{path}: line {line}: field 'cost': {raw[:40]!r} is not a number in "
                                    f"[0, {MAX_COST:g}]")
                seen.add(cid)
                ids.append(cid)
                vals.append(v)
    except UnicodeDecodeError:
        raise CostError(f"{path}: not UTF-8 text") from None
    except csv.Error as e:
        raise CostError(f"{path}: not a CSV file ({e})") from None
    return pd.Series(np.asarray(vals, np.float64), index=pd.Index(ids, name="clip_id"), name="cost")


def clip_detections(pool, outputs, clip_ids, box_score: float = BOX_SCORE) -> np.ndarray:
    """(n,) int64: per clip, the planner's detections with score >= ``box_score`` over its key frames.
    Every key frame must be in ``outputs`` (else an error naming the first clip that misses one)."""
    rows = pool.frame_rows(list(clip_ids))
    tokens = pool.frames["sample_token"].to_numpy(dtype=str)[rows]
    at = pd.Index(outputs.sample_token).get_indexer(pd.Index(tokens))
    if (at < 0).any():
        bad = pool.frames["clip_id"].to_numpy()[rows[np.argmax(at < 0)]]
        raise CostError(f"outputs: key 'sample_token': the key frames of clip {bad} are missing, so its boxes "
                        f"cannot be estimated")
    per_frame = frame_detections(outputs.agent_offsets, outputs.agent_score, box_score)
    n = pool.clips.loc[list(clip_ids), "n_frames"].to_numpy(np.int64)
    return clip_sums(per_frame[at], n)


# ---------------------------------------------------------------------------- the budget
@dataclass(frozen=True)
class Budget:
    """``amount`` in ``model.unit``; ``fill``: how the criteria strategies fill it (:data:`FILLS`)."""

    amount: float
    model: CostModel
    fill: str = DEFAULT_FILL

    def __post_init__(self):
        a = self.amount
        if isinstance(a, bool) or not (isinstance(a, int | float | np.number) and math.isfinite(a)) or a <= 0:
            raise CostError(f"--budget must be a finite number > 0, got {a}")
        if self.fill not in FILLS:
            raise CostError(f"--cost-fill must be one of {', '.join(FILLS)}, got {self.fill!r}")

    @property
    def unit(self) -> str:
        return self.model.unit

    def label(self) -> str:
        """``12 boxes``, ``3.5 cost``: the amount with its unit, for messages."""
        return f"{_num(self.amount, False)} {self.unit}"

    def record(self) -> dict:
        """The budget as a manifest records it (without the per-clip costs)."""
        return {"unit": self.unit, "budget": _num(self.amount, False), "fill": self.fill,
                "model": self.model.record()}

    @classmethod
    def from_record(cls, rec: dict, where: str = "cost") -> Budget:
        """The Budget a manifest recorded (its CSV read from the recorded path)."""
        if not isinstance(rec, dict) or not isinstance(rec.get("model"), dict):
            raise CostError(f"field '{where}.model' is missing")
        m = rec["model"]
        csv_rec = m.get("csv")
        model = CostModel(unit=m.get("unit", "clips"), box_score=float(m.get("box_score", BOX_SCORE)),
                          constant=m.get("constant"), csv=csv_rec.get("path") if isinstance(csv_rec, dict) else None)
        return cls(amount=rec.get("budget"), model=model, fill=rec.get("fill", DEFAULT_FILL))


def _num(v: float, integral: bool):
    """A cost for JSON and messages: an int where it is whole and the unit counts things."""
    v = float(v)
    return int(v) if (integral or v.is_integer()) and abs(v) < 2 ** 53 else v


def check_budget(budget: Budget, costs: pd.Series, pool, allow_fewer: bool) -> None:
    """Refuse a budget below the cheapest candidate clip, or above all of them without ``allow_fewer``."""
    if not len(costs):
        raise CostError("no unlabeled candidate clips are left to select from")
    c = costs.to_numpy()
    i = int(np.argmin(c))
    if c[i] > budget.amount * (1 + _TOL):
        cid = costs.index[i]
        raise CostError(f"--budget {budget.label()} is smaller than the cheapest candidate clip, {cid} "
                        f"({pool.clips.at[cid, 'scene_name']}) at {_num(c[i], budget.model.integral)} {budget.unit}")
    total = float(c.sum())
    if total < budget.amount and not allow_fewer:
        raise CostError(f"--budget {budget.label()} is more than the {len(c)} candidate clips' "
                        f"{_num(total, budget.model.integral)} {budget.unit} (use --allow-fewer to take them all)")


def select_within_budget(strat, step: str, pool, budget: Budget, labeled=(), params=None, seed: int = 0,
                         inputs=None):
    """Run ``strat``'s ``step`` so that its selection fills ``budget`` (see the module docstring).
    Returns the Selection with ``params["n"]`` the number of clips taken and ``cost`` filled in."""
    from curation import strategies as S
    from curation.select.diversity import ego_diversity_within
    from curation.select.selection import candidate_ids

    params = params if params is not None else strat.params()
    inputs = inputs or S.Inputs()
    labeled = list(labeled)
    cands = candidate_ids(pool, labeled)
    costs = budget.model.estimate(pool, cands, inputs.outputs)
    check_budget(budget, costs, pool, inputs.allow_fewer)
    amount = float(budget.amount)
    fn = strat.init if step == "init" and strat.init is not None else strat.query
    loose = dataclasses.replace(inputs, allow_fewer=True)

    def run(exclude, k, which=step):
        return strat.select(which, pool, k, [*labeled, *exclude], params, seed, loose)

    if fn in (S._ego_diversity, S._ego_diversity_init):
        sel = ego_diversity_within(pool, costs, amount, float(params.gamma), labeled, seed,
                                   integral=budget.model.integral)
        sel = dataclasses.replace(sel, strategy=strat.name)
        ids = sel.ids
    elif fn is S._activead:  # the criteria: every candidate scored, then ordered by the fill rule
        sel = run([], 0)
        sc = sel.scores.reindex(costs.index)
        order = fill_order(sc["score"].to_numpy(np.float64), costs.to_numpy(), sc["rank"].to_numpy(np.int64),
                           budget.fill)
        take = greedy_fill(costs.to_numpy()[order], amount)
        ids = list(costs.index[order[take]])
    elif fn in (S._random, S._random_init, S._coreset, S._vaal):  # a ranking: fill in its order
        sel = run([], len(cands))
        c = costs.reindex(sel.ids).to_numpy()
        ids = [sel.ids[i] for i in np.flatnonzero(greedy_fill(c, amount))]
    else:  # a set: the largest count whose selection fits, topped up over what is left
        sel, ids = _fill_set(run, costs, amount)
    params_out = {**sel.params, "n": len(ids), "allow_fewer": bool(inputs.allow_fewer)}
    per = costs.reindex(ids).to_numpy()
    cost = {**budget.record(), "total": _num(per.sum(), budget.model.integral),
            "per_clip": [_num(v, budget.model.integral) for v in per]}
    return dataclasses.replace(sel, ids=list(ids), params=params_out, cost=cost)


def _fill_set(run, costs: pd.Series, amount: float):
    """For a strategy whose n-clip selection is not a prefix of a longer one: the largest n (found from
    n ≈ budget / mean cost, shrunk by the overshoot, at most 12 runs) whose selection fits, then the
    rest of the budget greedily in the query step's order over the clips left."""
    n_c = len(costs)
    mean = float(costs.mean())
    k = n_c if mean <= 0 else int(min(n_c, max(1, amount // mean)))
    sel, ids = None, []
    for _ in range(12):
        s = run([], k)
        if costs.reindex(s.ids).sum() <= amount * (1 + _TOL):
            sel, ids = s, list(s.ids)
            break
        k = min(int(k * amount / costs.reindex(s.ids).sum()), k - 1)
        if k < 1:
            break
    left = amount - float(costs.reindex(ids).sum())
    rest = costs.drop(ids)
    if len(rest) and float(rest.min()) <= left * (1 + _TOL):
        more = run(ids, len(rest), "query")
        c = costs.reindex(more.ids).to_numpy()
        ids += [more.ids[i] for i in np.flatnonzero(greedy_fill(c, left))]
        sel = sel if sel is not None else more
    return sel, ids


def realised_boxes(pool, labels) -> pd.Series:
    """Per clip of ``pool`` that ``labels`` (curation.oracle.Labels) covers: its labeled boxes on the
    key frames (int64, index clip_id)."""
    rows = pool.rows_for_tokens(labels.sample_token)
    keep = rows >= 0
    clip = pool.frames["clip_id"].to_numpy()[rows[keep]]
    n = np.diff(labels.offsets)[keep]
    s = pd.Series(n, index=pd.Index(clip, name="clip_id")).groupby(level=0, sort=False).sum()
    return s.astype(np.int64)


# ---------------------------------------------------------------------------- kernels
def frame_detections(offsets: np.ndarray, score: np.ndarray, box_score: float) -> np.ndarray:
    """Detections with score >= ``box_score`` per frame. offsets (F+1,) CSR rows; score (A,). -> (F,) int64."""
    offsets = np.asarray(offsets, dtype=np.int64)
    hit = (np.asarray(score) >= box_score).astype(np.int64)
    c = np.concatenate([[0], np.cumsum(hit)])
    return c[offsets[1:]] - c[offsets[:-1]]


def clip_sums(per_frame: np.ndarray, n_frames: np.ndarray) -> np.ndarray:
    """Sums of consecutive runs: per_frame (F,) in clip order, n_frames (n,) with Σ = F -> (n,)."""
    per_frame = np.asarray(per_frame)
    c = np.concatenate([[0], np.cumsum(per_frame)])
    ends = np.cumsum(np.asarray(n_frames, dtype=np.int64))
    return c[ends] - c[ends - np.asarray(n_frames, dtype=np.int64)]


def greedy_fill(cost: np.ndarray, budget: float) -> np.ndarray:
    """(N,) bool: walk ``cost`` (N,) >= 0 in order and take each item that still fits in ``budget``.
    The total taken never exceeds the budget, and every item left out costs more than what was left
    when the walk ended (so no item that still fits is left out)."""
    cost = np.asarray(cost, dtype=np.float64)
    take = np.zeros(cost.size, dtype=bool)
    limit = float(budget) * (1 + _TOL) if budget > 0 else float(budget)
    used = 0.0
    for i, c in enumerate(cost.tolist()):
        if used + c <= limit:
            take[i] = True
            used += c
    return take


def fill_order(score: np.ndarray, cost: np.ndarray, rank: np.ndarray, fill: str) -> np.ndarray:
    """The order in which the criteria strategies fill a budget, as indices into the candidates.

    score (N,) the combined criterion (NaN counts as the lowest), cost (N,) >= 0, rank (N,) 1 = best
    by score (ties already broken by clip id). ``score``: by rank. ``ratio``: by score / cost, highest
    first (a free clip first), ties by rank."""
    rank = np.asarray(rank, dtype=np.int64)
    if fill == "score":
        return np.argsort(rank, kind="stable")
    if fill != "ratio":
        raise CostError(f"--cost-fill must be one of {', '.join(FILLS)}, got {fill!r}")
    s = np.nan_to_num(np.asarray(score, dtype=np.float64), nan=-np.inf)
    c = np.asarray(cost, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(c > 0, s / np.where(c > 0, c, 1.0), np.where(s >= 0, np.inf, -np.inf))
    return np.lexsort((rank, -r))


def cost_quotas(P: np.ndarray, capacity: np.ndarray, total: float, integral: bool) -> np.ndarray:
    """Ego-Diversity's quotas in cost: ``total`` spread over the leaves by their shares P (L,), whole
    numbers by largest remainder when ``integral``; a leaf never gets more than its ``capacity`` (L,)
    (the cost of its clips), the excess re-spread over the leaves with room by P, until placed.
    Returns (L,) float64 summing to min(total, Σ capacity)."""
    from curation.select.diversity import largest_remainder

    P = np.asarray(P, dtype=np.float64)
    cap = np.asarray(capacity, dtype=np.float64)
    target = min(float(total), float(cap.sum()))
    if integral:
        target = math.floor(target + 1e-9)

    def spread(amount, w):
        w = w / w.sum()
        return largest_remainder(amount * w, int(round(amount))).astype(np.float64) if integral else amount * w

    w = P if P.sum() > 0 else cap.copy()
    q = spread(target, w) if w.sum() > 0 else np.zeros_like(cap)
    tol = 1e-9 * max(1.0, target)
    while (q > cap + tol).any():
        over = q > cap + tol
        excess = float((q[over] - cap[over]).sum())
        q[over] = cap[over]
        room = q < cap - tol
        if not room.any():
            break
        w = np.where(room, P, 0.0)
        if w.sum() <= 0:
            w = np.where(room, cap, 0.0)
        q = q + spread(excess, w)
    return q


def leaf_fill(cost: np.ndarray, quota: float) -> np.ndarray:
    """Picks inside one leaf whose clips are sorted by speed: the largest q whose regular positions
    ⌊(j + ½)·m/q⌋ cost at most ``quota``, then every other clip (slow to fast) that still fits.
    cost (m,) >= 0 in speed order. Returns sorted positions (int64); their cost is within the
    cheapest clip left out of ``quota``."""
    cost = np.asarray(cost, dtype=np.float64)
    m = cost.size
    limit = float(quota) * (1 + _TOL)
    q_hi = int(np.searchsorted(np.cumsum(np.sort(cost)), limit, side="right"))
    take = np.zeros(m, dtype=bool)
    for q in range(min(q_hi, m), 0, -1):  # the first feasible from the top (costs need not be monotone in q)
        pos = ((2 * np.arange(q) + 1) * m) // (2 * q)
        if cost[pos].sum() <= limit:
            take[pos] = True
            break
    left = limit - cost[take].sum()
    for i in np.flatnonzero(~take):
        if cost[i] <= left:
            take[i] = True
            left -= cost[i]
    return np.flatnonzero(take)


def deficit_topup(leaf: np.ndarray, cost: np.ndarray, taken: np.ndarray, quota: np.ndarray,
                  left: float) -> np.ndarray:
    """Spend ``left`` on clips not yet taken, one at a time, each from the leaf furthest below its
    quota (deficit >= 0, ties to the lower leaf) that has a clip that fits (its first such clip).

    leaf (N,) int leaf code; cost (N,); taken (N,) bool; quota (L,). Returns the new taken mask. A
    leaf only gets a clip while it is at or below its quota, so it ends at most one clip above it."""
    leaf = np.asarray(leaf, dtype=np.int64)
    cost = np.asarray(cost, dtype=np.float64)
    taken = np.asarray(taken, dtype=bool).copy()
    quota = np.asarray(quota, dtype=np.float64)
    limit = float(left) * (1 + _TOL) + 1e-12
    while True:
        fits = ~taken & (cost <= limit)
        if not fits.any():
            return taken
        deficit = quota - np.bincount(leaf[taken], weights=cost[taken], minlength=quota.size)
        ok = np.zeros(quota.size, dtype=bool)
        ok[np.unique(leaf[fits])] = True
        ok &= deficit >= -1e-9
        if not ok.any():
            return taken
        best = int(np.flatnonzero(ok)[np.argmax(deficit[ok])])
        i = int(np.flatnonzero(fits & (leaf == best))[0])
        taken[i] = True
        limit -= cost[i]
