"""The Planner protocol (DESIGN.md §2): what the loop needs from any planner.

A team's planner registers under the ``activead.planners`` entry-point group: a class, or a factory,
called with the planner options given (``epochs``, ``device``; none by default) and returning a
:class:`Planner`. :func:`get_planner` checks it at the boundary: an entry point that does not load,
an option it does not take, a missing method, ``fit`` without the ``seed`` keyword, and, for a
planner that is not built in, a fitted planner without ``predict`` / ``save`` or a ``predict`` that
returns something other than :class:`PlannerOutputs` covering every key frame asked, are each a
one-line :class:`PlannerContractError`. What the planner itself raises is its own and keeps its
traceback.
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
    sig = _signature(method)
    return {"progress": progress} if sig is not None and "progress" in sig.parameters else {}


class PlannerContractError(ActiveADError):
    """A registered planner that breaks the protocol of docs/DESIGN.md §2 (what the message names)."""


class PlannerOptionError(PlannerContractError):
    """Planner options that the planner's class or factory does not take (``.options``)."""

    def __init__(self, name: str, options: list[str]):
        super().__init__(f"planner '{name}' takes no option {', '.join(options)}")
        self.options = options


BUILT_IN = ("model.", "curation.")  # entry-point modules of the planners this project ships (and tests)


def _signature(fn):
    import inspect
    try:
        return inspect.signature(fn)
    except (TypeError, ValueError):
        return None


def _takes(fn, key: str) -> bool:
    """Whether ``fn`` takes the keyword ``key`` (or any keyword); True when its signature is unknown."""
    sig = _signature(fn)
    return sig is None or any(p.kind == p.VAR_KEYWORD or (p.name == key and p.kind in (p.KEYWORD_ONLY,
                                                                                      p.POSITIONAL_OR_KEYWORD))
                              for p in sig.parameters.values())


def get_planner(name: str, **kwargs) -> Planner:
    """The registered planner ``name`` built with ``kwargs`` (its options), checked at the boundary
    (module docstring); a planner not shipped here comes wrapped so that what it returns is checked."""
    eps = available_planners()
    if name not in eps:
        raise ActiveADError(f"unknown planner '{name}' (registered: {', '.join(sorted(eps)) or 'none'})")
    ep = eps[name]
    try:
        factory = ep.load()
    except Exception as e:
        raise PlannerContractError(f"planner '{name}': entry point '{ep.value}' does not load "
                                   f"({type(e).__name__}: {_one_line(e)})") from None
    if not callable(factory):
        raise PlannerContractError(f"planner '{name}': entry point '{ep.value}' is a {type(factory).__name__}, "
                                   "not a class or factory")
    unknown = [k for k in kwargs if not _takes(factory, k)]
    if unknown:
        raise PlannerOptionError(name, unknown)
    try:
        planner = factory(**kwargs)
    except ConfigValueError as e:  # the config class may be a base shared by variants: name the planner asked for
        raise ConfigValueError(f"planner '{name}': {e}") from None
    missing = [m for m in ("fit", "load") if not callable(getattr(planner, m, None))]
    if missing:
        raise PlannerContractError(f"planner '{name}': '{ep.value}' made a {type(planner).__name__} without "
                                   + " and ".join(f"{m}()" for m in missing) + " (docs/DESIGN.md §2)")
    if not _takes(planner.fit, "seed"):
        raise PlannerContractError(f"planner '{name}': fit() must take the keyword 'seed' (fit(pool, labeled_ids, "
                                   "oracle, seed=...), docs/DESIGN.md §2)")
    return planner if ep.value.startswith(BUILT_IN) else CheckedPlanner(planner, name)


def checked_fitted(name: str, fitted, made_by: str):
    """``fitted`` if it has ``predict`` and ``save``, else a :class:`PlannerContractError`."""
    missing = [m for m in ("predict", "save") if not callable(getattr(fitted, m, None))]
    if missing:
        raise PlannerContractError(f"planner '{name}': {made_by} returned a {type(fitted).__name__} without "
                                   + " and ".join(f"{m}()" for m in missing) + " (docs/DESIGN.md §2)")
    return fitted


def checked_outputs(name: str, outputs, pool: Pool, clip_ids) -> PlannerOutputs:
    """``outputs`` if it is :class:`PlannerOutputs` holding every key frame of ``clip_ids`` (the frames
    of other datasets are allowed), else a :class:`PlannerContractError` saying what is missing."""
    import numpy as np

    if not isinstance(outputs, PlannerOutputs):
        raise PlannerContractError(f"planner '{name}': predict() returned a {type(outputs).__name__}, "
                                   "not PlannerOutputs (curation.outputs)")
    clip_ids = list(clip_ids)
    got = pool.clips_covered(outputs.sample_token, clip_ids)
    want = pool.clips.loc[clip_ids, "n_frames"].to_numpy()
    short = np.flatnonzero(got < want)
    if short.size:
        i = int(short[0])
        raise PlannerContractError(
            f"planner '{name}': predict() left out key frames of {short.size} of the {len(clip_ids)} clips asked; "
            f"first {clip_ids[i]} ({int(got[i])} of {int(want[i])} key frames)")
    return outputs


def save_fitted(fitted, path: str) -> None:
    """``fitted.save`` into a temporary file beside ``path``, renamed into place when it returns
    (:func:`curation.io.atomic_path`): a save that fails leaves the previous file at ``path``."""
    from curation.io import atomic_path

    with atomic_path(path) as tmp:
        fitted.save(tmp)


