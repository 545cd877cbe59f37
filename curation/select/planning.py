"""ActiveAD's incremental selection: the top n unlabeled clips by L = DE + α·SC + β·AU."""

from __future__ import annotations

import os

from curation.outputs import PlannerOutputs, load_outputs
from curation.select.criteria import CRITERIA, DELTA_D, EPS_A, clip_scores
from curation.select.selection import Selection, candidate_ids, resolve_budget, top_n


def as_outputs(outputs) -> PlannerOutputs:
    """A PlannerOutputs, or the path of an ``activead.outputs/v1`` file."""
    if isinstance(outputs, PlannerOutputs):
        return outputs
    if isinstance(outputs, str | os.PathLike):
        return load_outputs(os.fspath(outputs))
    raise TypeError(f"expected PlannerOutputs or a path, got {type(outputs).__name__}")


def activead_selection(pool, outputs, n: int, labeled=(), alpha: float = 1.0, beta: float = 1.0,
                       eps_a: float = EPS_A, delta_d: float = DELTA_D, allow_fewer: bool = False,
                       use=CRITERIA) -> Selection:
    """Top n unlabeled clips by the combined planning criteria (ties by clip id).

    ``use`` picks the criteria of the score, e.g. ("DE",) or ("DE", "SC") for the paper's ablations.
    Selection.scores holds every candidate's scores.
    """
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    use = tuple(use)
    scores = clip_scores(pool, as_outputs(outputs), cands, alpha, beta, eps_a, delta_d, use)
    params = {"n": int(n), "alpha": float(alpha), "beta": float(beta), "eps_a": float(eps_a),
              "delta_d": float(delta_d), "use": list(use), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=top_n(scores, k), strategy="activead", params=params, scores=scores)
