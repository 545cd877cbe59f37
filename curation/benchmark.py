"""The benchmark that rebuilds the paper's tables on a pool: every strategy × budget × seed, the
planner on 100 % of the train split, the γ sweep of Table 4, per-condition/category results
(Table 5) and the overlap of the criteria's selections (Fig. 5).

``results.parquet`` has one row per (strategy, budget, seed, eval_split, evaluation, metric) with
columns ``strategy, budget, seed, eval_split, evaluation, metric, value``; budget is a fraction of
the train split, eval_split the held-out split evaluated (selection never reads it), evaluation the
planning metric's kernel (``geometric`` or ``vad``, curation.metrics) or ``perception`` (detection AP
and motion minADE / minFDE / MR, curation.metrics_perception; the report's appendix). Runs resume:
each loop checkpoints its rounds, rounds shared between strategies are trained once, and rows
already in an earlier ``results.parquet`` are not recomputed.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from curation.errors import ActiveADError
from curation.io import input_file
from curation.loop import PERCEPTION_FILE, LoopConfig, budgets, fit_seed, plans_only, realised_cost, run_loop
from curation.oracle import Oracle
from curation.outputs import load_outputs, save_outputs
from curation.planner import save_fitted
from curation.pool import Pool
from curation.pool.writer import atomic_write_bytes
from curation.strategies import SEED_MAX, STRATEGIES

TABLE2 = ("random", "coreset", "vaal", "activeft", "ego-diversity", "activead", "activead-plus")
PLUS_ABLATIONS = ("plus-no-criteria", "plus-no-bins", "plus-ed-quotas", "plus-sc-au", "plus-typical",
                  "plus-typical-score", "plus-reducible", "plus-reducible-all", "plus-epistemic",
                  "plus-kcenter", "plus-sample", "plus-reducible-kcenter")
TABLE3 = ("ego-diversity", "ed+de", "ed+de+sc", "ra+de+sc+au", "activead", "activead-plus") + PLUS_ABLATIONS
ABLATIONS = ("ed+de", "ed+de+sc", "ra+de+sc+au")
COLUMNS = ["strategy", "budget", "seed", "eval_split", "evaluation", "metric", "value"]
KEYS = COLUMNS[:-1]                 # what identifies a result row: everything but its value
RESULTS_FILE = "results.parquet"    # a benchmark folder's rows
#: metric kernels of every row (curation.metrics.METRICS); the first is the headline
EVALUATIONS = ("vad", "geometric")
#: the evaluation of the detection and motion rows (curation.metrics_perception.perception_summary)
PERCEPTION = "perception"
#: the appendix table's columns: AP is the nuScenes centre-distance AP (mean of 0.5/1/2/4 m)
APPENDIX = ("mAP", "AP_vehicle", "AP_pedestrian", "AP_cyclist", "mATE", "minADE", "minFDE", "MR")
GAMMAS = (0.0, 0.5, 0.8, 1.0)
METRICS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg", "colrot_avg")


#: The distributions whose versions a benchmark call records: a reset machine that installs other
#: versions can train the same round to other numbers (bench/results/2026-12-24/paper-prior).
RECORDED_PACKAGES = ("activead", "torch", "numpy", "pandas", "pyarrow", "scipy", "eclipse-sumo", "libsumo", "sumolib")
#: The variables that pick the CPU kernels torch's float arithmetic runs on: with the same code, pool
#: and seed, the ego-status MLP trains to another val L2 under another MKL code path
#: (bench/results/2026-12-25/numeric-env), so a call records them beside the CPU.
NUMERIC_ENV = ("MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")
CPUINFO = "/proc/cpuinfo"   # where Linux names the CPU (cpu_record)


def tables_digest(pool: Pool) -> str | None:
    """sha256 over the pool's table folder (``dataroot/version``): each file's name and sha256 in
    name order. The JSON tables only (poses, annotations, sample records), not the sensor files
    (about 0.4 of the default pool's 4.2 GB, a second to read). None without such a folder."""
    import hashlib

    from curation.manifest import file_sha256
    src = pool.source
    root = os.path.join(src.dataroot, src.version) if src.dataroot and src.version else None
    if root is None or not os.path.isdir(root):
        return None
    h = hashlib.sha256()
    for name in sorted(os.listdir(root)):
        path = os.path.join(root, name)
        if os.path.isfile(path):
            h.update(f"{name}\0{file_sha256(path)}\n".encode())
    return h.hexdigest()


def cpu_record() -> dict:
    """The CPU and the kernels torch picks on it, in this process: ``model`` (:data:`CPUINFO`'s first
    "model name"; else :func:`platform.processor`, which names an architecture, not a model; None if
    neither says: aarch64 Linux has no such line), ``torch_capability`` (the ISA torch's own kernels
    dispatch to, e.g. "AVX512"), ``mkl`` (whether torch has MKL) and ``env``, the variables of
    :data:`~curation.engine.ray_bench.THREAD_ENV` (the tasks' threads, which change the order of a
    reduction) and :data:`NUMERIC_ENV` as set (None where unset). A field that cannot be read is
    None: this is a record, never a reason for a call to fail."""
    import platform

    import torch

    from curation.engine.ray_bench import THREAD_ENV

    def _read(fn):
        try:
            return fn()
        except Exception:
            return None

    def _model():
        with open(CPUINFO, encoding="utf-8", errors="replace") as f:
            for ln in f:
                if ln.startswith("model name"):
                    return ln.partition(":")[2].strip() or None
        return None
    return {"model": _read(_model) or _read(platform.processor) or None,
            "torch_capability": _read(torch.backends.cpu.get_cpu_capability),
            "mkl": _read(lambda: bool(torch.backends.mkl.is_available())),
            "env": {k: os.environ.get(k) for k in THREAD_ENV + NUMERIC_ENV}}


def environment(pool: Pool) -> dict:
    """What a benchmark call ran on, beside the code: the Python version, the versions of
    :data:`RECORDED_PACKAGES` (None where not installed), the CPU (:func:`cpu_record`), the pool's
    fingerprint (its clips' metadata) and :func:`tables_digest` (its tables' bytes)."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    def _version(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return None
    return {"python": platform.python_version(), "packages": {n: _version(n) for n in RECORDED_PACKAGES},
            "cpu": cpu_record(), "pool_fingerprint": pool.fingerprint, "pool_tables_sha256": tables_digest(pool)}


def call_record(pool: Pool) -> dict:
    """One call's ``{"started": UTC ISO time to the second, "environment": :func:`environment`}``, what
    ``activead bench`` and ``bench/planner.py`` append to their results' "calls"."""
    import datetime
    return {"started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "environment": environment(pool)}


@dataclass(frozen=True)
class Preset:
    budgets: tuple[float, ...]
    seeds: tuple[int, ...]
    planner: str = "lidar-bev"
    planner_params: dict = field(default_factory=dict)
    max_train: int | None = None   # subsample the train split (clips, seeded) for a quick run
    max_val: int | None = None
    strategies: tuple[str, ...] = TABLE2 + ABLATIONS  # the paper's Tables 2 and 3 and activead-plus
    gammas: tuple[float, ...] = GAMMAS
    short_budgets: tuple[float, ...] | None = None  # the ablations' budgets (None: all of ``budgets``)
    eval_splits: tuple[str, ...] = ("val", "test")  # the first is the loop's primary eval split
    cost: dict = field(default_factory=dict)  # LoopConfig's budget-unit fields (docs/DESIGN.md §11); {} = clips

    def budgets_of(self, strategy: str) -> tuple[float, ...]:
        """The budgets a strategy runs at: Table 3's ablations stop at ``short_budgets``."""
        if self.short_budgets is not None and strategy in ABLATIONS:
            return tuple(b for b in self.budgets if b in self.short_budgets)
        return self.budgets


#: The planner of the benchmark of record (the ``paper`` and ``full`` presets), chosen on val: at the
#: rounds' 10-30 % its val L2 is 0.89-0.95x lidar-bev's and its val collision 0.62-0.75x (random's
#: rows of bench/results/2026-12-22/paper and 2026-12-24/paper-prior), because its ego branch is
#: fitted to convergence at every budget (docs/DESIGN.md §5). ``quick`` keeps the Preset default,
#: lidar-bev, a smoke run of the machinery, which the ego branch's fit would only make slower.
RECORD_PLANNER = "lidar-bev-prior"

PRESETS = {
    "quick": Preset(budgets=(0.1, 0.2, 0.3), seeds=(0,), planner_params={"epochs": 2}, max_train=120, max_val=30),
    "full": Preset(budgets=(0.1, 0.2, 0.3, 0.4, 0.5), seeds=(0, 1, 2), planner=RECORD_PLANNER,
                   planner_params={"epochs": 12}, short_budgets=(0.1, 0.2, 0.3)),
    # Table 2's strategies, activead-plus and every ablation at 10-30 %, no γ sweep
    "paper": Preset(budgets=(0.1, 0.2, 0.3), seeds=(0, 1, 2), planner=RECORD_PLANNER, planner_params={"epochs": 12},
                    strategies=TABLE2 + ABLATIONS + PLUS_ABLATIONS, gammas=()),
}


def read_results(folders) -> pd.DataFrame:
    """The RESULTS_FILE rows of benchmark folders, concatenated in order (duplicates kept); a folder
    without the file is a one-line ActiveADError naming the path."""
    parts = []
    for d in folders:
        path = os.path.join(d, RESULTS_FILE)
        input_file(path, ActiveADError, "file")
        try:
            parts.append(pd.read_parquet(path))
        except Exception as e:  # Arrow's errors for a corrupt or foreign file: one line naming it
            raise ActiveADError(f"{path}: not a readable parquet file ({type(e).__name__}: "
                                f"{str(e).splitlines()[0] if str(e) else ''})") from None
    return pd.concat(parts, ignore_index=True)


ROW_COLUMNS = {"strategy": "strategy", "split": "eval_split"}  # what require_rows checks -> its column


def require_rows(results: pd.DataFrame, where: str, nonempty: bool = False, **names) -> None:
    """Every name asked for has rows in ``results``: ``names`` maps a kind of :data:`ROW_COLUMNS`
    (strategy, split) to the names; one without rows (or, with ``nonempty``, no name given) is a
    one-line ActiveADError naming ``where`` and what the column holds."""
    for kind, wanted in names.items():
        column = ROW_COLUMNS[kind]
        have = set(results[column].dropna()) if column in results else set()
        absent = [n for n in wanted if n not in have]
        if absent or (nonempty and not wanted):
            raise ActiveADError(f"{where}: no rows of {kind} {absent[0] if absent else '(none given)'!r} "
                                f"(have: {', '.join(sorted(have))})")


def parse_fractions(text: str, what: str = "--budgets") -> tuple[float, ...]:
    """'0.1,0.2,0.3' -> (0.1, 0.2, 0.3): increasing fractions in (0, 1], else one-line error."""
    try:
        vals = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ActiveADError(f"{what} must be comma-separated fractions in (0, 1], got '{text}'") from None
    if not vals or any(not (0 < v <= 1) for v in vals) or any(b <= a for a, b in zip(vals, vals[1:])):
        raise ActiveADError(f"{what} must be increasing fractions in (0, 1], got '{text}'")
    return vals


def parse_seeds(text: str) -> tuple[int, ...]:
    """'0,1,2' -> (0, 1, 2): distinct integers in [0, SEED_MAX], else one-line error (a repeated seed
    would write the same rows twice)."""
    try:
        vals = tuple(int(x.strip()) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ActiveADError(f"--seeds must be comma-separated integers in [0, {SEED_MAX}], "
                            f"got '{text}'") from None
    if not vals or any(not 0 <= v <= SEED_MAX for v in vals) or len(set(vals)) != len(vals):
        raise ActiveADError(f"--seeds must be distinct integers in [0, {SEED_MAX}], got '{text}'")
    return vals


def parse_gammas(text: str) -> tuple[float, ...]:
    """'0,0.5,1' -> (0.0, 0.5, 1.0): Table 4's γ values, distinct, finite and >= 0; 'none' -> ()."""
    if str(text).strip().lower() == "none":
        return ()
    try:
        vals = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ActiveADError(f"--gammas must be comma-separated numbers >= 0 (or 'none'), got '{text}'") from None
    vals = tuple(v + 0.0 for v in vals)  # -0 is 0
    bad = [v for v in vals if not np.isfinite(v) or v < 0]
    if not vals or bad or len({_gamma_name(v) for v in vals}) != len(vals):  # distinct run names
        raise ActiveADError(f"--gammas must be distinct finite numbers >= 0 (or 'none'), got '{text}'")
    return vals


def parse_strategies(text: str) -> tuple[str, ...]:
    """'random,activead' -> names checked against the loop's strategies, else one-line error."""
    names = tuple(x.strip() for x in str(text).split(",") if x.strip())
    bad = [n for n in names if n not in STRATEGIES]
    if not names or bad:
        raise ActiveADError(f"--strategies: unknown strategy '{bad[0] if bad else text}' "
                            f"(one of {', '.join(STRATEGIES)})")
    return names


def parse_eval_splits(text: str, pool: Pool) -> tuple[str, ...]:
    """'val,test' -> split names present in ``pool`` (never 'train'), else one-line error."""
    names = tuple(x.strip() for x in str(text).split(",") if x.strip())
    have = sorted(set(pool.clips.split.dropna()) - {"train"})
    bad = [n for n in names if n not in have]
    if not names or bad or len(set(names)) != len(names):
        raise ActiveADError(f"--eval-split: unknown or repeated split '{bad[0] if bad else text}' "
                            f"(the pool's held-out splits: {', '.join(have) or 'none'})")
    return names


def metric_rows(metrics: dict, strategy: str, budget: float, seed: int, eval_split: str = "val",
                evaluation: str | None = None) -> list[dict]:
    """Flatten an evaluate() dict into results rows (L2 in m, collision in %); with ``evaluation``
    :data:`PERCEPTION`, a perception_metrics() dict into its appendix rows (perception_summary)."""
    rows = []
    kind = evaluation or metrics.get("metric", "geometric")

    def put(name, v):
        rows.append({"strategy": strategy, "budget": float(budget), "seed": int(seed), "eval_split": eval_split,
                     "evaluation": kind, "metric": name, "value": float("nan") if v is None else float(v)})

    if kind == PERCEPTION:
        from curation.metrics_perception import perception_summary
        for name, v in perception_summary(metrics).items():
            put(name, v)
        return rows

    def block(m, suffix=""):
        for h in ("1s", "2s", "3s", "avg"):
            put(f"L2_{h}{suffix}", m["L2"][h])
            put(f"col_{h}{suffix}", m["collision"][h])
        if "collision_rotated" in m:
            put(f"colrot_avg{suffix}", m["collision_rotated"]["avg"])
        put(f"frames{suffix}", m.get("frames"))

    block(metrics)
    for group in ("by_condition", "by_category"):
        for k, m in (metrics.get(group) or {}).items():
            if m and m.get("L2"):
                block(m, f"@{k}")
    return rows


def sample_pool(pool: Pool, max_train: int | None, max_val: int | None, seed: int = 0,
                eval_splits=("val",)) -> Pool:
    """A seeded subsample of the train split and the eval splits (each held-out split capped at
    ``max_val``; the quick preset)."""
    keep = []
    rng = np.random.default_rng(seed)
    for split, cap in (("train", max_train), *((s, max_val) for s in eval_splits)):
        ids = list(pool.clips.index[pool.clips.split == split])
        if cap is not None and len(ids) > cap:
            ids = sorted(rng.choice(ids, size=cap, replace=False).tolist(), key=ids.index)
        keep += ids
    return pool.subset(keep)


def check_run_options(jobs: int, engine: str, ray_address: str | None) -> tuple[int, str]:
    """``--jobs`` and ``--engine`` checked (one line each, before a pool is opened); returns (jobs,
    engine), where ``ray_address`` implies ray."""
    if jobs < 1:
        raise ActiveADError(f"--jobs must be >= 1, got {jobs}")
    eng = "ray" if ray_address else engine
    if eng not in ("local", "ray"):
        raise ActiveADError(f"--engine must be local or ray, got '{engine}'")
    return int(jobs), eng


class Benchmark:
    """Runs a preset's tasks (one loop per strategy and seed, the 100 % planner, the γ sweep).

    ``jobs`` > 1 runs tasks in that many spawned processes (one torch thread each); ``engine="ray"``
    runs them as Ray tasks (curation.engine.ray_bench: on the cluster at ``ray_address``, else on a
    local instance with ``jobs`` CPUs); the ``planner_factory`` and ``sensor_inputs`` must then
    pickle (a module-level function or a functools.partial, a bound method of a planner). The
    results do not depend on ``jobs`` or ``engine``."""

    def __init__(self, pool: Pool, out_dir: str, preset: Preset, planner_factory, sensor_inputs=None,
                 progress: bool = True, log=print, jobs: int = 1, engine: str = "local",
                 ray_address: str | None = None):
        self.jobs, self.engine = check_run_options(jobs, engine, ray_address)
        self.ray_address = ray_address
        self.pool = sample_pool(pool, preset.max_train, preset.max_val, eval_splits=preset.eval_splits)
        self.out, self.preset, self.make_planner = os.path.abspath(out_dir), preset, planner_factory
        self.sensor_inputs, self.progress, self.log = sensor_inputs, progress, log
        self.cache = os.path.join(self.out, "cache")
        self.results_path = os.path.join(self.out, RESULTS_FILE)
        self.extra_path = os.path.join(self.out, "extra.json")
        os.makedirs(self.out, exist_ok=True)
        self.rows = pd.read_parquet(self.results_path) if os.path.exists(self.results_path) else \
            pd.DataFrame(columns=COLUMNS)
        for col, default in (("eval_split", "val"), ("evaluation", "geometric")):  # older results files
            if col not in self.rows:
                self.rows[col] = default
        self.extra = json.load(open(self.extra_path)) if os.path.exists(self.extra_path) else {}

    def _have(self, strategy, seed, budget=None) -> bool:
        """Rows for every eval split of the preset exist for (strategy, seed[, budget])."""
        r = self.rows
        m = (r.strategy == strategy) & (r.seed == seed)
        if budget is not None:
            m &= np.isclose(r.budget.astype(float), budget)
        return all(bool((m & (r.eval_split == s)).any()) for s in self.preset.eval_splits)

    def _add(self, rows: list[dict]) -> None:
        self.rows = pd.concat([self.rows, pd.DataFrame(rows)], ignore_index=True)
        self._save()

    def _save(self) -> None:
        import io
        df = self.rows.copy()
        df["budget"] = df["budget"].astype(float)
        df["seed"] = df["seed"].astype(np.int64)
        df["value"] = df["value"].astype(float)
        df = df[COLUMNS].sort_values(KEYS, kind="stable").reset_index(drop=True)
        buf = io.BytesIO()
        df.to_parquet(buf, index=False)
        atomic_write_bytes(self.results_path, buf.getvalue())
        atomic_write_bytes(self.extra_path, json.dumps(self.extra, indent=1, sort_keys=True).encode())

    def cfg(self, strategy: str, seed: int, schedule=None, gamma: float = 0.5) -> LoopConfig:
        ev = self.preset.eval_splits
        return LoopConfig(strategy, schedule=tuple(schedule or self.preset.budgets_of(strategy)), seed=seed,
                          gamma=gamma, planner=self.preset.planner, planner_params=dict(self.preset.planner_params),
                          eval_split=ev[0], extra_eval_splits=tuple(ev[1:]), **self.preset.cost)

    # ------------------------------------------------------------------ tasks
    def tasks(self) -> list[tuple[int, str, object]]:
        """What is still missing, in order: (seed, "loop", strategy), (seed, "full", None), (seed, "gamma", γ)."""
        out = []
        for seed in self.preset.seeds:
            for s in self.preset.strategies:
                if not all(self._have(s, seed, b) for b in self.preset.budgets_of(s)):
                    out.append((seed, "loop", s))
            if not self._have("full", seed, 1.0):
                out.append((seed, "full", None))
            for g in self.preset.gammas:
                if not self._have(_gamma_name(g), seed, self.preset.budgets[0]):
                    out.append((seed, "gamma", g))
        return out

    def execute(self, task) -> tuple[list[dict], dict]:
        """Run one task here; returns its result rows and its additions to ``extra``."""
        seed, kind, arg = task
        if kind == "loop":
            return self._loop(arg, seed)
        if kind == "full":
            return self._full(seed), {}
        if kind == "gamma":
            return self._gamma(arg, seed), {}
        raise ValueError(f"unknown benchmark task {task!r}")

    def run(self) -> pd.DataFrame:
        self._start_clock()
        try:
            for seed in self.preset.seeds:
                self._allocations(seed)
            todo = self.tasks()
            if self.engine == "ray" and todo:  # Ray tasks (curation.engine.ray_bench); a local instance has --jobs CPUs
                from curation.engine.ray_bench import run_on_ray
                run_on_ray(self, todo, self.ray_address)
            elif self.jobs == 1 or len(todo) <= 1:
                for task in todo:
                    self.log(f"[bench] start {_task_name(task)}")
                    self._finish(task, *self._timed(task))
            else:
                self._run_parallel(todo)
            self.fill_evaluations()
        except BaseException:  # a failed or stopped call keeps its wall time up to here, if it can be written
            self._tick()
            try:
                self._save()
            except Exception:
                pass
            raise
        self._tick()
        self._save()
        return self.rows

    def _start_clock(self) -> None:
        """Opens this call's entry in ``extra["calls"]`` ({"started": UTC ISO time, "wall_s",
        "environment": :func:`environment`}); ``_tick`` brings it and the total ``extra["wall_s"]`` up
        to date at every finished task and when the call ends, also by an error or Ctrl-C (SIGKILL
        leaves the time up to the last finished task)."""
        self._call = {**call_record(self.pool), "wall_s": 0.0}
        self._clock = (time.perf_counter(), float(self.extra.get("wall_s", 0.0)))
        self.extra.setdefault("calls", []).append(self._call)

    def _tick(self) -> None:
        if getattr(self, "_clock", None) is None:
            return
        t0, before = self._clock
        self._call["wall_s"] = round(time.perf_counter() - t0, 1)
        self.extra["wall_s"] = round(before + self._call["wall_s"], 1)

    def _timed(self, task):
        """execute() with its wall time: (rows, extra, seconds)."""
        t = time.perf_counter()
        rows, extra = self.execute(task)
        return rows, extra, time.perf_counter() - t

    def _finish(self, task, rows, extra, seconds) -> None:
        for key, val in extra.items():
            self.extra.setdefault(key, {}).update(val)
        name = _task_name(task)
        self.extra.setdefault("task_s", {})[name] = round(seconds, 1)
        self.log(f"[bench] done  {name} in {seconds:.0f} s")
        self._tick()
        self._add(rows)

    def _run_parallel(self, todo) -> None:
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        state = (self.pool, self.out, self.preset, self.make_planner, self.sensor_inputs)
        with ProcessPoolExecutor(self.jobs, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(state,)) as ex:
            pending = {}
            queue = list(todo)
            while queue or pending:
                while queue and len(pending) < self.jobs:
                    task = queue.pop(0)
                    self.log(f"[bench] start {_task_name(task)}")
                    pending[ex.submit(_worker_task, task)] = task
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    self._finish(task, *fut.result())  # a failed task raises here; finished rows are saved

    def _loop(self, s: str, seed: int) -> tuple[list[dict], dict]:
        res = run_loop(self.pool, self.make_planner(), self.cfg(s, seed),
                       os.path.join(self.out, "runs", s, f"seed{seed}"), resume=True,
                       cache_dir=self.cache, sensor_inputs=self.sensor_inputs, progress=self.progress)
        rows, extra = [], {}
        for b, r in zip(self.preset.budgets_of(s), res):
            for split, m in r.eval_metrics.items():
                rows += metric_rows(m, s, b, seed, split)
            if s == "activead" and r.scores is not None and r.round == 0:
                extra["overlap"] = {str(seed): overlap(r.scores, len(r.next_ids))}
            if r.realised:  # what each round's labeled set cost: clips, key frames, boxes (the Oracle's)
                extra.setdefault("realised", {}).setdefault(f"{s}/seed{seed}", {})[f"{b:g}"] = r.realised
        return rows, extra

    def _full(self, seed: int) -> list[dict]:
        from curation.metrics import evaluate
        train = self.pool.split("train")
        oracle = Oracle(self.pool, free_splits=self.preset.eval_splits)
        ids = train.clip_ids
        oracle.reveal(ids)
        fitted = self.make_planner().fit(train, ids, oracle, seed=fit_seed(seed, 99))
        rows = []
        pdir = self._full_dir(seed)
        os.makedirs(pdir, exist_ok=True)
        save_fitted(fitted, os.path.join(pdir, "planner.ckpt"))  # the appendix's metrics can be recomputed from it
        for name in self.preset.eval_splits:
            ev = self.pool.split(name)
            o = fitted.predict(ev, ev.clip_ids)
            labels = oracle.labels(ev.clip_ids)
            plans = plans_only(o)
            save_outputs(os.path.join(pdir, f"plans_{name}.npz"), plans)
            for kind in EVALUATIONS:
                m = evaluate(ev, plans, labels, metric=kind)
                rows += metric_rows(m, "full", 1.0, seed, name, kind)
            rows += metric_rows(_store_perception(pdir, name, o, labels), "full", 1.0, seed, name, PERCEPTION)
        return rows

    def _full_dir(self, seed: int) -> str:
        return os.path.join(self.cache, "full", f"seed{seed}")

    # ------------------------------------------------------------------ every metric kernel
    def _plans(self):
        """(strategy, budget, seed, split, plans path) of every finished round and 100 % run on disk."""
        from curation.loop import ActiveLearningLoop
        out = []
        for s in sorted(os.listdir(os.path.join(self.out, "runs"))) if os.path.isdir(os.path.join(self.out, "runs")) else []:
            for sd in sorted(os.listdir(os.path.join(self.out, "runs", s))):
                run = os.path.join(self.out, "runs", s, sd)
                try:
                    with open(os.path.join(run, "run.json")) as f:
                        cfg = json.load(f)["config"]
                    loop = ActiveLearningLoop(self.pool, None, LoopConfig(**{**cfg, "schedule": tuple(cfg["schedule"]),
                                              "extra_eval_splits": tuple(cfg.get("extra_eval_splits", ()))}), run)
                except (OSError, KeyError, TypeError, ValueError, ActiveADError):
                    continue
                for k, b in enumerate(cfg["schedule"]):
                    st = os.path.join(run, "rounds", f"{k:02d}", "state.json")
                    if not os.path.exists(st):
                        break
                    with open(st) as f:
                        labeled = [r["id"] for r in json.load(f)["labeled"]]
                    cdir = os.path.join(self.cache, loop.cache_key(k, labeled))
                    for split in self.preset.eval_splits:
                        out.append((s, float(b), int(cfg["seed"]), split, os.path.join(cdir, f"plans_{split}.npz")))
        for seed in self.preset.seeds:
            for split in self.preset.eval_splits:
                out.append(("full", 1.0, int(seed), split, os.path.join(self._full_dir(seed), f"plans_{split}.npz")))
        return out

    def fill_realised(self) -> int:
        """``extra["realised"]`` for the runs that lack it (benchmarks of versions before the loop
        recorded it): each round's labeled set from its ``state.json``, costed by
        :func:`curation.loop.realised_cost`, as the loop records it.
        No training. Returns the number of (run, budget) cells added."""
        from curation.pool.jsontable import load_json
        train = self.pool.split("train")
        oracle = Oracle(self.pool, free_splits=("train",))    # counting, not revealing: nothing is paid
        have = self.extra.setdefault("realised", {})
        added = 0
        for s in self.preset.strategies:
            for seed in self.preset.seeds:
                rdir = os.path.join(self.out, "runs", s, f"seed{seed}", "rounds")
                for r, b in enumerate(self.preset.budgets_of(s)):
                    path = os.path.join(rdir, f"{r:02d}", "state.json")
                    if f"{b:g}" in have.get(f"{s}/seed{seed}", {}) or not os.path.exists(path):
                        continue
                    state = load_json(path, "round state")
                    entries = state.get("labeled") if isinstance(state, dict) else None
                    if not isinstance(entries, list):
                        raise ActiveADError(f"{path}: field 'labeled' is not a list")
                    labeled = [e.get("id") if isinstance(e, dict) else e for e in entries]
                    unknown = [c for c in labeled if not isinstance(c, str) or c not in train.clip_slices]
                    if unknown:
                        raise ActiveADError(f"{path}: field 'labeled' names clip {unknown[0]!r}, not a train clip of this pool")
                    have.setdefault(f"{s}/seed{seed}", {})[f"{b:g}"] = realised_cost(train, oracle, labeled)
                    added += 1
        if not have:
            self.extra.pop("realised")
        if added:
            self._save()
        return added

    def fill_evaluations(self) -> int:
        """Rows of every kernel in :data:`EVALUATIONS` and of :data:`PERCEPTION` that are missing,
        computed from what each round keeps (no training): the saved plans, and the round's
        ``perception_<split>.json``, or where a round has none (rounds of older versions), its
        eval split re-predicted from its ``planner.ckpt`` (the metrics are then stored beside it).
        Returns the number of (run, split, evaluation) cells added."""
        from curation.metrics import evaluate
        r = self.rows
        have = set(zip(r.strategy, r.budget.astype(float).round(6), r.seed.astype(int), r.eval_split, r.evaluation,
                       strict=True))
        oracle = Oracle(self.pool, free_splits=self.preset.eval_splits)
        added, rows, held, perception = 0, [], {}, {}
        # split by split: the split's labels are read once, and VAD's agent rasters are kept between plans
        cells = sorted(self._plans(), key=lambda x: self.preset.eval_splits.index(x[3]))
        todo_p = [c for c in cells if (c[0], round(c[1], 6), c[2], c[3], PERCEPTION) not in have]
        repredict = {(os.path.dirname(c[4]), c[3]) for c in todo_p if _needs_prediction(os.path.dirname(c[4]), c[3])}
        for s, b, seed, split, path in cells:
            todo = [k for k in EVALUATIONS if (s, round(b, 6), seed, split, k) not in have]
            cdir = os.path.dirname(path)
            want_p = (s, round(b, 6), seed, split, PERCEPTION) not in have
            if not (todo and os.path.exists(path)) and not (want_p and _has_perception(cdir, split)):
                continue
            if split not in held:
                ev = self.pool.split(split)
                held.clear()
                held[split] = (ev, oracle.labels(ev.clip_ids))
            ev, labels = held[split]
            if todo and os.path.exists(path):
                plans = load_outputs(path)
                for kind in todo:
                    m = evaluate(ev, plans, labels, metric=kind)
                    rows += metric_rows(m, s, b, seed, split, kind)
                    added += 1
            if want_p and _has_perception(cdir, split):
                if (cdir, split) not in perception:
                    if (cdir, split) in repredict:
                        done_p = sum(k in repredict for k in perception) + 1
                        self.log(f"[bench] perception: re-predicting {split} from {os.path.relpath(cdir, self.out)}"
                                 f"/planner.ckpt ({done_p} of {len(repredict)})")
                    perception[(cdir, split)] = self._perception(cdir, split, ev, labels)
                rows += metric_rows(perception[(cdir, split)], s, b, seed, split, PERCEPTION)
                added += 1
        if rows:
            self._add(rows)
        return added

    def _perception(self, cdir: str, split: str, ev: Pool, labels) -> dict:
        """The round's perception_metrics() on ``split``: stored, else re-predicted from its checkpoint."""
        from curation.metrics_perception import read_perception
        path = os.path.join(cdir, PERCEPTION_FILE.format(split=split))
        if os.path.exists(path):
            return read_perception(path)
        fitted = self.make_planner().load(os.path.join(cdir, "planner.ckpt"))
        return _store_perception(cdir, split, fitted.predict(ev, ev.clip_ids), labels)

    def _allocations(self, seed: int) -> None:
        """Table 4's allocation counts per γ (cheap: no training)."""
        from curation import select as S
        train = self.pool.split("train")
        n0 = budgets(len(train), (self.preset.budgets[0],))[0]
        for g in self.preset.gammas:
            alloc = S.ego_diversity(train, n0, gamma=g, seed=seed).allocation
            self.extra.setdefault("allocation", {})[_gamma_name(g)] = \
                alloc.groupby("subset")["picked"].sum().to_dict()

    def _gamma(self, g: float, seed: int) -> list[dict]:
        b0 = self.preset.budgets[0]
        name = _gamma_name(g)
        res = run_loop(self.pool, self.make_planner(), self.cfg("ego-diversity", seed, (b0,), gamma=g),
                       os.path.join(self.out, "runs", name, f"seed{seed}"), resume=True,
                       cache_dir=self.cache, progress=self.progress)
        return [row for split, m in res[0].eval_metrics.items() for row in metric_rows(m, name, b0, seed, split)]


def _gamma_name(g: float) -> str:
    return f"ed-gamma{g:g}"


def _task_name(task) -> str:
    """'seed0/loop/random', 'seed0/full', 'seed0/gamma/0.8' (the keys of extra.json's task_s)."""
    seed, kind, arg = task
    return f"seed{seed}/{kind}" + ("" if arg is None else f"/{arg}")


def _has_perception(cdir: str, split: str) -> bool:
    """A round folder that keeps the perception metrics of ``split`` or the checkpoint to recompute them."""
    return os.path.exists(os.path.join(cdir, PERCEPTION_FILE.format(split=split))) or \
        os.path.exists(os.path.join(cdir, "planner.ckpt"))


def _needs_prediction(cdir: str, split: str) -> bool:
    """A round folder whose perception metrics of ``split`` must be re-predicted from its checkpoint."""
    return not os.path.exists(os.path.join(cdir, PERCEPTION_FILE.format(split=split))) and \
        os.path.exists(os.path.join(cdir, "planner.ckpt"))


def _store_perception(cdir: str, split: str, outputs, labels) -> dict:
    """perception_metrics() of ``outputs`` against ``labels``, written to the round's PERCEPTION_FILE."""
    from curation.io import atomic_write_json, json_safe
    from curation.metrics_perception import perception_metrics
    res = json_safe(perception_metrics(outputs, labels))
    atomic_write_json(os.path.join(cdir, PERCEPTION_FILE.format(split=split)), res)
    return res


_WORKER: Benchmark | None = None


def _init_worker(state) -> None:
    global _WORKER
    pool, out, preset, factory, sensor_inputs = state
    b = Benchmark.__new__(Benchmark)  # no results file read: the parent owns results.parquet
    b.pool, b.out, b.preset, b.make_planner, b.sensor_inputs = pool, out, preset, factory, sensor_inputs
    b.cache, b.progress, b.log, b.jobs = os.path.join(out, "cache"), False, print, 1
    _WORKER = b


def _worker_task(task):
    return _WORKER._timed(task)


def overlap(scores: pd.DataFrame, n: int) -> dict:
    """Pairwise overlap (fraction of n) of the top-n clips by DE, SC, AU and the mixture (Fig. 5)."""
    n = max(int(n), 1)
    tops = {}
    for k, col in (("DE", "DE_norm"), ("SC", "SC_norm"), ("AU", "AU_norm"), ("mixture", "score")):
        s = scores.reset_index().sort_values([col, "clip_id"], ascending=[False, True], kind="stable")
        tops[k] = set(s["clip_id"].iloc[:n])
    return {a: {b: len(tops[a] & tops[b]) / n for b in tops} for a in tops}


# ---------------------------------------------------------------------------- the report
def _fmt(mean, std):
    if mean is None or not math.isfinite(mean):
        return "—"
    return f"{mean:.3f} ± {std:.3f}" if std is not None and math.isfinite(std) and std > 0 else f"{mean:.3f}"


def rows_at(df: pd.DataFrame, by: list[str]):
    """A lookup ``rows(budget, *key) -> positions``: the rows (ascending int64 positions, as a boolean
    mask gives them) whose ``by`` columns equal ``key`` and whose budget is np.isclose to ``budget``.
    One grouping of the frame, instead of a mask over every row per query."""
    budgets = df.budget.astype(float).to_numpy()
    at = pd.Series(np.arange(len(df))).groupby([*(df[c].to_numpy(dtype=object) for c in by), budgets],
                                               sort=False).indices
    known = np.unique(budgets[np.isfinite(budgets)])

    def rows(budget: float, *key) -> np.ndarray:
        parts = [at[k] for k in ((*key, u) for u in known[np.isclose(known, budget)]) if k in at]
        return np.sort(np.concatenate(parts)).astype(np.int64) if parts else np.empty(0, np.int64)
    return rows


def _table(df: pd.DataFrame, strategies, metrics, budget_list) -> str:
    """Markdown: a row per strategy × budget that has rows, a cell per metric: mean ± population std
    over its rows (seeds)."""
    head = "| strategy | budget | " + " | ".join(metrics) + " |"
    lines = [head, "|" + "---|" * (2 + len(metrics))]
    values = df.value.astype(float).to_numpy()
    of_strategy, of_metric = rows_at(df, ["strategy"]), rows_at(df, ["strategy", "metric"])
    for s in strategies:
        for b in budget_list:
            if not len(of_strategy(b, s)):
                continue
            cells = []
            for m in metrics:
                v = pd.Series(values[of_metric(b, s, m)])
                cells.append(_fmt(v.mean() if len(v) else None, v.std(ddof=0) if len(v) > 1 else None))
            lines.append(f"| {s} | {b:.0%} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tables(results: pd.DataFrame, extra: dict, preset_budgets) -> dict[str, str]:
    """The report's tables as markdown strings, keyed by name."""
    out = {}
    main = ["L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg"]
    present = set(results.strategy.unique())  # a set built once (an arrow column iterates slowly)
    t2 = [s for s in TABLE2 if s in present]
    out["Table 2: strategies × budget (L2 m, collision %)"] = _table(results, t2, main, preset_budgets) + \
        "\n" + _table(results, ["full"], main, [1.0]).split("\n", 2)[-1]
    t3 = [s for s in TABLE3 if s in present]
    out["Table 3: ablations"] = _table(results, t3, ["L2_avg", "col_avg"], preset_budgets)
    gam = [s for s in sorted(present) if s.startswith("ed-gamma")]
    lines = ["| γ | DS | DR | NS | NR | L2_avg | col_avg |", "|---|---|---|---|---|---|---|"]
    for s in gam:
        a = extra.get("allocation", {}).get(s, {})
        sub = results[results.strategy == s]
        l2 = sub[sub.metric == "L2_avg"].value.astype(float)
        col = sub[sub.metric == "col_avg"].value.astype(float)
        lines.append(f"| {s.removeprefix('ed-gamma')} | " + " | ".join(str(int(a.get(k, 0))) for k in ("DS", "DR", "NS", "NR"))
                     + f" | {_fmt(l2.mean(), l2.std(ddof=0))} | {_fmt(col.mean(), col.std(ddof=0))} |")
    out[f"Table 4: γ at {preset_budgets[0]:.0%} (allocation per subset, metrics)"] = "\n".join(lines)
    b30 = 0.3 if any(np.isclose(preset_budgets, 0.3)) else preset_budgets[-1]
    groups = ["day", "night", "sunny", "rainy", "S", "L", "R", "O"]
    ms = [f"L2_avg@{g}" for g in groups] + [f"col_avg@{g}" for g in groups]
    out[f"Table 5: per condition and category at {b30:.0%}"] = _table(results, t2, ms, [b30])
    ov = extra.get("overlap", {})
    if ov:
        first = ov[sorted(ov)[0]]
        keys = list(first)
        lines = ["| | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
        for a in keys:
            lines.append(f"| {a} | " + " | ".join(f"{np.mean([ov[s][a][b] for s in ov]):.2f}" for b in keys) + " |")
        out["Fig. 5: overlap of the DE / SC / AU / mixture top-n (round 1, mean over seeds)"] = "\n".join(lines)
    if extra.get("realised"):
        out["Metric vs realised boxes labeled (the Oracle's count on the labeled key frames, mean over seeds)"] = \
            realised_table(results, extra["realised"])
    return out


def realised_points(results: pd.DataFrame, realised: dict, metric: str = "L2_avg") -> pd.DataFrame:
    """One row per strategy × budget: the mean over seeds of the labeled set's realised boxes (and clips)
    and of ``metric``. realised: extra["realised"], {"<strategy>/seed<k>": {"<budget>": {"clips",
    "frames", "boxes"}}}."""
    recs = []
    for key, per_budget in realised.items():
        s, _, seed = key.rpartition("/seed")
        for b, r in per_budget.items():
            recs.append({"strategy": s, "seed": int(seed), "budget": float(b), "boxes": r.get("boxes"),
                         "clips": r.get("clips")})
    if not recs:
        return pd.DataFrame(columns=["strategy", "budget", "clips", "boxes", metric])
    df = pd.DataFrame(recs).groupby(["strategy", "budget"], sort=False)[["clips", "boxes"]].mean().reset_index()
    m = results[results.metric == metric] if len(results) else results
    val = m.groupby(["strategy", "budget"])["value"].mean() if len(m) else pd.Series(dtype=float)
    df[metric] = [float(val.get((r.strategy, r.budget), np.nan)) for r in df.itertuples(index=False)]
    return df.sort_values(["strategy", "budget"]).reset_index(drop=True)


def realised_table(results: pd.DataFrame, realised: dict, metric: str = "L2_avg") -> str:
    """:func:`realised_points` as markdown: strategy, budget, clips, boxes, the metric, and the metric's
    change per 1,000 boxes since the strategy's previous budget."""
    df = realised_points(results, realised, metric)
    lines = [f"| strategy | budget | clips | boxes | {metric} | Δ{metric} per 1k boxes |", "|---|---|---|---|---|---|"]
    for s, g in df.groupby("strategy", sort=False):
        prev = None
        for r in g.itertuples(index=False):
            slope = "—" if prev is None or r.boxes == prev[0] else f"{1000 * (getattr(r, metric) - prev[1]) / (r.boxes - prev[0]):+.4f}"
            lines.append(f"| {s} | {r.budget:.0%} | {r.clips:.0f} | {r.boxes:.0f} | {_fmt(getattr(r, metric), None)} | {slope} |")
            prev = (r.boxes, getattr(r, metric))
    return "\n".join(lines)


def _markdown(df: pd.DataFrame) -> str:
    """A small DataFrame as a markdown table (floats to 4 decimals)."""
    cells = [[f"{v:.4f}" if isinstance(v, float) else str(v) for v in row] for row in df.itertuples(index=False)]
    return "\n".join(["| " + " | ".join(map(str, df.columns)) + " |", "|" + "---|" * len(df.columns)]
                     + ["| " + " | ".join(c) + " |" for c in cells])


def val_ranking(results: pd.DataFrame, strategies, budgets=(0.2, 0.3), split: str = "val",
                evaluation: str = EVALUATIONS[0], baseline: str = "random") -> pd.DataFrame:
    """The rule by which a default is chosen, on the development split only: per strategy the mean
    over ``budgets`` and the two headline metrics of (its seed-mean / the baseline's seed-mean), so
    0.95 is 5 % better than random on average. Rows sorted best first; columns ``relative`` and one
    per (metric, budget) ratio. Strategies without every cell are left out."""
    r = results[(results.eval_split == split) & (results.evaluation == evaluation)]
    mean = r.groupby(["strategy", "budget", "metric"]).value.mean()
    rows = []
    for s in strategies:
        cells = {}
        for b in budgets:
            for m in ("L2_avg", "col_avg"):
                try:
                    cells[f"{m}@{b:.0%}"] = float(mean[(s, b, m)] / mean[(baseline, b, m)])
                except KeyError:
                    cells = None
                    break
            if cells is None:
                break
        if cells:
            rows.append({"strategy": s, "relative": float(np.mean(list(cells.values()))), **cells})
    if not rows:
        return pd.DataFrame(columns=["strategy", "relative"])
    return pd.DataFrame(rows).sort_values(["relative", "strategy"]).reset_index(drop=True)


def val_default(rank: pd.DataFrame, baseline: str = "random") -> str | None:
    """The strategy a default is taken from, given :func:`val_ranking`'s rows: the best-ranked one
    whose L2_avg is no worse than the baseline's at every budget of the ranking. A lead on
    collision alone does not count (at the default pool's size collision's seed spread is as large
    as the differences between strategies). None when no strategy qualifies."""
    l2 = [c for c in rank.columns if c.startswith("L2_avg@")]
    for _, row in rank.iterrows():
        if row["strategy"] != baseline and l2 and all(row[c] <= 1.0 for c in l2):
            return str(row["strategy"])
    return None


def check_complete(results: pd.DataFrame, preset: Preset) -> list[str]:
    """Problems that make the report incomplete: missing rows or non-finite main metrics."""
    bad = []
    main = ["L2_avg", "col_avg", "L2_1s", "L2_3s"]
    ev = results.get("eval_split", pd.Series("val", index=results.index))
    kind = results.get("evaluation", pd.Series("geometric", index=results.index))
    present = set(kind)
    first_kind = next((k for k in EVALUATIONS if k in present), sorted(present)[0] if present else "vad")
    rows = results.assign(eval_split=ev)[(kind == first_kind).to_numpy()]
    values, at = rows.value.to_numpy(), rows_at(rows, ["strategy", "seed", "metric", "eval_split"])
    for split in preset.eval_splits:
        for seed in preset.seeds:
            for s in preset.strategies:
                for b in preset.budgets_of(s):
                    for m in main:
                        v = values[at(b, s, seed, m, split)].tolist()
                        if len(v) != 1 or not np.isfinite(float(v[0])):
                            bad.append(f"{s} budget {b} seed {seed} {split} {m}: {v}")
    return bad


def result_groups(results: pd.DataFrame, eval_splits):
    """(eval_split, evaluation, rows) for each split in ``eval_splits`` order and each planning metric
    kernel present ('vad' before 'geometric'; the perception rows are the appendix's)."""
    out = []
    for split in eval_splits:
        sub = results[(results.eval_split == split) & (results.evaluation != PERCEPTION)]
        for kind in sorted(set(sub.evaluation), key=lambda k: (k != "vad", k)):
            out.append((split, kind, sub[sub.evaluation == kind]))
    return out


def appendix(results: pd.DataFrame, preset: Preset) -> dict[str, str]:
    """The paper's appendix table per eval split: detection and motion metrics (:data:`APPENDIX`)
    per strategy × budget, mean ± std over seeds, and the 100 % planner; keyed by title."""
    out = {}
    p = results[results.evaluation == PERCEPTION]
    present = set(p.strategy.unique())
    order = [s for s in dict.fromkeys(TABLE2 + ABLATIONS + PLUS_ABLATIONS + tuple(preset.strategies)) if s in present]
    for split in preset.eval_splits:
        sub = p[p.eval_split == split]
        if sub.empty:
            continue
        t = _table(sub, order, list(APPENDIX), preset.budgets)
        if (sub.strategy == "full").any():
            t += "\n" + _table(sub, ["full"], list(APPENDIX), [1.0]).split("\n", 2)[-1]
        out[f"Appendix: perception and prediction per strategy × budget [{split}]"] = t
    return out


APPENDIX_NOTE = (
    "Detection: nuScenes AP matched by centre distance (the mean of 0.5, 1, 2 and 4 m) per class, mAP "
    "their mean, mATE the translation error (m) at 2 m; NDS needs the size, orientation, velocity and "
    "attribute errors, which the planner's outputs do not carry. Motion: minADE and minFDE (m) over the "
    "K modes and the miss rate MR (minFDE > 2 m) of the agents detected within 2 m. Mean ± std over "
    "seeds; `—` where a metric has no value (a class without labels). A 100 % run that kept neither "
    "these metrics nor its checkpoint (benchmarks of earlier versions) has no row here.")


def write_report(out_dir: str, results: pd.DataFrame, extra: dict, preset: Preset, header: str,
                 charts: list[str] = ()) -> str:
    parts = [f"# activead benchmark\n\n{header}\n"]
    for split, kind, sub in result_groups(results, preset.eval_splits):
        parts.append(f"# Evaluated on `{split}` (metric `{kind}`)\n")
        for name, t in tables(sub, extra, preset.budgets).items():
            parts.append(f"## {name} [{split}, {kind}]\n\n{t}\n")
    rank = val_ranking(results, [x for x in TABLE3 if x != "ego-diversity"] + ["random"])
    if len(rank):
        best = val_default(rank)
        parts.append("## Choosing on val: mean ratio to random of L2_avg and col_avg at 20 % and 30 % "
                     f"(`{EVALUATIONS[0]}` metric; lower is better)\n\n" + _markdown(rank) + "\n\n"
                     "The default is the best-ranked strategy whose L2_avg is at most random's at every "
                     f"budget: **{best or 'none qualifies'}**.\n")
    app = appendix(results, preset)
    if app:
        parts.append(f"# Appendix: perception and prediction (`{PERCEPTION}`)\n\n{APPENDIX_NOTE}\n")
        for name, t in app.items():
            parts.append(f"## {name}\n\n{t}\n")
    for c in charts:
        parts.append(f"![{os.path.basename(c)}]({os.path.basename(c)})\n")
    path = os.path.join(out_dir, "REPORT.md")
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path
