"""Label manifests ``activead.manifest/v1`` (DESIGN.md §2): JSON plus a CSV twin, written atomically.

A manifest records where the pool came from (source and fingerprint), the tool version, the strategy
and every parameter, the seed, the round, the budget, the clip ids already labeled and, per selected
clip, id, scene name, rank, scores, subset, category and average speed (m/s); outputs-based strategies
also record the outputs file and its sha256. :func:`verify_manifest` re-runs the recorded strategy.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from dataclasses import asdict, dataclass, field

import curation
from curation.errors import ManifestError
from curation.io import atomic_write_many, read_npy
from curation.pool.contract import PoolSource
from curation.pool.rules import DEFAULT_TAU_C

SCHEMA = "activead.manifest/v1"
SCORE_KEYS = ("DE", "SC", "AU", "DE_norm", "SC_norm", "AU_norm", "score", "rank")
RECORD_KEYS = ("id", "scene_name", "rank", "scores", "subset", "category", "avg_speed")
CSV_COLUMNS = ("rank", "id", "scene_name", "subset", "category", "avg_speed", *SCORE_KEYS[:-1], "score_rank")


@dataclass(frozen=True)
class Manifest:
    """One selection round. ``selected``: dicts with :data:`RECORD_KEYS` (scores None or a dict of
    :data:`SCORE_KEYS`, a value None where it was not finite); ``outputs``, ``embeddings`` (label-free
    clip embeddings, .npy) and ``review``: {"path", "sha256"} or None, a relative path being relative
    to the manifest's folder; ``previous``: the --labeled manifest this round continues ({"path",
    "sha256"}) or None; ``parts``: for a whole loop's manifest (``strategy`` "loop:<name>"), the
    round manifests it is made of, in order; ``allocation``: Ego-Diversity's table as records, or None; ``step``:
    the strategy's "init" (round 0) or "query" function (docs/DESIGN.md §9); ``cost``: for a budget
    in frames, boxes or cost (docs/DESIGN.md §11), {"unit", "budget", "fill", "model", "total"}, and
    then each selected record has its estimated ``cost``; None (and absent from the JSON) for clips."""

    pool_source: dict
    pool_fingerprint: str
    strategy: str
    params: dict
    selected: list[dict]
    labeled: list[str] = field(default_factory=list)
    seed: int | None = None
    round: int = 0
    budget: int = 0
    pool_tau_c: float = DEFAULT_TAU_C
    outputs: dict | None = None
    allocation: list[dict] | None = None
    review: dict | None = None
    step: str = "query"
    embeddings: dict | None = None
    previous: dict | None = None
    parts: list[dict] | None = None
    cost: dict | None = None
    tool_version: str = curation.__version__
    schema: str = SCHEMA

    @property
    def ids(self) -> list[str]:
        """The selected clip ids, in selection order."""
        return [r["id"] for r in self.selected]

    @property
    def labeled_after(self) -> list[str]:
        """The labeled set once this round's selection is labeled: ``labeled`` then ``ids``."""
        return list(self.labeled) + self.ids

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["cost"] is None:  # budgets in clips keep today's bytes
            del d["cost"]
        return {"schema": d.pop("schema"), "tool_version": d.pop("tool_version"),
                "pool": {"source": d.pop("pool_source"), "fingerprint": d.pop("pool_fingerprint"),
                         "tau_c": d.pop("pool_tau_c")}, **d}


# --------------------------------------------------------------------------- building
def _num(v):
    """JSON-safe number: numpy scalars to Python, NaN/inf to None."""
    if v is None:
        return None
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def file_sha256(path: str) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_record(path: str, base_dir: str | None = None) -> dict:
    """{"path", "sha256"} of a file; the path relative to ``base_dir`` when given (a file kept beside
    the manifest), else absolute."""
    rel = os.path.relpath(path, base_dir) if base_dir is not None else os.path.abspath(path)
    return {"path": rel, "sha256": file_sha256(path)}


