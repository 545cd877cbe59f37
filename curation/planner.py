"""The Planner protocol (DESIGN.md §2): what the loop needs from any planner.

A team's planner registers under the ``activead.planners`` entry-point group (a zero-argument
factory, or a class, that returns a :class:`Planner`).
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Protocol, runtime_checkable

from curation.errors import ActiveADError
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


def progress_kw(method, progress: bool) -> dict:
    """``{"progress": progress}`` when a planner's ``fit`` / ``predict`` takes that keyword (the
    built-in planners do; a team's own planner need not), else ``{}``."""
    import inspect
    try:
        return {"progress": progress} if "progress" in inspect.signature(method).parameters else {}
    except (TypeError, ValueError):
        return {}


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
        raise ActiveADError(f"{path}: not a readable checkpoint ({type(e).__name__}: {_one_line(e)})") from None
    if not isinstance(ck, dict):
        raise ActiveADError(f"{path}: not a checkpoint (a {type(ck).__name__}, not a dict)")
    return ck


def _one_line(e: Exception) -> str:
    """The line of a torch.load error that says what is wrong: a weights-only refusal's own reason
    (what the file holds), not torch's advice around it; else the first line."""
    lines = [t.strip() for t in str(e).splitlines() if t.strip()]
    reasons = [t for t in lines[1:] if not t.startswith("Check the documentation")]
    if lines and lines[0].startswith("Weights only load failed") and reasons:
        return " ".join(reasons)[:300]
    return (lines[0] if lines else "")[:300]


def checkpoint_planner(path: str) -> str | None:
    """The ``planner`` field of a checkpoint file, None if absent: lets the CLI and the engines pick
    the planner of a checkpoint without importing ``model``."""
    name = read_checkpoint(path).get("planner")
    return str(name) if name else None


class CheckpointConfigError(ActiveADError):
    """A checkpoint whose config or weights do not make a valid planner (unknown key, wrong type,
    out of bounds, weights of another shape)."""


def checked_config(path: str, config, cls, bounds: dict | None = None) -> dict:
    """A checkpoint's ``config`` checked like CLI arguments before anything is built from it.

    ``cls`` is the planner's config dataclass: every key must be one of its fields and of its
    default's type (an int for an int field, a finite int or float for a float field, a bool for a
    bool). ``bounds`` (default ``cls.BOUNDS``) maps a field to ``(lo, hi)``, inclusive, or a label to
    ``(fn, lo, hi, reads)`` with ``fn(values) -> number`` for a bound on derived sizes (a BEV grid's
    cells per side), ``reads`` the fields ``fn`` reads, which the error names with their values.
    Returns the dict to build ``cls`` from; a :class:`CheckpointConfigError` names the file, the
    field and the value otherwise."""
    import math
    from dataclasses import MISSING, fields

    def bad(key, value, why):
        raise CheckpointConfigError(f"{path}: config field '{key}': {json_text(value)} {why}")

    if not isinstance(config, dict):
        raise CheckpointConfigError(f"{path}: field 'config' is a {type(config).__name__}, not an object")
    known = {f.name: f for f in fields(cls)}
    for key in config:
        if key not in known:
            raise CheckpointConfigError(f"{path}: config field '{key}' is unknown "
                                        f"(known: {', '.join(sorted(known))})")
    values = {}
    for key, value in config.items():
        f = known[key]
        default = f.default if f.default is not MISSING else None
        if isinstance(default, bool):
            if not isinstance(value, bool):
                bad(key, value, "is not a boolean")
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                bad(key, value, "is not an integer")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                bad(key, value, "is not a finite number")
            value = float(value)
        elif default is not None and not isinstance(value, type(default)):
            bad(key, value, f"is not a {type(default).__name__}")
        values[key] = value
    full = {f.name: values.get(f.name, f.default) for f in known.values() if f.default is not MISSING}
    specs = (getattr(cls, "BOUNDS", {}) if bounds is None else bounds).items()
    for key, spec in sorted(specs, key=lambda kv: len(kv[1]) == 4):  # fields first, then derived sizes
        fn, lo, hi, reads = spec if len(spec) == 4 else (None, *spec, ())
        v = fn(full) if fn is not None else full.get(key)
        if v is None:
            continue
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            if fn is None:
                raise CheckpointConfigError(f"{path}: config field '{key}': {json_text(config.get(key, v))} is "
                                            f"outside [{lo:g}, {hi:g}]")
            given = ", ".join(f"{k}={json_text(full[k])}" for k in reads)
            raise CheckpointConfigError(f"{path}: config fields {given}: {key} = {json_text(round(v, 6))} is "
                                        f"outside [{lo:g}, {hi:g}]")
    return values


def json_text(value, limit: int = 60) -> str:
    """A value as short JSON for a one-line message."""
    import json

    try:
        t = json.dumps(value)
    except (TypeError, ValueError):
        t = repr(value)
    return t if len(t) <= limit else t[:limit] + "…"


def load_weights(path: str, module, state) -> None:
    """``module.load_state_dict(state)``; weights of another shape or missing tensors raise a
    :class:`CheckpointConfigError` naming the file instead of torch's multi-line RuntimeError."""
    if not isinstance(state, dict):
        raise CheckpointConfigError(f"{path}: field 'state' is a {type(state).__name__}, not a dict of tensors")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as e:
        first = str(e).strip().splitlines()
        detail = " ".join(s.strip() for s in first[:2])[:200]
        raise CheckpointConfigError(f"{path}: field 'state' does not fit the config ({detail})") from None
