"""Helpers the marimo notebooks share: script arguments, pool opening and HTML tables that the
browser tests can read back. No selection logic lives here: that is :mod:`curation.select`."""

from __future__ import annotations

import html
import math
import os
import sys

import pandas as pd

from curation.errors import ActiveADError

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


def open_pool(dataroot: str | None, version: str | None, splits: str | None = None, split: str | None = None,
              tau_c: float = 4.0, progress: bool = True):
    """The pool the notebook works on: a nuScenes-format dataroot, or the embedded default pool."""
    from curation.pool import load_pool

    return load_pool(dataroot or None, version or None, splits=splits or None, split=split or None,
                     tau_c=tau_c, progress=progress)


def running_as_app(mo) -> bool:
    """True under ``marimo run``/``edit`` (a browser is attached), False as a script or in pytest."""
    try:
        return bool(mo.running_in_notebook())
    except Exception:
        return False


def table_html(df: pd.DataFrame, css_class: str, key: str | None = None, floats: str = "{:.3f}") -> str:
    """A plain HTML table with ``class=css_class``; rows carry ``data-key`` from column ``key``.

    Cells carry ``data-col``, so a browser test reads a value with ``tr[data-key=K] td[data-col=C]``.
    """
    cols = list(df.columns)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in cols)
    rows = []
    for rec in df.itertuples(index=False, name=None):
        cells = []
        for c, v in zip(cols, rec, strict=True):
            text = floats.format(v) if isinstance(v, float) else str(v)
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


def budget_from_fraction(n_clips: int, fraction: float) -> int:
    """Clips for a budget given as a fraction of the pool's N clips: ⌊fraction · N + ½⌋, the rule of
    ``activead select ... --fraction``."""
    from curation.errors import SelectionError

    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise SelectionError(f"--fraction must be in (0, 1], got {fraction}")
    return int(math.floor(fraction * n_clips + 0.5))


#: ``activead select`` subcommand -> needs planner outputs
STRATEGY_COMMANDS = {"diversity": False, "random": False, "activead": True, "coreset": True, "activeft": True}


def select_by_command(pool, strategy: str, n: int, labeled=(), outputs=None, gamma: float = 0.5, seed: int = 0,
                      alpha: float = 1.0, beta: float = 1.0, eps_a: float = 0.5, delta_d: float = 3.0,
                      use=("DE", "SC", "AU"), max_iter: int = 300, allow_fewer: bool = False):
    """The Selection that ``activead select <strategy>`` makes with these options (same library calls)."""
    from curation import select as S

    if strategy not in STRATEGY_COMMANDS:
        raise NotebookArgError(f"argument --strategy: value '{strategy}' is not one of "
                               f"{', '.join(STRATEGY_COMMANDS)}")
    if STRATEGY_COMMANDS[strategy] and outputs is None:
        raise NotebookArgError(f"argument --outputs: strategy '{strategy}' needs a planner outputs file")
    labeled = list(labeled)
    if strategy == "diversity":
        return S.ego_diversity(pool, n, gamma, labeled, seed, allow_fewer)
    if strategy == "random":
        return S.random_selection(pool, n, labeled, seed, allow_fewer)
    if strategy == "activead":
        return S.activead_selection(pool, outputs, n, labeled, alpha, beta, eps_a, delta_d, allow_fewer, tuple(use))
    if strategy == "coreset":
        return S.coreset_selection(pool, outputs, n, labeled, seed, allow_fewer)
    return S.activeft_selection(pool, outputs, n, labeled, seed, max_iter=max_iter, allow_fewer=allow_fewer)


def check_choice(key: str, value, choices) -> None:
    """Raise :class:`NotebookArgError` naming ``--key`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise NotebookArgError(f"argument --{key.replace('_', '-')}: value '{value}' is not one of "
                               f"{', '.join(map(str, choices))}")


def labeled_and_round(pool, labeled_manifest: str | None, force: bool = False) -> tuple[list[str], int]:
    """(labeled ids, this round's number) from the previous round's manifest, as the CLI's --labeled."""
    if not labeled_manifest:
        return [], 0
    from curation.manifest import labeled_from, read_manifest

    return labeled_from(labeled_manifest, pool, force), read_manifest(labeled_manifest).round + 1


def stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def covered_clips(pool, outputs, labeled=()) -> list[str]:
    """Clip ids (pool order) whose every key frame is in ``outputs``, without the ``labeled`` ones."""
    import numpy as np

    have = np.zeros(len(pool.frames), dtype=bool)
    rows = pool.rows_for_tokens(outputs.sample_token)
    have[rows[rows >= 0]] = True
    lab = set(map(str, labeled))
    return [c for c, sl in pool.clip_slices.items() if c not in lab and have[sl].all()]


def first_round(pool, cache_dir: str, fraction: float = 0.1, gamma: float = 0.5, planner: str = "lidar-bev",
                seed: int = 0, progress: bool = True) -> tuple[str, str]:
    """The loop's first round for the app: Ego-Diversity picks ⌊fraction · |train| + ½⌋ clips of the
    train split, the Oracle reveals them, ``planner`` trains from scratch and predicts the other train
    clips. The manifest is made on the train pool: open the pool with ``split="train"`` to use it.

    Cached under ``cache_dir/<key>/`` (key: pool fingerprint and parameters): round0.json (the
    manifest of the labeled clips), outputs.npz, model checkpoint. Returns (manifest path, outputs path).
    """
    import hashlib
    import json

    from curation.manifest import manifest_from_selection, write_manifest
    from curation.oracle import Oracle
    from curation.outputs import save_outputs
    from curation.planner import get_planner
    from curation.select import ego_diversity

    key = hashlib.sha256(json.dumps([pool.fingerprint, fraction, gamma, planner, seed]).encode()).hexdigest()[:16]
    d = os.path.join(cache_dir, key)
    manifest_path, out_path = os.path.join(d, "round0.json"), os.path.join(d, "outputs.npz")
    if os.path.exists(manifest_path) and os.path.exists(out_path):
        return manifest_path, out_path
    os.makedirs(d, exist_ok=True)
    train = pool.split("train") if "train" in set(pool.clips["split"].dropna()) else pool
    sel = ego_diversity(train, budget_from_fraction(len(train), fraction), gamma=gamma, seed=seed)
    if progress:
        stderr(f"first round: Ego-Diversity picked {len(sel.ids)} of {len(train)} train clips; "
               f"training planner '{planner}' from scratch ...")
    oracle = Oracle(pool)
    oracle.reveal(sel.ids)
    fitted = get_planner(planner).fit(pool, sel.ids, oracle, seed)
    if hasattr(fitted, "save"):
        fitted.save(os.path.join(d, "model.ckpt"))
    picked = set(sel.ids)
    unlabeled = [c for c in train.clip_ids if c not in picked]
    if progress:
        stderr(f"first round: predicting {len(unlabeled)} unlabeled clips ...")
    save_outputs(out_path, fitted.predict(train, unlabeled))
    write_manifest(manifest_path, manifest_from_selection(train, sel, [], round=0))
    return manifest_path, out_path


def read_results(path: str) -> pd.DataFrame:
    """A bench ``results.parquet`` (strategy, budget, seed, metric, value), validated."""
    import os

    from curation.viz.charts import check_results

    if not os.path.exists(path):
        raise NotebookArgError(f"{path}: results file not found")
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
