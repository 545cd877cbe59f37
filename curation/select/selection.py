"""The result of every selection strategy, and the candidate/budget rules they share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from curation.errors import SelectionError

ALLOCATION_COLUMNS = ("subset", "category", "available", "P", "quota", "picked")
SCORE_COLUMNS = ("DE", "SC", "AU", "DE_norm", "SC_norm", "AU_norm", "score", "rank")


@dataclass(frozen=True)
class Selection:
    """Selected clip ids in selection order, the strategy and every parameter it ran with.

    params: JSON-serialisable ``get_params()``-style dict (budget ``n``, seed, ...), enough to re-run it.
    allocation: Ego-Diversity's table, columns :data:`ALLOCATION_COLUMNS` (None for other strategies).
    scores: per candidate clip (index ``clip_id``), columns :data:`SCORE_COLUMNS` (planning criteria only).
    cost: for a budget in another unit than clips (curation.cost): the budget's record plus ``total``
    and ``per_clip`` (the estimated cost of each selected clip, in ``ids`` order); None otherwise.
    """

    ids: list[str]
    strategy: str
    params: dict
    allocation: pd.DataFrame | None = None
    scores: pd.DataFrame | None = field(default=None, repr=False)
    cost: dict | None = field(default=None, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "ids", [str(i) for i in self.ids])
        if len(set(self.ids)) != len(self.ids):
            raise ValueError("Selection.ids has duplicates")
        if self.allocation is not None:
            missing = [c for c in ALLOCATION_COLUMNS if c not in self.allocation.columns]
            if missing:
                raise ValueError(f"Selection.allocation lacks columns {missing}")
        if self.scores is not None:
            missing = [c for c in SCORE_COLUMNS if c not in self.scores.columns]
            if missing:
                raise ValueError(f"Selection.scores lacks columns {missing}")

    def __len__(self) -> int:
        return len(self.ids)


def candidate_mask(pool, labeled=()) -> np.ndarray:
    """(n_clips,) bool: True for the pool's clips that are not labeled; unknown labeled ids are an error."""
    index = pool.clips.index
    labeled = [str(x) for x in labeled]
    if not labeled:
        return np.ones(len(index), dtype=bool)
    ids = pa.array(index) if len(index) else pa.array([], type=pa.string())
    if not pa.types.is_string(ids.type) and not pa.types.is_large_string(ids.type):
        ids = ids.cast(pa.string())
    lab = pa.array(labeled, type=ids.type)
    hit = pc.is_in(ids, value_set=lab).to_numpy(zero_copy_only=False)
    if int(hit.sum()) != len(set(labeled)):  # clip ids are unique, so some labeled id is unknown
        known = pc.is_in(lab, value_set=ids).to_numpy(zero_copy_only=False)
        bad = [x for x, k in zip(labeled, known, strict=True) if not k]
        raise SelectionError(f"{len(bad)} labeled clip id(s) are not in this pool, first {bad[0]}")
    return ~hit


def candidate_ids(pool, labeled=()) -> list[str]:
    """The pool's clip ids (pool order) without the labeled ones; unknown labeled ids are an error."""
    return list(pool.clips.index[candidate_mask(pool, labeled)])


def resolve_budget(n: int, available: int, allow_fewer: bool) -> int:
    """n checked against the candidates: an error if larger, unless ``allow_fewer`` (then all)."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise SelectionError(f"budget n must be an integer, got {n!r}")
    if n < 0:
        raise SelectionError(f"budget n must be >= 0, got {n}")
    if n > available:
        if not allow_fewer:
            raise SelectionError(f"budget n = {n} is larger than the {available} unlabeled candidate clips "
                                 f"(use --allow-fewer to take them all)")
        return int(available)
    return int(n)


def top_n(scores: pd.DataFrame, n: int) -> list[str]:
    """The n best clip ids by ``rank`` (1 = best)."""
    return list(scores.sort_values("rank").index[:n])
