"""Engines for inference and scoring (DESIGN.md §6): ``local`` (in-process) and ``ray`` (Ray Data
``map_batches`` over clip shards on an actor pool). Both give the same results.

>>> with make_engine("ray", num_cpus=2) as eng:                       # doctest: +SKIP
...     scores = eng.score(pool, ModelRef("planner.ckpt"), pool.clip_ids)
"""

from __future__ import annotations

from curation.engine.base import (
    Engine,
    EngineError,
    ModelRef,
    ScoredPrediction,
    ScoreParams,
    outputs_to_table,
    table_to_outputs,
)
from curation.engine.cli import ENGINE_OPTIONS, EngineOpt, RayAddressOpt, engine_from_options
from curation.engine.local import LocalEngine

ENGINES = ("local", "ray")


def make_engine(name: str = "local", address: str | None = None, num_cpus: int | None = None,
                **kwargs) -> Engine:
    """An engine by name. ``ray``: joins the cluster at ``address`` (a clean EngineError naming it
    if unreachable), else starts a local Ray instance with ``num_cpus`` (default: this machine's
    CPUs) that stops on ``close()``; ``kwargs`` go to :class:`~curation.engine.ray_engine.RayEngine`
    (num_workers, num_gpus, clips_per_batch, max_restarts, max_task_retries, pool_transport, ...)."""
    if name == "local":
        if address is not None:
            raise EngineError("--ray-address needs --engine ray")
        if kwargs:
            raise EngineError(f"the local engine takes no options, got {sorted(kwargs)}")
        return LocalEngine()
    if name == "ray":
        from curation.engine.ray_engine import RayEngine
        return RayEngine(address=address, num_cpus=num_cpus, **kwargs)
    raise EngineError(f"unknown engine '{name}' (choose from {', '.join(ENGINES)})")


__all__ = ["ENGINES", "ENGINE_OPTIONS", "Engine", "EngineError", "EngineOpt", "LocalEngine", "ModelRef",
           "RayAddressOpt", "ScoreParams", "ScoredPrediction", "engine_from_options", "make_engine",
           "outputs_to_table", "table_to_outputs"]
