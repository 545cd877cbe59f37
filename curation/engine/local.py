"""The local engine: inference and scoring in this process, what the library does without an engine."""

from __future__ import annotations

import pandas as pd

from curation.engine.base import (
    ModelRef,
    ScoredPrediction,
    ScoreParams,
    as_model,
    as_outputs,
    engine_selection,
    is_outputs,
)
from curation.outputs import PlannerOutputs
from curation.pool import Pool
from curation.select.criteria import CRITERIA, DELTA_D, EPS_A, clip_scores


class LocalEngine:
    """In-process: ``FittedPlanner.predict`` (which batches internally) and
    :func:`curation.select.clip_scores`. A checkpoint is loaded once per call."""

    name = "local"

    def __enter__(self) -> LocalEngine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Nothing to release."""

    @staticmethod
    def _fitted(model):
        m = as_model(model)
        return m.load() if isinstance(m, ModelRef) else m

    def predict(self, model, pool: Pool, clip_ids) -> PlannerOutputs:
        """Outputs for every key frame of ``clip_ids`` from a FittedPlanner, checkpoint path or ModelRef."""
        return self._fitted(model).predict(pool, list(clip_ids))

    def score(self, pool: Pool, outputs_or_model, candidates, alpha: float = 1.0, beta: float = 1.0,
              eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA) -> pd.DataFrame:
        """clip_scores of saved outputs (PlannerOutputs or an ``.npz`` path), or of a model's
        predictions on the candidates."""
        if is_outputs(outputs_or_model):
            return clip_scores(pool, as_outputs(outputs_or_model), list(candidates), alpha, beta, eps_a,
                               delta_d, tuple(use))
        return self.predict_and_score(outputs_or_model, pool, candidates, alpha, beta, eps_a, delta_d,
                                      use).scores

    def predict_and_score(self, model, pool: Pool, candidates, alpha: float = 1.0, beta: float = 1.0,
                          eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA,
                          keep_outputs: bool = False) -> ScoredPrediction:
        """Predict on the candidate clips and score them."""
        p = ScoreParams(float(alpha), float(beta), float(eps_a), float(delta_d), tuple(use)).check()
        cands = list(candidates)
        o = self.predict(model, pool, cands)
        s = clip_scores(pool, o, cands, p.alpha, p.beta, p.eps_a, p.delta_d, p.use)
        return ScoredPrediction(s, o if keep_outputs else None)

    def activead_selection(self, pool: Pool, outputs_or_model, n: int, labeled=(), **kw):
        """:func:`curation.select.activead_selection`, scores from this engine."""
        return engine_selection(self, pool, outputs_or_model, n, labeled, **kw)