class _Checked:
    """A team's object (``_inner``) behind the protocol's checks; every attribute but the checked
    methods is its own."""

    def __init__(self, inner, name: str):
        self._inner, self._name = inner, name

    def __getattr__(self, key):
        if key.startswith("__") or key in ("_inner", "_name"):
            raise AttributeError(key)
        return getattr(self._inner, key)


class CheckedPlanner(_Checked):
    """A team's planner whose fitted planners are checked (:func:`checked_fitted`, :class:`CheckedFitted`)."""

    def fit(self, pool: Pool, labeled_ids, oracle, seed: int = 0, progress: bool = False):
        fit = self._inner.fit
        fitted = fit(pool, labeled_ids, oracle, seed=seed, **progress_kw(fit, progress))
        return CheckedFitted(checked_fitted(self._name, fitted, "fit()"), self._name)

    def load(self, path: str):
        return CheckedFitted(checked_fitted(self._name, self._inner.load(path), "load()"), self._name)


class CheckedFitted(_Checked):
    """A team's fitted planner whose ``predict`` is checked (:func:`checked_outputs`)."""

    def predict(self, pool: Pool, clip_ids, progress: bool = False) -> PlannerOutputs:
        from curation.errors import OutputsError

        clip_ids = list(clip_ids)
        predict = self._inner.predict
        try:
            outputs = predict(pool, clip_ids, **progress_kw(predict, progress))
        except OutputsError as e:  # the PlannerOutputs it built refused its arrays: say whose they are
            raise PlannerContractError(f"planner '{self._name}': predict(): {e}") from None
        return checked_outputs(self._name, outputs, pool, clip_ids)


def read_checkpoint(path: str) -> dict:
    """A checkpoint file as a dict, read with ``torch.load(..., weights_only=True)``; a missing or
    unreadable file raises an ActiveADError naming it."""
    import torch

    from curation.errors import ActiveADError
    from curation.io import input_file

    input_file(path, ActiveADError, "checkpoint")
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


class ConfigValueError(ActiveADError):
    """A planner option of the wrong type or outside its config's ``BOUNDS`` (raised as the config is
    built, see :func:`check_config`)."""


class CheckpointConfigError(ActiveADError):
    """A checkpoint whose config or weights do not make a valid planner (unknown key, wrong type,
    out of bounds, weights of another shape)."""


def checked_config(path: str, config, cls, bounds: dict | None = None, error: type = CheckpointConfigError,
                   noun: str = "config field") -> dict:
    """A checkpoint's ``config`` checked like CLI arguments before anything is built from it.

    ``cls`` is the planner's config dataclass: every key must be one of its fields and of its
    default's type (an int for an int field, a finite int or float for a float field, a bool for a
    bool). ``bounds`` (default ``cls.BOUNDS``) maps a field to ``(lo, hi)``, inclusive, or a label to
    ``(fn, lo, hi, reads)`` with ``fn(values) -> number`` for a bound on derived sizes (a BEV grid's
    cells per side), ``reads`` the fields ``fn`` reads, which the error names with their values.
    Returns the dict to build ``cls`` from; an ``error`` (default :class:`CheckpointConfigError`)
    names the file, the field (``noun``) and the value otherwise."""
    import math
    from dataclasses import MISSING, fields

    def bad(key, value, why):
        raise error(f"{path}: {noun} '{key}': {json_text(value)} {why}")

    if not isinstance(config, dict):
        raise error(f"{path}: field 'config' is a {type(config).__name__}, not an object")
    known = {f.name: f for f in fields(cls)}
    for key in config:
        if key not in known:
            raise error(f"{path}: {noun} '{key}' is unknown (known: {', '.join(sorted(known))})")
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
                raise error(f"{path}: {noun} '{key}': {json_text(config.get(key, v))} is outside [{lo:g}, {hi:g}]")
            given = ", ".join(f"{k}={json_text(full[k])}" for k in reads)
            raise error(f"{path}: {noun}s {given}: {key} = {json_text(round(v, 6))} is outside [{lo:g}, {hi:g}]")
    return values


def check_config(config) -> None:
    """A planner config dataclass's own values checked as :func:`checked_config` checks a
    checkpoint's (types, ``BOUNDS``); called from the config's ``__post_init__``, so that an option
    out of range is one :class:`ConfigValueError` naming it, not a failure deep in a training."""
    from dataclasses import fields

    checked_config(type(config).__name__, {f.name: getattr(config, f.name) for f in fields(config)}, type(config),
                   error=ConfigValueError, noun="option")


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
    import torch

    if not isinstance(state, dict):
        raise CheckpointConfigError(f"{path}: field 'state' is a {type(state).__name__}, not a dict of tensors")
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor) or v.is_complex():
            what = type(v).__name__ if not isinstance(v, torch.Tensor) else f"a {v.dtype} tensor"
            raise CheckpointConfigError(f"{path}: field 'state': entry {json_text(k) if isinstance(k, str) else repr(k)[:60]} "
                                        f"holds {what}; a state holds named real tensors")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as e:
        first = str(e).strip().splitlines()
        detail = " ".join(s.strip() for s in first[:2])[:200]
        raise CheckpointConfigError(f"{path}: field 'state' does not fit the config ({detail})") from None
