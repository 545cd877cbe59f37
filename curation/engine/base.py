"""What both engines share: model references, the frame-table wire format of PlannerOutputs, and
the driver-side reduction (DESIGN.md §6).

The wire format is one row per key frame, every array field as raw little-endian bytes, so a
round trip through Ray (Arrow) is bit-exact.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd

from curation.errors import ActiveADError, OutputsError
from curation.outputs import PlannerOutputs, load_outputs
from curation.pool import Pool
from curation.select.criteria import (
    CRITERIA,
    DELTA_D,
    EPS_A,
    _check_params,
    aggregate_clips,
    check_coverage,
    normalise_and_rank,
)
from curation.select.selection import Selection, candidate_ids, resolve_budget, top_n


class EngineError(ActiveADError):
    """An engine that cannot start, reach its cluster, or run a step."""


@dataclass(frozen=True)
class ModelRef:
    """A fitted planner on disk: ``checkpoint`` (path reachable from every worker) and the registered
    ``planner`` name (None: read from the checkpoint's ``planner`` field)."""

    checkpoint: str
    planner: str | None = None

    def resolved(self) -> ModelRef:
        """This reference with an absolute path and the planner name filled in."""
        path = os.path.abspath(os.fspath(self.checkpoint))
        return ModelRef(path, self.planner or checkpoint_planner_name(path))

    def load(self):
        """The FittedPlanner, through the ``activead.planners`` entry point."""
        from curation.planner import get_planner
        ref = self.resolved()
        return get_planner(ref.planner).load(ref.checkpoint)


def checkpoint_planner_name(path: str) -> str:
    """The ``planner`` field of an ``activead.checkpoint/v1`` file (read with weights_only)."""
    from curation.errors import ActiveADError
    from curation.planner import checkpoint_planner
    try:
        name = checkpoint_planner(path)
    except ActiveADError as e:
        raise EngineError(str(e)) from None
    if not name:
        raise EngineError(f"{path}: field 'planner' is missing; pass ModelRef(path, planner=NAME)")
    return name


def as_model(model):
    """A FittedPlanner object stays as it is; a path or ModelRef becomes a resolved ModelRef."""
    if isinstance(model, ModelRef):
        return model.resolved()
    if isinstance(model, str | os.PathLike):
        return ModelRef(os.fspath(model)).resolved()
    if not callable(getattr(model, "predict", None)):
        raise TypeError(f"expected a FittedPlanner, a checkpoint path or a ModelRef, got {type(model).__name__}")
    return model


def is_outputs(x) -> bool:
    """True for PlannerOutputs or the path of an ``.npz`` outputs file (a checkpoint path is False)."""
    if isinstance(x, PlannerOutputs):
        return True
    return isinstance(x, str | os.PathLike) and os.fspath(x).endswith(".npz")


def as_outputs(x) -> PlannerOutputs:
    return x if isinstance(x, PlannerOutputs) else load_outputs(os.fspath(x))


@dataclass(frozen=True)
class ScoredPrediction:
    """scores: as :func:`curation.select.clip_scores`; outputs: the predictions (None unless kept)."""

    scores: pd.DataFrame
    outputs: PlannerOutputs | None = None


@dataclass(frozen=True)
class ScoreParams:
    """The criteria's parameters (DESIGN.md §3): weights α, β; εa agent score; δd metres."""

    alpha: float = 1.0
    beta: float = 1.0
    eps_a: float = EPS_A
    delta_d: float = DELTA_D
    use: tuple[str, ...] = CRITERIA

    def check(self) -> ScoreParams:
        """Fail before any work is sent out, with the same errors as clip_scores."""
        _check_params(self.eps_a, self.delta_d)
        normalise_and_rank(pd.DataFrame({"DE": [], "SC": [], "AU": []}), self.alpha, self.beta, self.use)
        return self


# --------------------------------------------------------------------------- reduction (driver)
def reduce_scores(pool: Pool, frame_df: pd.DataFrame, candidates, p: ScoreParams) -> pd.DataFrame:
    """Frame criteria (any order, any sharding) -> clip scores: coverage, per-clip sums, min–max, rank."""
    cands = [str(c) for c in candidates]
    check_coverage(pool, frame_df, cands)
    return normalise_and_rank(aggregate_clips(frame_df, cands), p.alpha, p.beta, p.use)


def engine_selection(engine, pool: Pool, outputs_or_model, n: int, labeled=(), alpha: float = 1.0,
                     beta: float = 1.0, eps_a: float = EPS_A, delta_d: float = DELTA_D,
                     allow_fewer: bool = False, use=CRITERIA) -> Selection:
    """:func:`curation.select.activead_selection` with the scores computed by ``engine``."""
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    use = tuple(use)
    scores = engine.score(pool, outputs_or_model, cands, alpha, beta, eps_a, delta_d, use)
    params = {"n": int(n), "alpha": float(alpha), "beta": float(beta), "eps_a": float(eps_a),
              "delta_d": float(delta_d), "use": list(use), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=top_n(scores, k), strategy="activead", params=params, scores=scores)


# --------------------------------------------------------------------------- wire format
_FIELDS = (("ego_plan", np.float32), ("agent_xy", np.float32), ("agent_score", np.float32),
           ("agent_class", np.int8), ("agent_traj", np.float32), ("agent_mode_prob", np.float32))


def _split_bytes(a: np.ndarray, offsets: np.ndarray) -> list[bytes]:
    a = np.ascontiguousarray(a)
    return [a[s:e].tobytes() for s, e in zip(offsets[:-1], offsets[1:], strict=True)]


def outputs_to_table(o: PlannerOutputs) -> pd.DataFrame:
    """One row per frame: sample_token, n_agents, n_modes, emb_dim, has_velocity and one bytes column
    per field (agent_velocity's empty where the outputs have none)."""
    F = o.n_frames
    frame_off = np.arange(F + 1, dtype=np.int64)
    cols = {"sample_token": o.sample_token.astype(object),
            "n_agents": np.diff(o.agent_offsets).astype(np.int64),
            "n_modes": np.full(F, o.n_modes, dtype=np.int64),
            "emb_dim": np.full(F, -1 if o.embedding is None else o.embedding.shape[1], dtype=np.int64),
            "ego_plan": _split_bytes(o.ego_plan, frame_off)}
    for name, _ in _FIELDS[1:]:
        cols[name] = _split_bytes(getattr(o, name), o.agent_offsets)
    cols["embedding"] = [b""] * F if o.embedding is None else _split_bytes(o.embedding, frame_off)
    cols["has_velocity"] = np.full(F, o.agent_velocity is not None)
    cols["agent_velocity"] = [b""] * F if o.agent_velocity is None else _split_bytes(o.agent_velocity, o.agent_offsets)
    return pd.DataFrame(cols)


def _join(col, dtype, shape) -> np.ndarray:
    return np.frombuffer(b"".join(col), dtype=dtype).reshape(shape).copy()


def table_to_outputs(t: pd.DataFrame) -> PlannerOutputs:
    """Inverse of :func:`outputs_to_table` (bit-exact)."""
    F = len(t)
    counts = t["n_agents"].to_numpy(np.int64)
    K = int(t["n_modes"].iloc[0]) if F else 6
    A = int(counts.sum())
    emb_dim = int(t["emb_dim"].iloc[0]) if F else -1
    return PlannerOutputs(
        sample_token=t["sample_token"].to_numpy().astype(str),
        ego_plan=_join(t["ego_plan"], np.float32, (F, 3, 6, 2)),
        agent_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        agent_xy=_join(t["agent_xy"], np.float32, (A, 2)),
        agent_score=_join(t["agent_score"], np.float32, (A,)),
        agent_class=_join(t["agent_class"], np.int8, (A,)),
        agent_traj=_join(t["agent_traj"], np.float32, (A, K, 6, 2)),
        agent_mode_prob=_join(t["agent_mode_prob"], np.float32, (A, K)),
        embedding=None if emb_dim < 0 else _join(t["embedding"], np.float32, (F, emb_dim)),
        agent_velocity=_join(t["agent_velocity"], np.float32, (A, 2)) if _has_velocity(t) else None)


def _has_velocity(t: pd.DataFrame) -> bool:
    """Whether a wire table carries agent_velocity: all its frames or none (a table of older workers
    has no such column)."""
    if not len(t) or "has_velocity" not in t:
        return False
    flags = t["has_velocity"].to_numpy(bool)
    if flags.any() != flags.all():
        raise OutputsError(f"outputs table: agent_velocity on {int(flags.sum())} of {len(flags)} frames "
                           f"(all or none)")
    return bool(flags[0])


# --------------------------------------------------------------------------- the interface
@runtime_checkable
class Engine(Protocol):
    """Inference and scoring over a pool; every engine gives the same results (scores to 1e-6)."""

    name: str

    def predict(self, model, pool: Pool, clip_ids) -> PlannerOutputs:
        """Outputs for every key frame of ``clip_ids`` (clip order, frame order inside a clip)."""

    def score(self, pool: Pool, outputs_or_model, candidates, alpha: float = 1.0, beta: float = 1.0,
              eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA) -> pd.DataFrame:
        """Same index and columns as :func:`curation.select.clip_scores`."""

    def predict_and_score(self, model, pool: Pool, candidates, alpha: float = 1.0, beta: float = 1.0,
                          eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA,
                          keep_outputs: bool = False) -> ScoredPrediction:
        """Inference and the per-frame criteria in one pass, then the reduction."""

    def close(self) -> None:
        """Release what the engine started."""