def manifest_from_selection(pool, selection, labeled=(), round: int = 0, budget: int | None = None,
                            outputs_path: str | None = None, review_path: str | None = None,
                            step: str = "query", embeddings_path: str | None = None,
                            base_dir: str | None = None, previous_path: str | None = None) -> Manifest:
    """The manifest of a :class:`curation.select.Selection` made on ``pool`` with ``labeled`` excluded
    (and, with ``review_path``, the review it followed: see :mod:`curation.review`). ``base_dir``:
    record the outputs and embeddings paths relative to it (files kept in the manifest's folder)."""
    clips = pool.clips
    selected = []
    for i, cid in enumerate(selection.ids):
        rec = clips.loc[cid]
        scores = None
        if selection.scores is not None and cid in selection.scores.index:
            s = selection.scores.loc[cid]
            scores = {k: _num(s[k]) for k in SCORE_KEYS}
            scores["rank"] = int(scores["rank"])
        selected.append({"id": str(cid), "scene_name": str(rec["scene_name"]), "rank": i + 1,
                         "scores": scores, "subset": str(rec["subset"]), "category": str(rec["category"]),
                         "avg_speed": _num(float(rec["avg_speed"]))})
    outputs = None if outputs_path is None else file_record(outputs_path, base_dir)
    embeddings = None if embeddings_path is None else file_record(embeddings_path, base_dir)
    allocation = None
    if selection.allocation is not None:
        allocation = [{k: _num(v) for k, v in r.items()} for r in selection.allocation.to_dict("records")]
    seed = selection.params.get("seed")
    cost = None
    if getattr(selection, "cost", None) is not None:
        cost = {k: v for k, v in selection.cost.items() if k != "per_clip"}
        for rec, c in zip(selected, selection.cost["per_clip"], strict=True):
            rec["cost"] = c
    return Manifest(pool_source=pool.source.to_dict(), pool_fingerprint=pool.fingerprint,
                    strategy=selection.strategy, params=json.loads(json.dumps(selection.params)),
                    selected=selected, labeled=[str(x) for x in labeled],
                    seed=None if seed is None else int(seed), round=int(round),
                    budget=int(budget if budget is not None else selection.params.get("n", len(selection.ids))),
                    pool_tau_c=float(pool.tau_c), outputs=outputs, allocation=allocation,
                    review=None if review_path is None else
                    {"path": os.path.abspath(review_path), "sha256": file_sha256(review_path)},
                    step=step, embeddings=embeddings,
                    previous=None if previous_path is None else file_record(previous_path),
                    cost=json.loads(json.dumps(cost)) if cost is not None else None)


# --------------------------------------------------------------------------- IO
def csv_path(path: str) -> str:
    """The CSV twin of a manifest path: the same name with a .csv suffix."""
    root, ext = os.path.splitext(path)
    if ext.lower() == ".csv":
        raise ManifestError(f"{path}: a manifest path must not end in .csv (that name is its CSV twin)")
    return root + ".csv"


def manifest_json(manifest: Manifest) -> bytes:
    """The manifest as UTF-8 JSON (indent 1, key order fixed, no NaN), byte-identical for equal manifests."""
    return (json.dumps(manifest.to_dict(), indent=1, ensure_ascii=False, allow_nan=False) + "\n").encode()


FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(v) -> str:
    """One CSV cell: floats by repr, None empty; a text cell that a spreadsheet would read as a
    formula (starting with = + - @, tab or CR) is prefixed with a single quote."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str) and v.startswith(FORMULA_PREFIXES):
        return "'" + v
    return v if isinstance(v, str) else str(v)


def manifest_csv(manifest: Manifest) -> bytes:
    """The CSV twin: one row per selected clip, columns :data:`CSV_COLUMNS` (empty cells for no score;
    text cells escaped by :func:`csv_cell`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    costed = manifest.cost is not None  # a budget in frames, boxes or cost adds its column
    w.writerow((*CSV_COLUMNS, "cost") if costed else CSV_COLUMNS)
    for r in manifest.selected:
        s = r["scores"] or {}
        cells = [r["rank"], r["id"], r["scene_name"], r["subset"], r["category"], r["avg_speed"],
                 *[s.get(k) for k in SCORE_KEYS[:-1]], s.get("rank"), *([r.get("cost")] if costed else [])]
        w.writerow([csv_cell(v) for v in cells])
    return buf.getvalue().encode()


def write_manifest(path: str, manifest: Manifest, also: list[tuple[str, bytes]] = ()) -> None:
    """Write the JSON manifest and its CSV twin atomically: both go to temporary files in the same
    folder first and are renamed only once both are complete (the CSV, then the JSON). ``also``:
    (path, bytes) of files that belong with it (curate's summary), written in the same unit, before
    the JSON."""
    twin = csv_path(path)
    data, table = manifest_json(manifest), manifest_csv(manifest)  # serialise fully before touching disk
    atomic_write_many([(twin, table), *also, (path, data)])


def _need(d, key, types, path, where=""):
    name = f"{where}{key}"
    if not isinstance(d, dict) or key not in d:
        raise ManifestError(f"{path}: field '{name}' is missing")
    v = d[key]
    if not isinstance(v, types) or (isinstance(v, bool) and bool not in _as_tuple(types)):
        tn = "/".join(t.__name__ for t in _as_tuple(types))
        raise ManifestError(f"{path}: field '{name}': expected {tn}, got {json.dumps(v)[:60]}")
    return v


def _as_tuple(t):
    return t if isinstance(t, tuple) else (t,)


def manifest_from_dict(d, path: str = "<manifest>") -> Manifest:
    """Validate a parsed manifest; errors name the file, the field and the value."""
    if not isinstance(d, dict):
        raise ManifestError(f"{path}: expected a JSON object at the top level")
    schema = _need(d, "schema", str, path)
    if schema != SCHEMA:
        raise ManifestError(f"{path}: field 'schema' is '{schema}', expected '{SCHEMA}'")
    tool = _need(d, "tool_version", str, path)
    pool = _need(d, "pool", dict, path)
    src = _need(pool, "source", dict, path, "pool.")
    for k in ("kind", "dataroot", "version"):
        _need(src, k, str, path, "pool.source.")
    fp = _need(pool, "fingerprint", str, path, "pool.")
    tau_c = _need(pool, "tau_c", (int, float), path, "pool.")
    strategy = _need(d, "strategy", str, path)
    if not strategy:
        raise ManifestError(f"{path}: field 'strategy' is empty")
    params = _need(d, "params", dict, path)
    _check_params(params, strategy, path)
    seed = d.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise ManifestError(f"{path}: field 'seed': expected int or null, got {json.dumps(seed)}")
    rnd = _need(d, "round", int, path)
    budget = _need(d, "budget", int, path)
    if rnd < 0 or budget < 0:
        raise ManifestError(f"{path}: fields 'round' and 'budget' must be >= 0, got {rnd}, {budget}")
    labeled = _need(d, "labeled", list, path)
    for i, x in enumerate(labeled):
        if not isinstance(x, str):
            raise ManifestError(f"{path}: field 'labeled[{i}]': expected str, got {json.dumps(x)}")
    selected = _need(d, "selected", list, path)
    seen = set(labeled)
    for i, r in enumerate(selected):
        w = f"selected[{i}]."
        if not isinstance(r, dict):
            raise ManifestError(f"{path}: field 'selected[{i}]': expected an object")
        cid = _need(r, "id", str, path, w)
        if cid in seen:
            raise ManifestError(f"{path}: field '{w}id': '{cid}' is already labeled or selected earlier")
        seen.add(cid)
        for k in ("scene_name", "subset", "category"):
            _need(r, k, str, path, w)
        if _need(r, "rank", int, path, w) != i + 1:
            raise ManifestError(f"{path}: field '{w}rank' is {r['rank']}, expected {i + 1}")
        if r.get("avg_speed") is not None:
            _need(r, "avg_speed", (int, float), path, w)
        sc = r.get("scores")
        if sc is not None:
            if not isinstance(sc, dict):
                raise ManifestError(f"{path}: field '{w}scores': expected an object or null")
            for k in SCORE_KEYS:  # a criterion that was not finite is recorded as null
                if k == "rank" or sc.get(k, 0) is not None:
                    _need(sc, k, int if k == "rank" else (int, float), path, f"{w}scores.")
    outputs = d.get("outputs")
    if outputs is not None:
        _need(outputs, "path", str, path, "outputs.")
        _need(outputs, "sha256", str, path, "outputs.")
    alloc = d.get("allocation")
    if alloc is not None and not isinstance(alloc, list):
        raise ManifestError(f"{path}: field 'allocation': expected a list or null")
    for key in ("review", "embeddings", "previous"):
        rec = d.get(key)
        if rec is not None:
            _need(rec, "path", str, path, f"{key}.")
            _need(rec, "sha256", str, path, f"{key}.")
    parts = d.get("parts")
    if parts is not None:
        if not isinstance(parts, list):
            raise ManifestError(f"{path}: field 'parts': expected a list or null")
        for i, rec in enumerate(parts):
            _need(rec, "path", str, path, f"parts[{i}].")
            _need(rec, "sha256", str, path, f"parts[{i}].")
    cost = d.get("cost")
    if cost is not None:
        _check_cost(cost, selected, path)
    step = d.get("step", "query")
    if step not in ("init", "query"):
        raise ManifestError(f"{path}: field 'step' is {json.dumps(step)[:40]}, expected \"init\" or \"query\"")
    return Manifest(pool_source=src, pool_fingerprint=fp, strategy=strategy, params=params,
                    selected=selected, labeled=labeled, seed=seed, round=rnd, budget=budget,
                    pool_tau_c=float(tau_c), outputs=outputs, allocation=alloc, review=d.get("review"), step=step,
                    embeddings=d.get("embeddings"), previous=d.get("previous"), parts=parts, cost=cost,
                    tool_version=tool,
                    schema=schema)


def _check_cost(cost, selected: list, path: str) -> None:
    """The ``cost`` block of a budget in frames, boxes or cost, and each selected clip's ``cost``."""
    from curation.cost import UNITS

    if not isinstance(cost, dict):
        raise ManifestError(f"{path}: field 'cost': expected an object or null")
    unit = _need(cost, "unit", str, path, "cost.")
    if unit not in UNITS:
        raise ManifestError(f"{path}: field 'cost.unit' is {json.dumps(unit)[:40]}, expected one of {', '.join(UNITS)}")
    _need(cost, "budget", (int, float), path, "cost.")
    _need(cost, "total", (int, float), path, "cost.")
    _need(cost, "fill", str, path, "cost.")
    model = _need(cost, "model", dict, path, "cost.")
    if model.get("csv") is not None:
        _need(model["csv"], "path", str, path, "cost.model.csv.")
        _need(model["csv"], "sha256", str, path, "cost.model.csv.")
    for i, r in enumerate(selected):
        _need(r, "cost", (int, float), path, f"selected[{i}].")


def read_manifest(path: str) -> Manifest:
    """Read and validate a manifest JSON file."""
    from curation.errors import PoolError
    from curation.io import input_file
    from curation.pool.jsontable import load_json

    input_file(path, ManifestError, "manifest file")
    try:  # standard JSON only; malformed, nested too deep or not UTF-8 is one line
        d = load_json(path, "manifest file")
    except PoolError as e:
        raise ManifestError(str(e)) from None
    return manifest_from_dict(d, path)


# --------------------------------------------------------------------------- checks
def check_pool(manifest: Manifest, pool, force: bool = False, path: str = "<manifest>") -> None:
    """Refuse a manifest made on another pool unless ``force``: its fingerprint must be ``pool``'s, or
    that of ``pool``'s split the manifest was made on (a manifest of the train split fits the whole pool)."""
    if manifest.pool_fingerprint == pool.fingerprint or force:
        return
    split = manifest.pool_source.get("split")
    if split and pool.source.split != split and split in set(pool.clips["split"].dropna()):
        if pool.split(split).fingerprint == manifest.pool_fingerprint:
            return
    raise ManifestError(f"{path}: field 'pool.fingerprint' is {manifest.pool_fingerprint[:12]}…, but this "
                        f"pool's is {pool.fingerprint[:12]}… (made on another pool; --force to use it anyway)")


def labeled_from(path: str, pool, force: bool = False) -> list[str]:
    """The labeled set after the round that manifest ``path`` records (its ``labeled`` then its
    selection), checked against ``pool``; with ``force`` ids not in the pool are dropped."""
    m = read_manifest(path)
    check_pool(m, pool, force, path)
    ids = m.labeled_after
    if force:
        known = set(pool.clips.index)
        ids = [i for i in ids if i in known]
    return ids


def _file(rec: dict, base_dir: str | None) -> str:
    """The path of a recorded file; a relative one is relative to the manifest's folder."""
    p = rec["path"]
    return p if os.path.isabs(p) or base_dir is None else os.path.join(base_dir, p)


def _embeddings(rec: dict, base_dir: str | None):
    """A manifest's recorded (n_clips, D) embeddings, read without trusting the file (curation.io.read_npy)."""
    return read_npy(_file(rec, base_dir), ManifestError, "clip embeddings file ((n_clips, D) .npy)", shape=(None, None))


def _check_params(params: dict, strategy: str, path: str) -> None:
    """The recorded parameters read as the recorded strategy's own (types, bounds, choices), and
    ``n`` and ``tau_c`` as numbers, so that a bad value is one ManifestError naming the file here,
    not an error without it in a re-run. An unknown strategy is left to :func:`verify_manifest`."""
    from curation import strategies
    from curation.errors import SelectionError

    n, tau_c = params.get("n"), params.get("tau_c")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
        raise ManifestError(f"{path}: field 'params.n': expected an int >= 0, got {json.dumps(n)[:40]}")
    if tau_c is not None and (isinstance(tau_c, bool) or not isinstance(tau_c, int | float)
                              or not math.isfinite(tau_c) or tau_c < 0):
        raise ManifestError(f"{path}: field 'params.tau_c': expected a number >= 0, got {json.dumps(tau_c)[:40]}")
    try:
        strat = strategies.get(strategy.removeprefix(LOOP_PREFIX))
    except SelectionError:
        return
    try:
        strat.params.from_dict(params)
    except SelectionError as e:
        raise ManifestError(f"{path}: field 'params': {e}") from None


def open_manifest_pool(manifest: Manifest, pool=None):
    """``pool`` (or, when None, the pool the manifest records, opened) at the τc of the manifest's
    selection (its params' ``tau_c``, else the pool's recorded one); a pool at another τc is
    re-thresholded, not changed in place."""
    from curation.pool import open_source

    tau_c = float(manifest.params.get("tau_c", manifest.pool_tau_c))
    if pool is None:
        pool = open_source(PoolSource.from_dict(manifest.pool_source), tau_c=tau_c)
    return pool if pool.tau_c == tau_c else pool.with_tau_c(tau_c)


def rerun(manifest: Manifest, pool=None, base_dir: str | None = None):
    """Re-run the recorded strategy (through the registry, aliases included), step, parameters, seed
    and inputs (outputs, embeddings, review); returns (pool, the new Selection)."""
    from curation import strategies
    from curation.errors import MissingInputError, SelectionError
    from curation.outputs import load_outputs

    try:
        strat = strategies.get(manifest.strategy)
    except SelectionError:
        raise ManifestError(f"field 'strategy': '{manifest.strategy}' cannot be re-run here "
                            f"(known: {', '.join(strategies.names())})") from None
    pool = open_manifest_pool(manifest, pool)
    params = strat.params.from_dict(manifest.params)
    n = manifest.params.get("n", manifest.budget)
    if isinstance(n, bool) or not isinstance(n, int):
        raise ManifestError(f"field 'params.n': expected int, got {json.dumps(n)[:40]}")
    inputs = strategies.Inputs(allow_fewer=bool(manifest.params.get("allow_fewer", False)))
    if manifest.outputs is not None:
        inputs.outputs = load_outputs(_file(manifest.outputs, base_dir))
    if manifest.embeddings is not None:
        emb = _embeddings(manifest.embeddings, base_dir)
        inputs.embeddings = lambda _pool: emb
    if {"outputs", "embedding"} & set(strat.needs) and inputs.outputs is None:
        raise ManifestError(f"strategy {strat.name} needs field 'outputs', which is null")
    if "sensors" in strat.needs and inputs.outputs is None and inputs.embeddings is None:
        raise ManifestError(f"strategy {strat.name} needs sensor inputs, which a manifest does not carry "
                            f"(field 'embeddings' is null)")
    seed = manifest.seed if manifest.seed is not None else 0
    try:
        return pool, _rerun_selection(manifest, strat, pool, params, seed, inputs, n)
    except MissingInputError as e:  # e.g. VAAL's raw sensor rasters, which no manifest carries
        raise ManifestError(f"strategy {strat.name} needs {e.what}, which a manifest does not carry") from None


def _rerun_selection(manifest: Manifest, strat, pool, params, seed: int, inputs, n: int):
    """The re-run itself: within the recorded cost budget, after the recorded review, or of n clips."""
    from curation.errors import SelectionError

    if manifest.cost is not None:  # a budget in frames, boxes or cost: the costs are estimated again
        from curation.cost import Budget, select_within_budget

        try:
            b = Budget.from_record(manifest.cost)
        except SelectionError as e:
            raise ManifestError(f"field 'cost': {e}") from None
        return select_within_budget(strat, manifest.step, pool, b, manifest.labeled, params, seed, inputs)

    def run(exclude, k):
        return strat.select(manifest.step, pool, k, [*manifest.labeled, *exclude], params, seed, inputs)

    if manifest.review is not None:  # the review's approved clips first, its rejected ones excluded
        from curation.review import rerun_reviewed

        return rerun_reviewed(manifest.review, pool, manifest.labeled, manifest.budget, run)
    return run([], n)


def _first_difference(a, b, where: str = "") -> str | None:
    """The path of the first place two JSON trees differ (None if equal); a dict in ``a`` is checked
    only on its own keys (a manifest's recorded fields)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a:
            if k not in b:
                return f"{where}{k}"
            d = _first_difference(a[k], b[k], f"{where}{k}.")
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where.rstrip('.')} (length {len(a)} vs {len(b)})"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_difference(x, y, f"{where.rstrip('.')}[{i}].")
            if d is not None:
                return d
        return None
    numbers = isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool) \
        and not isinstance(b, bool)
    return None if a == b and (type(a) is type(b) or numbers) else where.rstrip(".")


def verify_manifest(manifest: Manifest, pool=None, path: str | None = None) -> tuple[bool, str]:
    """Re-check a manifest: the pool's fingerprint, every recorded file's sha256 (outputs, embeddings,
    review, the previous round's manifest, whose labeled set must be this one's), the CSV twin (when ``path`` is given: it must equal the JSON's rows byte for byte), the
    re-run of the recorded strategy and, against that re-run, every recorded field (ids in order,
    names, subsets, categories, speeds, scores, the labeled set, parameters, budget, allocation).
    Returns (True, message) or (False, what differs)."""
    from curation import strategies
    from curation.errors import SelectionError

    where = path or "<manifest>"
    base_dir = os.path.dirname(os.path.abspath(path)) if path else None
    name = manifest.strategy.removeprefix(LOOP_PREFIX) if manifest.parts is not None else manifest.strategy
    try:
        strategies.get(name)
    except SelectionError:
        return False, (f"strategy '{manifest.strategy}' cannot be re-run by verify "
                       f"(known: {', '.join(strategies.names())})")
    pool = open_manifest_pool(manifest, pool)
    if pool.fingerprint != manifest.pool_fingerprint:
        return False, (f"pool fingerprint differs: manifest {manifest.pool_fingerprint[:12]}…, "
                       f"pool {pool.fingerprint[:12]}…")
    cost_csv = ((manifest.cost or {}).get("model") or {}).get("csv")
    for what, rec in (("outputs", manifest.outputs), ("embeddings", manifest.embeddings),
                      ("review", manifest.review), ("previous", manifest.previous), ("cost.model.csv", cost_csv)):
        if rec is None:
            continue
        f = _file(rec, base_dir)
        if not os.path.isfile(f):
            return False, f"{what} file {f} not found"
        if file_sha256(f) != rec["sha256"]:
            return False, f"{what} file {f} changed (field '{what}.sha256' differs from the manifest's)"
    if path is not None:
        twin = csv_path(path)
        if not os.path.isfile(twin):
            return False, f"CSV twin {twin} not found"
        with open(twin, "rb") as fh:
            have = fh.read()
        if have != manifest_csv(manifest):
            rows_have, rows_want = have.decode("utf-8", "replace").split("\n"), manifest_csv(manifest).decode().split("\n")
            line = next((i for i, (a, b) in enumerate(zip(rows_have, rows_want, strict=False)) if a != b),
                        min(len(rows_have), len(rows_want)))
            return False, f"CSV twin {twin} differs from {where} at line {line + 1}"
    unknown = [c for c in manifest.labeled if c not in pool.clip_slices]
    if unknown:
        return False, f"field 'labeled': {len(unknown)} clip id(s) not in the pool, first {unknown[0]}"
    if manifest.previous is not None:  # the labeled set is the previous round's, clip for clip
        prev = read_manifest(_file(manifest.previous, base_dir))
        known = set(pool.clip_slices)
        if [c for c in prev.labeled_after if c in known] != list(manifest.labeled):
            return False, (f"field 'labeled' differs from the labeled set of the previous round's manifest "
                           f"{manifest.previous['path']}")
    if manifest.parts is not None:
        return _verify_loop(manifest, pool, base_dir)
    try:
        _, sel = rerun(manifest, pool, base_dir)
    except ManifestError as e:  # e.g. a strategy on sensor inputs, which no manifest carries
        return False, f"cannot be re-run: {e}"
    want, got = manifest.ids, sel.ids
    if want != got:
        same = len(set(want) & set(got))
        first = next((i for i, (a, b) in enumerate(zip(want, got, strict=False)) if a != b), min(len(want), len(got)))
        a = want[first] if first < len(want) else "<end>"
        b = got[first] if first < len(got) else "<end>"
        return False, (f"differs: {same} of {len(want)} ids in common; first difference at position {first + 1} "
                       f"(manifest {a}, re-run {b})")
    again = manifest_from_selection(pool, sel, manifest.labeled, round=manifest.round, budget=manifest.budget)
    mine = json.loads(manifest_json(manifest))
    theirs = json.loads(manifest_json(again))
    for k in ("tool_version", "outputs", "review", "embeddings", "previous", "step", "round"):
        mine.pop(k, None)  # files checked above; round and version are not re-derived
    if strategies.get(mine.get("strategy", "")).name == theirs.get("strategy"):
        mine["strategy"] = theirs["strategy"]  # an alias names the same strategy
    diff = _first_difference(mine, theirs)
    if diff is not None:
        return False, f"field '{diff}' differs from the re-run's"
    return True, (f"reproduced: {len(want)} clip ids and every recorded field identical "
                  f"({manifest.strategy}, round {manifest.round})")


LOOP_PREFIX = "loop:"


def _verify_loop(manifest: Manifest, pool, base_dir: str | None) -> tuple[bool, str]:
    """A whole loop's manifest (``curate``): every round manifest in ``parts`` verifies on its own,
    the recorded strategy's init step re-run with the loop's seed rule gives the initial set, and the
    selection is the initial set followed by each round's picks, clip for clip."""
    from curation import strategies
    from curation.loop import fit_seed

    strat = strategies.get(manifest.strategy.removeprefix(LOOP_PREFIX))
    rounds = []
    for i, rec in enumerate(manifest.parts):
        f = _file(rec, base_dir)
        if not os.path.isfile(f) or file_sha256(f) != rec["sha256"]:
            return False, f"field 'parts[{i}]': round manifest {f} missing or changed (sha256 differs)"
        part = read_manifest(f)
        ok, msg = verify_manifest(part, pool, path=f)
        if not ok:
            return False, f"round manifest {f}: {msg}"
        rounds.append((f, part))
    if not rounds:
        return False, "field 'parts' is empty: nothing to re-check"
    first_file, first = rounds[0]
    inputs = strategies.Inputs()
    if first.embeddings is not None:
        emb = _embeddings(first.embeddings, os.path.dirname(first_file))
        inputs.embeddings = lambda _pool: emb
    cfg = manifest.params
    params = strat.make_params(**cfg)
    if cfg.get("budget_unit", "clips") != "clips":  # the initial set under the schedule's cost budget
        import dataclasses

        from curation.loop import LoopConfig, select_cost_round
        names = {f.name for f in dataclasses.fields(LoopConfig)}
        lc = LoopConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items() if k in names})
        init = select_cost_round(strat, pool, lc, params, "init", [], None, fit_seed(lc.seed, 0), inputs)
    else:
        init = strat.select("init", pool, len(first.labeled), [], params, fit_seed(int(cfg.get("seed", 0)), 0),
                            inputs)
    if init.ids != list(first.labeled):
        return False, "the initial set differs from a re-run of the strategy's init step"
    want = list(first.labeled) + [c for _, part in rounds for c in part.ids]
    if manifest.ids != want:
        return False, "field 'selected' is not the initial set followed by each round's picks"
    for i, (rec, cid) in enumerate(zip(manifest.selected, want, strict=True)):
        row = pool.clips.loc[cid]
        for k in ("scene_name", "subset", "category"):
            if rec[k] != str(row[k]):
                return False, f"field 'selected[{i}].{k}' differs from the pool's"
    return True, (f"reproduced: the initial set and {len(rounds)} round manifest(s) verify, and the "
                  f"{len(want)} clip ids follow them ({manifest.strategy})")
