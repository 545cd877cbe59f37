"""The Ray engine: inference and the per-frame criteria as Ray Data ``map_batches`` over clip shards
on an actor pool; the per-clip reduction, min–max normalisation and ranking on the driver.

What travels to the workers: the model as a checkpoint path (:class:`ModelRef`; each actor loads it
once) or, for an in-memory FittedPlanner, the pickled object through the object store; the pool as
its :class:`~curation.pool.PoolSource` (each actor re-opens it from its dataroot once), or the Pool
object itself with ``pool_transport="object"``. Paths must be reachable from every node.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import warnings

import numpy as np
import pandas as pd

from curation.engine.base import (
    EngineError,
    ModelRef,
    ScoredPrediction,
    ScoreParams,
    as_model,
    as_outputs,
    engine_selection,
    is_outputs,
    outputs_to_table,
    reduce_scores,
    table_to_outputs,
)
from curation.errors import ActiveADError, PoolError
from curation.outputs import PlannerOutputs
from curation.pool import Pool, PoolSource, open_source
from curation.select.criteria import CRITERIA, DELTA_D, EPS_A, check_unique_tokens, frame_criteria

FRAME_COLUMNS = ["sample_token", "clip_id", "frame_idx", "DE", "SC", "AU"]
DEFAULT_CONNECT_TIMEOUT_S = 10.0
DEFAULT_JOIN_TIMEOUT_S = 15.0
DEFAULT_RAY_PORT = 6379
LOCAL_START_ATTEMPTS = 2


# --------------------------------------------------------------------------- worker side
def open_worker_pool(spec: tuple) -> Pool:
    """The pool inside a worker: ("source", PoolSource dict, τc) re-opens it from its dataroot;
    ("object", Pool) is the pool itself."""
    if spec[0] == "object":
        return spec[1]
    return open_source(PoolSource.from_dict(spec[1]), tau_c=spec[2])


def _where(spec: tuple) -> str:
    return "the pool object" if spec[0] == "object" else f"the pool the workers read from {spec[1]['dataroot']}"


def _check_tokens(pool: Pool, tokens: np.ndarray, spec: tuple) -> np.ndarray:
    rows = pool.rows_for_tokens(tokens)
    if (rows < 0).any():
        i = int(np.flatnonzero(rows < 0)[0])
        raise PoolError(f"sample token {tokens[i]} is not in {_where(spec)}; it must be the driver's pool")
    return rows


class PredictWorker:
    """One Ray actor: loads the model and the pool once; each call predicts a batch of whole clips
    (pandas: clip_id, pos) and returns one row per key frame: pos (clip position), k (frame order),
    plus DE, SC, AU when scoring and the outputs' wire columns when kept."""

    def __init__(self, model, pool_spec: tuple, score: dict | None, keep_outputs: bool):
        self.fitted = model.load() if isinstance(model, ModelRef) else model
        self.spec, self.score, self.keep = pool_spec, score, keep_outputs
        self.pool = open_worker_pool(pool_spec)

    def __call__(self, batch: pd.DataFrame) -> pd.DataFrame:
        clip_ids = [str(c) for c in batch["clip_id"]]
        missing = [c for c in clip_ids if c not in self.pool.clip_slices]
        if missing:
            raise PoolError(f"clip {missing[0]} is not in {_where(self.spec)}")
        o = self.fitted.predict(self.pool, clip_ids)
        rows = _check_tokens(self.pool, o.sample_token, self.spec)
        pos_of = dict(zip(clip_ids, batch["pos"].to_numpy(np.int64), strict=True))
        clip = self.pool.frames["clip_id"].to_numpy()[rows]
        out = pd.DataFrame({"pos": np.array([pos_of.get(c, -1) for c in clip], dtype=np.int64),
                            "k": np.arange(o.n_frames, dtype=np.int64)})
        if (out["pos"] < 0).any():
            raise PoolError(f"the planner returned frames of clip {clip[int(np.argmax(out['pos'] < 0))]}, "
                            f"which was not asked for")
        if self.score is not None:
            fdf = frame_criteria(self.pool, o, self.score["eps_a"], self.score["delta_d"])
            for c in FRAME_COLUMNS:
                out[c] = fdf[c].to_numpy()
        if self.keep:
            t = outputs_to_table(o)
            for c in t.columns:
                if c not in out:
                    out[c] = t[c].to_numpy()
        return out


