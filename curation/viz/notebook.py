"""Helpers the marimo notebooks share: script arguments, HTML tables that the browser tests can read
back, and thin calls into :mod:`curation.api` (pool, budget, selection). No selection or training
logic lives here: that is :mod:`curation.api`, :mod:`curation.strategies` and :mod:`curation.select`."""

from __future__ import annotations

import functools
import html
import math
import os
import sys
import threading
from collections import OrderedDict

import pandas as pd

from curation.api import budget_from_fraction  # noqa: F401  (the notebooks' budget rule, re-exported)
from curation.errors import ActiveADError
from curation.pool.rules import DEFAULT_TAU_C

POOL_ARGS = {"dataroot": None, "version": None, "splits": None, "split": None}
#: set by ``activead app``: notebooks ignore the arguments meant for the others
SHARED_ARGS_ENV = "ACTIVEAD_APP_SHARED_ARGS"


class NotebookArgError(ActiveADError):
    """A notebook script argument that is unknown or of the wrong type."""


def _coerce(key: str, value, default):
    if default is None or value is None:
        return None if value in ("", None) else value
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                if value.lower() in ("", "1", "true", "yes"):
                    return True
                if value.lower() in ("0", "false", "no"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(default, float):
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise NotebookArgError(f"argument --{key.replace('_', '-')}: value {value!r} is not a "
                               f"{type(default).__name__}") from None


def parse_argv(argv: list[str]) -> dict:
    """``--key value`` / ``--key=value`` pairs to a dict (marimo's own rules), keys with '-' -> '_'."""
    from marimo._cli.parse_args import parse_args

    return {k.replace("-", "_"): v for k, v in parse_args(argv).items() if k}


def notebook_args(mo, defaults: dict, argv: list[str] | None = None) -> dict:
    """The notebook's arguments: ``defaults`` updated from ``mo.cli_args()`` (``marimo run nb.py --
    --gamma 0.5``, or ``python nb.py --gamma 0.5``), values coerced to the defaults' types.

    Outside a marimo context (pytest, ``app.run()``) ``mo.cli_args()`` raises; then ``argv`` (or
    nothing) is used. Unknown keys raise :class:`NotebookArgError`, unless ``$ACTIVEAD_APP_SHARED_ARGS``
    is set (``activead app`` runs all notebooks with one argument set).
    """
    raw: dict = {}
    try:
        raw = {k.replace("-", "_"): v for k, v in dict(mo.cli_args()).items() if k}
    except Exception:
        raw = parse_argv(argv) if argv is not None else {}
    if argv is not None:
        raw.update(parse_argv(argv))
    unknown = sorted(set(raw) - set(defaults))
    if os.environ.get(SHARED_ARGS_ENV):  # `activead app` hands one argument set to every notebook
        raw = {k: v for k, v in raw.items() if k in defaults}
    elif unknown:
        raise NotebookArgError(f"unknown argument(s) {', '.join('--' + u.replace('_', '-') for u in unknown)} "
                               f"(known: {', '.join('--' + k.replace('_', '-') for k in defaults)})")
    out = dict(defaults)
    for k, v in raw.items():
        out[k] = _coerce(k, v, defaults[k])
    return out


#: pools opened in this process, shared by every notebook session: ``activead app`` serves all the
#: notebooks from one marimo server whose sessions run as threads of one process (marimo's run mode
#: without ``isolate_apps``), so a second session, or another notebook, reuses the pool the first one
#: read. {(dataroot, version, splits): (source signature, {(split, tau_c): Pool})}, least recently
#: used dropped beyond MAX_POOLS. Notebooks only read a pool; they never change its frames or clips.
MAX_POOLS = 4
_POOLS: OrderedDict = OrderedDict()
_POOLS_LOCK = threading.Lock()
_LOAD_LOCKS: dict = {}


def _entries(folder: str) -> tuple | None:
    """(name, size, mtime ns) of a folder's entries, sorted; None when it cannot be listed."""
    try:
        with os.scandir(folder) as it:
            out = []
            for e in it:
                try:
                    st = e.stat()
                except OSError:
                    continue
                out.append((e.name, st.st_size, st.st_mtime_ns))
    except OSError:
        return None
    return tuple(sorted(out))


def source_signature(dataroot: str, version: str, splits: str | None = None) -> tuple:
    """What a pool is read from, cheaply: (name, size, mtime ns) of the dataroot's own entries (build
    markers, splits), of ``<version>/`` (the tables, splits.json), of ``can_bus/`` and of the
    ``splits`` file. A table rewritten, a CAN bus file added or a splits file edited changes it."""
    sig = [_entries(dataroot), _entries(os.path.join(dataroot, version)),
           _entries(os.path.join(dataroot, "can_bus"))]
    if splits:
        try:
            st = os.stat(splits)
            sig.append((st.st_size, st.st_mtime_ns))
        except OSError:
            sig.append(None)
    return tuple(sig)


def open_pool(dataroot: str | None, version: str | None, splits: str | None = None, split: str | None = None,
              tau_c: float = DEFAULT_TAU_C, progress: bool = True):
    """The pool the notebook works on: a nuScenes-format dataroot, or the embedded default pool (which
    ``activead app`` builds before serving; a notebook never starts the build).

    The dataset is read once per process and reused while its files are unchanged
    (:func:`source_signature`, checked on every call); ``split`` and ``tau_c`` are derived from it
    (``Pool.with_tau_c``, ``Pool.split``: what loading with them gives). The same arguments give the
    same Pool object, whose fingerprint keys whatever is derived from it. Sessions asking at once
    wait for one read."""
    from curation import api
    from curation.pool.default import ensure_default_pool

    bad_tau = not (isinstance(tau_c, int | float) and math.isfinite(tau_c)) or tau_c < 0
    if (dataroot and not version) or bad_tau:  # api's one-line errors, raised before any read
        return api.open_pool(dataroot, version, splits, split, tau_c, build=False, progress=progress)
    if dataroot:
        root, ver = os.path.abspath(os.path.expanduser(str(dataroot))), str(version)
    else:
        root, default_version = ensure_default_pool(progress=progress, build=False)
        ver = str(version or default_version)
    splits_abs = os.path.abspath(os.path.expanduser(str(splits))) if splits else None
    key, sub = (root, ver, splits_abs), (split or None, float(tau_c))
    with _POOLS_LOCK:
        load_lock = _LOAD_LOCKS.setdefault(key, threading.Lock())
    with load_lock:
        sig = source_signature(root, ver, splits_abs)
        with _POOLS_LOCK:
            held = _POOLS.get(key)
            if held is None or held[0] != sig:
                held = None
            else:
                _POOLS.move_to_end(key)
        if held is None:
            import time

            t0 = time.monotonic()
            stderr(f"activead: reading the pool {root} ({ver}) for the notebooks ...")
            base = api.open_pool(root, ver, splits_abs, None, DEFAULT_TAU_C, build=False, progress=progress)
            stderr(f"activead: pool read: {len(base)} clips in {time.monotonic() - t0:.1f} s (kept for every session "
                   "while its files are unchanged)")
            held = (sig, {(None, float(DEFAULT_TAU_C)): base})
            with _POOLS_LOCK:
                _POOLS[key] = held
                while len(_POOLS) > MAX_POOLS:
                    _POOLS.popitem(last=False)
        derived = held[1]
        if sub not in derived:
            base = derived[(None, float(DEFAULT_TAU_C))]
            at_tau = derived.get((None, float(tau_c)))
            if at_tau is None:
                at_tau = derived[(None, float(tau_c))] = base.with_tau_c(float(tau_c))
            derived[sub] = at_tau.split(split or None)
        return derived[sub]


def running_as_app(mo) -> bool:
    """True under ``marimo run``/``edit`` (a browser is attached), False as a script or in pytest."""
    try:
        return bool(mo.running_in_notebook())
    except Exception:
        return False


def _script_hook(prog: str, kind, value, tb) -> None:
    if isinstance(value, (ActiveADError, FileNotFoundError)):
        from curation.errors import exit_one_line

        exit_one_line(prog, value)
    sys.__excepthook__(kind, value, tb)


def script_errors(mo, prog: str) -> None:
    """As a script (``python notebooks/<prog> ...``), a bad argument or input ends the run as one line on
    stderr, ``<prog>: error: <message>``, exit 2, like the CLI (:func:`curation.errors.exit_one_line`);
    other exceptions keep their traceback. Under ``marimo run`` the page shows errors and nothing changes.
    Called from each notebook's setup cell (marimo rewrites the ``__main__`` block when it saves)."""
    if not running_as_app(mo):
        sys.excepthook = functools.partial(_script_hook, prog)


def table_html(df: pd.DataFrame, css_class: str, key: str | None = None, floats: str = "{:.3f}",
               formats: dict | None = None) -> str:
    """A plain HTML table with ``class=css_class``; rows carry ``data-key`` from column ``key``.

    Floats show as ``formats[column]`` (e.g. :func:`curation.viz.charts.display_formats`), else as
    ``floats``; a missing value as "—". Cells carry ``data-col``, so a browser test reads a value with
    ``tr[data-key=K] td[data-col=C]``.
    """
    formats = formats or {}
    cols = list(df.columns)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in cols)
    rows = []
    for rec in df.itertuples(index=False, name=None):
        cells = []
        for c, v in zip(cols, rec, strict=True):
            if isinstance(v, float):
                text = "—" if v != v else formats.get(c, floats).format(v)
            else:
                text = str(v)
            cells.append(f'<td data-col="{html.escape(str(c))}">{html.escape(text)}</td>')
        k = rec[cols.index(key)] if key else ""
        rows.append(f'<tr data-key="{html.escape(str(k))}">{"".join(cells)}</tr>')
    return (f'<table class="{css_class}" style="border-collapse:collapse;font-size:0.85em">'
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>")


def allocation_html(allocation: pd.DataFrame) -> str:
    """Ego-Diversity's allocation (subset, category, available, P, quota, picked) as an HTML table
    with class ``activead-allocation`` and row key ``subset/category``."""
    a = allocation[["subset", "category", "available", "P", "quota", "picked"]].copy()
    a.insert(0, "leaf", a["subset"].astype(str) + "/" + a["category"].astype(str))
    for c in ("available", "quota", "picked"):
        a[c] = a[c].astype(int)
    a["P"] = a["P"].astype(float)
    return table_html(a, "activead-allocation", key="leaf", floats="{:.4f}")


def selected_table(pool, ids) -> pd.DataFrame:
    """The picked clips in selection order: clip_id, scene_name, subset, category, avg_speed (m/s),
    n_left, n_right, n_frames."""
    cols = ["scene_name", "subset", "category", "avg_speed", "n_left", "n_right", "n_frames"]
    t = pool.clips.loc[list(ids), cols].reset_index()
    t.insert(0, "order", range(1, len(t) + 1))
    return t


def strategy_names() -> list[str]:
    """The registered strategies' canonical names (the notebooks' choices)."""
    from curation import strategies

    return strategies.names()


def canonical_strategy(name: str) -> str:
    """The canonical name of a strategy or alias; an unknown one raises :class:`NotebookArgError`."""
    from curation import strategies
    from curation.errors import SelectionError

    try:
        return strategies.get(name).name
    except SelectionError:
        raise NotebookArgError(f"argument --strategy: value '{name}' is not one of "
                               f"{', '.join(strategies.names())}") from None


def select_by_command(pool, strategy: str, n: int, labeled=(), outputs=None, seed: int = 0,
                      allow_fewer: bool = False, **params):
    """The Selection that ``activead select <strategy>`` makes with these options (:func:`curation.api.select`;
    ``params`` are the strategy's, e.g. gamma, alpha, use, max_iter; others are ignored)."""
    from curation import api

    return api.select(pool, canonical_strategy(strategy), n, labeled, params, seed, outputs=outputs,
                      allow_fewer=allow_fewer)


def predict(fitted, pool, clip_ids, progress: bool = True):
    """``fitted.predict(pool, clip_ids)``, with its progress bar (BEV cache, frames) on stderr, the
    app's console, where the planner's predict takes ``progress``."""
    from curation.planner import progress_kw

    return fitted.predict(pool, list(clip_ids), **progress_kw(fitted.predict, progress))


def check_choice(key: str, value, choices) -> None:
    """Raise :class:`NotebookArgError` naming ``--key`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise NotebookArgError(f"argument --{key.replace('_', '-')}: value '{value}' is not one of "
                               f"{', '.join(map(str, choices))}")


def labeled_and_round(pool, labeled_manifest: str | None, force: bool = False) -> tuple[list[str], int]:
    """(labeled ids, this round's number) from the previous round's manifest, as the CLI's --labeled."""
    from curation import api

    return api.previous_round(pool, labeled_manifest, force)


def stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def covered_clips(pool, outputs, labeled=()) -> list[str]:
    """Clip ids (pool order) whose every key frame is in ``outputs``, without the ``labeled`` ones."""
    ids = list(pool.clip_slices)
    full = pool.clips_covered(outputs.sample_token, ids) == pool.clips.loc[ids, "n_frames"].to_numpy()
    lab = set(map(str, labeled))
    return [c for c, ok in zip(ids, full, strict=True) if ok and c not in lab]


def read_results(path: str) -> pd.DataFrame:
    """A bench ``results.parquet`` (strategy, budget, seed, metric, value), validated."""
    from curation.io import input_file
    from curation.viz.charts import check_results

    input_file(path, NotebookArgError, "results file")
    try:
        df = pd.read_parquet(path)
    except Exception as e:
        raise NotebookArgError(f"{path}: not a readable parquet file ({e})") from None
    return check_results(df, where=path)


def comparison_table(summary: pd.DataFrame, metric: str) -> pd.DataFrame:
    """Strategies × budgets of one metric from :func:`curation.viz.charts.summary_table`, cells
    "mean ± std" (4 significant decimals); one row per strategy."""
    s = summary[summary["metric"] == metric].copy()
    s["cell"] = [f"{m:.4f} ± {0.0 if pd.isna(d) else d:.4f}" for m, d in zip(s["mean"], s["std"], strict=True)]
    t = s.pivot(index="strategy", columns="budget", values="cell")
    t.columns = [f"budget {c}" for c in t.columns]
    return t.reset_index()
