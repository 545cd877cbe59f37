"""The Planner protocol (DESIGN.md §2): what the loop needs from any planner.

A team's planner registers under the ``activead.planners`` entry-point group (a zero-argument
factory, or a class, that returns a :class:`Planner`).
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Protocol, runtime_checkable

from curation.outputs import PlannerOutputs
from curation.pool import Pool


@runtime_checkable
class FittedPlanner(Protocol):
    def predict(self, pool: Pool, clip_ids) -> PlannerOutputs:
        """Outputs for every key frame of ``clip_ids``."""

    def save(self, path: str) -> None:
        """Write a checkpoint that :meth:`Planner.load` reads back."""


@runtime_checkable
class Planner(Protocol):
    name: str

    def fit(self, pool: Pool, labeled_ids, oracle, seed: int) -> FittedPlanner:
        """Train from scratch on the labeled clips; labels come only from ``oracle``."""

    def load(self, path: str) -> FittedPlanner:
        """A fitted planner from a checkpoint written by ``FittedPlanner.save``."""


def available_planners() -> dict[str, object]:
    """name -> entry point of every registered planner."""
    return {ep.name: ep for ep in entry_points(group="activead.planners")}


def get_planner(name: str, **kwargs) -> Planner:
    eps = available_planners()
    if name not in eps:
        from curation.errors import ActiveADError
        raise ActiveADError(f"unknown planner '{name}' (registered: {', '.join(sorted(eps)) or 'none'})")
    return eps[name].load()(**kwargs)


def read_checkpoint(path: str) -> dict:
    """A checkpoint file as a dict, read with ``torch.load(..., weights_only=True)``; a missing or
    unreadable file raises an ActiveADError naming it."""
    import os

    import torch

    from curation.errors import ActiveADError
    if not os.path.exists(path):
        raise ActiveADError(f"{path}: checkpoint not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ActiveADError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict):
        raise ActiveADError(f"{path}: not a checkpoint (a {type(ck).__name__}, not a dict)")
    return ck


def checkpoint_planner(path: str) -> str | None:
    """The ``planner`` field of a checkpoint file, None if absent: lets the CLI and the engines pick
    the planner of a checkpoint without importing ``model``."""
    name = read_checkpoint(path).get("planner")
    return str(name) if name else None