class ScoreWorker:
    """One Ray actor: opens the pool once; each call turns a batch of output frames (wire format) into
    their DE, SC, AU with :func:`curation.select.criteria.frame_criteria`."""

    def __init__(self, pool_spec: tuple, eps_a: float, delta_d: float):
        self.spec, self.eps_a, self.delta_d = pool_spec, eps_a, delta_d
        self.pool = open_worker_pool(pool_spec)

    def __call__(self, batch: pd.DataFrame) -> pd.DataFrame:
        o = table_to_outputs(batch)
        _check_tokens(self.pool, o.sample_token, self.spec)
        return frame_criteria(self.pool, o, self.eps_a, self.delta_d)[FRAME_COLUMNS]


# --------------------------------------------------------------------------- driver side
def parse_address(address: str) -> tuple[str, int] | None:
    """(host, port) of a GCS address ``host[:port]`` or Ray Client ``ray://host[:port]``; None for
    "auto" / "local" (resolved by Ray itself)."""
    a = address.strip()
    if a in ("auto", "local"):
        return None
    default = DEFAULT_RAY_PORT
    if "://" in a:
        scheme, a = a.split("://", 1)
        default = 10001 if scheme == "ray" else default
    host, _, port = a.rpartition(":") if ":" in a else (a, "", "")
    host = host.strip("[]") or a
    try:
        return host, int(port) if port else default
    except ValueError:
        raise EngineError(f"Ray address '{address}' is not host:port") from None


def check_reachable(address: str, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S) -> None:
    """A TCP connection to the address within ``timeout_s`` s, or an EngineError naming it."""
    hp = parse_address(address)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout_s):
            pass
    except OSError as e:
        raise EngineError(f"cannot reach the Ray cluster at '{address}' ({e.strerror or e}); start one "
                          f"with `ray start --head` and pass the address it prints") from None


def _join(ray, address: str, timeout_s: float, kw: dict) -> None:
    """ray.init(address=...) with a deadline: something that accepts TCP but is not a Ray head would
    keep ray.init retrying for ~20 s; past ``timeout_s`` an EngineError names the address."""
    box: dict = {}

    def run():
        try:
            ray.init(address=address, **kw)
        except BaseException as e:  # noqa: BLE001 - handed to the caller
            box["error"] = e
        box["done"] = True

    t = threading.Thread(target=run, name="activead-ray-join", daemon=True)
    t.start()
    t.join(timeout_s)
    if not box.get("done"):
        raise EngineError(f"no Ray cluster answered at '{address}' within {timeout_s:g} s; start one with "
                          f"`ray start --head` and pass the address it prints")
    if "error" in box:
        e = box["error"]
        raise EngineError(f"cannot join the Ray cluster at '{address}' ({type(e).__name__}: "
                          f"{str(e).splitlines()[0] if str(e) else ''}); start one with `ray start --head` "
                          f"and pass the address it prints") from None


