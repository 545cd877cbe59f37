"""The benchmark's tasks on Ray (``activead bench --engine ray``).

Each task of :meth:`curation.benchmark.Benchmark.tasks` (a loop per strategy and seed, the 100 %
planner, a γ run) is one Ray task that asks for one CPU, and one GPU as well when the planner's
device resolves to CUDA (``cuda``; ``auto`` on a cluster that has GPUs). The task runs the same
code as a ``--jobs`` worker process (:func:`curation.benchmark._worker_task`), so the rows are the
same; a task whose worker process dies is run again by Ray (``max_retries``) and resumes from its
loop's last checkpointed round. The driver adds each finished task's rows to ``results.parquet`` at
once, as ``--jobs`` does, so an interrupted run loses only the tasks in flight.

The pool, the planner factory and ``sensor_inputs`` travel once through the object store. The
benchmark folder (run folders, round cache) is written by the workers: on a cluster of several
machines it must be a path that every node reads and writes (a shared file system).
"""

from __future__ import annotations

import os

from curation.engine.base import EngineError

#: how often Ray runs a task again after its worker process died
MAX_RETRIES = 3
#: thread settings of the driver that the tasks run with (the --jobs workers inherit them too)
THREAD_ENV = ("ACTIVEAD_TORCH_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def planner_device(planner) -> str:
    """The ``device`` planner-config key of a planner object (``auto`` when it has none)."""
    cfg = getattr(planner, "config", None)
    return str(getattr(cfg, "device", None) or getattr(planner, "device", None) or "auto")


def task_resources(device: str, cluster: dict) -> dict:
    """Ray options of one benchmark task: ``{"num_cpus": 1, "num_gpus": 0 or 1}``; one GPU for
    ``cuda``, and for ``auto`` when the cluster (``ray.cluster_resources()``) has a GPU."""
    has_gpu = float(cluster.get("GPU", 0)) >= 1
    if device == "cuda" and not has_gpu:
        raise EngineError(f"device 'cuda': the Ray cluster has no GPU ({cluster.get('CPU', 0):g} CPUs, "
                          f"0 GPUs); use --device auto or cpu")
    return {"num_cpus": 1, "num_gpus": 1 if device == "cuda" or (device == "auto" and has_gpu) else 0}


def _run_task(state, task):
    """One benchmark task inside a Ray worker: (rows, extra, seconds), as a --jobs worker returns."""
    from curation import benchmark as B
    B._init_worker(state)
    return B._worker_task(task)


def _failure(e: BaseException, name: str, retries: int) -> Exception:
    """A one-line error for a task that failed on Ray: the worker's own ActiveADError when there is one."""
    from ray.exceptions import WorkerCrashedError

    from curation.engine.ray_engine import _domain_error
    d = _domain_error(e)
    if d is not None:
        return d
    if isinstance(e, WorkerCrashedError):
        return EngineError(f"benchmark task {name}: its Ray worker died {retries + 1} times; "
                           f"the finished tasks are saved, run the same command again to resume")
    first = str(e).strip().splitlines()[-1] if str(e).strip() else ""
    return EngineError(f"benchmark task {name} failed on Ray: {type(e).__name__}: {first}")


def run_on_ray(bench, todo, address: str | None = None, num_cpus: int | None = None,
               max_retries: int = MAX_RETRIES) -> None:
    """Run ``todo`` (tasks of ``bench``, a :class:`~curation.benchmark.Benchmark`) as Ray tasks and
    hand each result to ``bench._finish`` as it arrives. ``address``: a running cluster (a one-line
    EngineError naming it when unreachable), else a local Ray instance with ``num_cpus`` CPUs
    (default ``bench.jobs``) started here and shut down at the end."""
    try:
        import ray
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install 'activead[ray]'") from None
    from curation.benchmark import _task_name
    from curation.engine.ray_engine import connect

    owns = connect(ray, address, num_cpus or bench.jobs)
    pending: dict = {}
    try:
        res = task_resources(planner_device(bench.make_planner()), ray.cluster_resources())
        env = {k: os.environ[k] for k in THREAD_ENV if k in os.environ}
        opts = {**res, "max_retries": int(max_retries), "retry_exceptions": False}
        if env:
            opts["runtime_env"] = {"env_vars": env}
        remote = ray.remote(_run_task).options(**opts)
        state = ray.put((bench.pool, bench.out, bench.preset, bench.make_planner, bench.sensor_inputs))
        pending = {remote.remote(state, task): task for task in todo}
        bench.log(f"[bench] {len(todo)} tasks queued on Ray ({res['num_cpus']} CPU and {res['num_gpus']} GPU each; "
                  f"cluster {ray.cluster_resources().get('CPU', 0):g} CPUs, "
                  f"{ray.cluster_resources().get('GPU', 0):g} GPUs)")
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    rows, extra, seconds = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - turned into one line below
                    raise _failure(e, _task_name(task), max_retries) from None
                bench._finish(task, rows, extra, seconds)  # results.parquet saved after each task
    finally:
        for ref in pending:
            ray.cancel(ref)
        if owns and ray.is_initialized():
            ray.shutdown()


__all__ = ["MAX_RETRIES", "planner_device", "run_on_ray", "task_resources"]