def connect(ray, address: str | None, num_cpus: int | None = None, verbose: bool = False,
            connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
            join_timeout_s: float = DEFAULT_JOIN_TIMEOUT_S) -> bool:
    """Join the Ray cluster at ``address`` (an EngineError naming it when unreachable), else start a
    local instance with ``num_cpus`` CPUs (default: this machine's), no dashboard, its workers at
    this process's niceness (a one-line EngineError if it does not start twice). Returns True when
    this call started or joined Ray (the caller then calls ``ray.shutdown()``), False when this
    process was already connected."""
    if address:
        check_reachable(address, connect_timeout_s)
    if ray.is_initialized():
        return False
    kw = dict(logging_level=logging.INFO if verbose else logging.WARNING, log_to_driver=verbose)
    if address:
        _join(ray, address, join_timeout_s, kw)
        return True
    for attempt in range(LOCAL_START_ATTEMPTS):  # Ray gives its raylet 30 s, which a loaded machine can miss
        try:  # workers at this process's priority (Ray's default adds 15, which starves them on a shared machine)
            ray.init(num_cpus=int(num_cpus or os.cpu_count() or 1), include_dashboard=False,
                     _system_config={"worker_niceness": 0}, **kw)
            return True
        except Exception as e:  # noqa: BLE001 - e.g. "The current node timed out during startup"
            if ray.is_initialized():
                ray.shutdown()
            if attempt + 1 == LOCAL_START_ATTEMPTS:
                raise EngineError(f"could not start a local Ray instance ({type(e).__name__}: "
                                  f"{str(e).strip().splitlines()[0] if str(e).strip() else ''}); run again, or "
                                  f"start one with `ray start --head` and pass --ray-address") from None
    return True


def _domain_error(e: BaseException) -> ActiveADError | None:
    """A fresh copy of the first ActiveADError raised by a worker, found through Ray's wrappers
    (RayTaskError.cause, __cause__, __context__); None if there is none."""
    from ray.exceptions import RayError
    seen, stack = set(), [e]
    while stack:
        x = stack.pop(0)
        if x is None or id(x) in seen:
            continue
        seen.add(id(x))
        if isinstance(x, ActiveADError) and not isinstance(x, RayError):
            try:
                return type(x)(str(x))
            except TypeError:
                return EngineError(str(x))
        stack += [getattr(x, "cause", None), x.__cause__, x.__context__]
    return None


def _shards(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


class RayEngine:
    """Inference and scoring on a Ray cluster (a local one started here when ``address`` is None).

    num_cpus: CPUs of the local instance (default: this machine's); num_workers: actors (default:
    as many as the cluster's CPUs / cpus_per_worker, or its GPUs); num_gpus: per actor (default 1
    when the cluster has GPUs, else 0); clips_per_batch: clips per inference batch;
    max_restarts / max_task_retries: how often a dead actor is restarted and its batch retried.
    ``startup_s`` is the time it took to start or join Ray.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 num_workers: int | None = None, num_gpus: float | None = None,
                 cpus_per_worker: float = 1.0, clips_per_batch: int = 16, max_restarts: int = 3,
                 max_task_retries: int = 3, pool_transport: str = "source",
                 connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
                 join_timeout_s: float = DEFAULT_JOIN_TIMEOUT_S, verbose: bool = False):
        if pool_transport not in ("source", "object"):
            raise EngineError(f"pool_transport must be 'source' or 'object', got '{pool_transport}'")
        for name, v in (("clips_per_batch", clips_per_batch), ("num_workers", num_workers or 1),
                        ("num_cpus", num_cpus or 1)):
            if int(v) < 1:
                raise EngineError(f"{name} must be >= 1, got {v}")
        try:
            import ray
            import ray.data  # noqa: F401
        except ImportError:
            raise EngineError("the ray engine needs Ray Data: pip install 'activead[ray]'") from None
        self._ray = ray
        self.address, self.num_workers, self.num_gpus = address, num_workers, num_gpus
        self.cpus_per_worker, self.clips_per_batch = float(cpus_per_worker), int(clips_per_batch)
        self.max_restarts, self.max_task_retries = int(max_restarts), int(max_task_retries)
        self.pool_transport = pool_transport
        t0 = time.perf_counter()
        self._owns = connect(ray, address, num_cpus, verbose, connect_timeout_s, join_timeout_s)
        self.startup_s = time.perf_counter() - t0
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        if not verbose:
            logging.getLogger("ray.data").setLevel(logging.WARNING)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> RayEngine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the local Ray instance this engine started (or disconnect from the cluster)."""
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False

    # ------------------------------------------------------------------ resources
    def _gpus_per_worker(self) -> float:
        if self.num_gpus is not None:
            return float(self.num_gpus)
        return 1.0 if self._ray.cluster_resources().get("GPU", 0) > 0 else 0.0

    def _workers(self, n_shards: int, gpus: float) -> int:
        res = self._ray.cluster_resources()
        cpu_cap = int(res.get("CPU", 1) // self.cpus_per_worker) if self.cpus_per_worker > 0 else n_shards
        cap = min(cpu_cap, int(res.get("GPU", 0) // gpus)) if gpus > 0 else cpu_cap
        if self.num_workers is not None:
            if self.num_workers > max(cap, 1):
                raise EngineError(f"num_workers = {self.num_workers} needs more than the cluster has "
                                  f"({res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs; "
                                  f"{self.cpus_per_worker:g} CPU and {gpus:g} GPU per worker)")
            return max(1, min(self.num_workers, n_shards))
        return max(1, min(cap, n_shards))

    def _pool_spec(self, pool: Pool) -> tuple:
        if self.pool_transport == "object":
            return ("object", pool)
        if not os.path.isdir(pool.source.dataroot):
            raise EngineError(f"the pool's dataroot {pool.source.dataroot} is not a folder here; workers "
                              f"re-open the pool from it (or use pool_transport='object')")
        src = PoolSource.from_dict({**pool.source.to_dict(), "dataroot": os.path.abspath(pool.source.dataroot)})
        return ("source", src.to_dict(), float(pool.tau_c))

    def _map(self, shards: list[pd.DataFrame], worker, ctor: dict, batch_size: int | None,
             gpus: float) -> pd.DataFrame:
        ray = self._ray
        n = self._workers(len(shards), gpus)
        ds = ray.data.from_pandas(shards)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.filterwarnings("ignore", message=".*ray_remote_args.*")
            ds = ds.map_batches(worker, batch_size=batch_size, batch_format="pandas",
                                compute=ray.data.ActorPoolStrategy(size=n), fn_constructor_kwargs=ctor,
                                num_cpus=self.cpus_per_worker, num_gpus=gpus or None,
                                max_restarts=self.max_restarts, max_task_retries=self.max_task_retries)
        try:
            parts = [b for b in ds.iter_batches(batch_size=None, batch_format="pandas")]
        except Exception as e:
            d = _domain_error(e)
            if d is not None:
                raise d from None
            raise EngineError(f"the Ray run failed: {type(e).__name__}: {str(e).splitlines()[0]}") from e
        parts = [p for p in parts if len(p)]
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()

    # ------------------------------------------------------------------ the steps
    def _predict_frames(self, model, pool: Pool, clip_ids, score: ScoreParams | None,
                        keep_outputs: bool) -> pd.DataFrame:
        ids = [str(c) for c in clip_ids]
        expected = pool.frame_rows(ids)          # PoolError for a clip not in the pool
        if not ids:
            raise EngineError("no clips to predict")
        model = as_model(model)
        shards = [pd.DataFrame({"clip_id": s, "pos": np.arange(i, i + len(s), dtype=np.int64)})
                  for i, s in zip(range(0, len(ids), self.clips_per_batch), _shards(ids, self.clips_per_batch),
                                  strict=True)]
        gpus = self._gpus_per_worker()
        ctor = {"model": model, "pool_spec": self._pool_spec(pool),
                "score": None if score is None else {"eps_a": score.eps_a, "delta_d": score.delta_d},
                "keep_outputs": keep_outputs}
        df = self._map(shards, PredictWorker, ctor, self.clips_per_batch, gpus)
        df = df.sort_values(["pos", "k"], kind="stable").reset_index(drop=True)
        want = pool.frames["sample_token"].to_numpy(dtype=str)[expected]
        got = df["sample_token"].to_numpy(dtype=str) if len(df) else np.zeros(0, dtype=str)
        if len(got) != len(want) or set(got) != set(want):
            raise PoolError(f"the workers returned {len(got)} frames for {len(ids)} clips, expected {len(want)}: "
                            f"{_where(ctor['pool_spec'])} differs from the driver's")
        return df

    def predict(self, model, pool: Pool, clip_ids) -> PlannerOutputs:
        """Outputs for every key frame of ``clip_ids`` (clip order, frame order inside a clip)."""
        df = self._predict_frames(model, pool, clip_ids, None, True)
        return table_to_outputs(df)

    def predict_and_score(self, model, pool: Pool, candidates, alpha: float = 1.0, beta: float = 1.0,
                          eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA,
                          keep_outputs: bool = False) -> ScoredPrediction:
        """Inference and the per-frame criteria in the same map_batches step, then the reduction."""
        p = ScoreParams(float(alpha), float(beta), float(eps_a), float(delta_d), tuple(use)).check()
        cands = [str(c) for c in candidates]
        df = self._predict_frames(model, pool, cands, p, keep_outputs)
        scores = reduce_scores(pool, df[FRAME_COLUMNS], cands, p)
        return ScoredPrediction(scores, table_to_outputs(df) if keep_outputs else None)

    def score(self, pool: Pool, outputs_or_model, candidates, alpha: float = 1.0, beta: float = 1.0,
              eps_a: float = EPS_A, delta_d: float = DELTA_D, use=CRITERIA) -> pd.DataFrame:
        """clip_scores of saved outputs (PlannerOutputs or an ``.npz`` path) with the frame criteria on
        the workers, or of a model's predictions (:meth:`predict_and_score`)."""
        if not is_outputs(outputs_or_model):
            return self.predict_and_score(outputs_or_model, pool, candidates, alpha, beta, eps_a, delta_d,
                                          use).scores
        p = ScoreParams(float(alpha), float(beta), float(eps_a), float(delta_d), tuple(use)).check()
        o = as_outputs(outputs_or_model)
        check_unique_tokens(o)
        cands = [str(c) for c in candidates]
        rows = pool.rows_for_tokens(o.sample_token)
        clip = np.where(rows >= 0, pool.frames["clip_id"].to_numpy()[np.maximum(rows, 0)], None)
        code = pd.Index(cands).get_indexer(pd.Index(clip.astype(object)))
        keep = np.flatnonzero(code >= 0)
        frame_df = pd.DataFrame(columns=FRAME_COLUMNS)
        if keep.size:
            # shards of whole clips: about 4 per worker
            n_sh = max(1, min(len(cands), 4 * self._workers(len(cands), 0.0)))
            shard_of = code[keep] * n_sh // max(len(cands), 1)
            t = outputs_to_table(o.take(keep))
            shards = [t[shard_of == s].reset_index(drop=True) for s in range(n_sh) if (shard_of == s).any()]
            ctor = {"pool_spec": self._pool_spec(pool), "eps_a": p.eps_a, "delta_d": p.delta_d}
            frame_df = self._map(shards, ScoreWorker, ctor, None, 0.0)
        return reduce_scores(pool, frame_df, cands, p)

    def activead_selection(self, pool: Pool, outputs_or_model, n: int, labeled=(), **kw):
        """:func:`curation.select.activead_selection`, scores from this engine."""
        return engine_selection(self, pool, outputs_or_model, n, labeled, **kw)


def default_num_cpus() -> int:
    """This machine's CPUs (what a local Ray instance gets by default)."""
    return max(1, os.cpu_count() or 1)


__all__ = ["PredictWorker", "RayEngine", "ScoreWorker", "check_reachable", "connect", "default_num_cpus",
           "parse_address"]
