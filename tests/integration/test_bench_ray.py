"""`activead bench --engine ray` on a real local Ray instance: the same rows as `--jobs 2`, a task
whose worker process is killed mid-training is run again, a re-run trains only what is missing,
and a bad `--ray-address` is one line."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from dataclasses import replace

import pandas as pd
import pytest

from curation.benchmark import PRESETS, Benchmark
from curation.cli.planner_cmds import make_planner
from curation.pool import load_pool
from tests.builder import VERSION, build_dataset

pytestmark = pytest.mark.integration
ray = pytest.importorskip("ray")
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers need not import tests/

# what `bench --preset quick --planner ego-mlp --epochs 20 --strategies random,activead --budgets 0.2,0.4`
# runs on the fixture pool (which has no test split): 7 tasks, the 4 γ runs included
ARGS = ["--preset", "quick", "--planner", "ego-mlp", "--epochs", "20", "--strategies", "random,activead",
        "--budgets", "0.2,0.4"]
PRESET = replace(PRESETS["quick"], planner="ego-mlp", planner_params={"epochs": 20}, strategies=("random", "activead"),
                 budgets=(0.2, 0.4), eval_splits=("val",))
FACTORY = functools.partial(make_planner, "ego-mlp", epochs=20)  # the CLI's planner factory


class DieOnFirstFit:
    """ego-mlp whose first ``fit`` anywhere kills its own process (os._exit) mid-task when the marker
    file exists; the marker is removed first, so Ray's retry of the task trains normally."""

    def __init__(self, marker: str):
        self.marker, self.inner = marker, FACTORY()

    def __call__(self):  # the benchmark's planner factory
        return self

    def fit(self, pool, labeled_ids, oracle, seed):
        try:
            os.remove(self.marker)
        except FileNotFoundError:
            pass
        else:
            os._exit(1)
        return self.inner.fit(pool, labeled_ids, oracle, seed)

    def __getattr__(self, name):  # load, config, ...: the real planner's
        if name.startswith("__") or name == "inner":  # unpickling looks up __setstate__ before inner is set
            raise AttributeError(name)
        return getattr(self.inner, name)


def cli(*args):
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args],
                          capture_output=True, text=True, timeout=300)


def rows(folder) -> pd.DataFrame:
    df = pd.read_parquet(os.path.join(folder, "results.parquet"))
    return df.sort_values(list(df.columns[:-1]), kind="stable").reset_index(drop=True)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("benchpool"))
    build_dataset(r, extra_scenes=34)
    return r


@pytest.fixture(scope="module")
def reference(root, tmp_path_factory):
    """The same benchmark with --jobs 2 (spawned processes)."""
    out = str(tmp_path_factory.mktemp("bench-jobs2"))
    r = cli("bench", *ARGS, "--jobs", "2", "--dataroot", root, "--version", VERSION, "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    return rows(out)


def test_ray_equals_jobs_with_a_killed_worker_and_resumes(root, reference, tmp_path, monkeypatch):
    monkeypatch.setenv("ACTIVEAD_TORCH_THREADS", "1")
    out = str(tmp_path / "bench-ray")
    marker = tmp_path / "kill-once"
    marker.write_text("")
    log = []
    b = Benchmark(load_pool(root, VERSION, progress=False), out, PRESET, DieOnFirstFit(str(marker)), progress=False,
                  log=log.append, jobs=2, engine="ray")
    b.run()
    assert not marker.exists(), "no worker was killed"
    assert not ray.is_initialized(), "the local Ray instance was not shut down"
    assert any("7 tasks queued on Ray (1 CPU and 0 GPU each; cluster 2 CPUs" in line for line in log), log
    assert sum(line.startswith("[bench] done") for line in log) == 7  # the killed task too, once
    pd.testing.assert_frame_equal(rows(out), reference)

    # a re-run trains nothing and starts no Ray
    log.clear()
    Benchmark(load_pool(root, VERSION, progress=False), out, PRESET, FACTORY, progress=False, log=log.append,
              jobs=2, engine="ray").run()
    assert log == [] and not ray.is_initialized()
    pd.testing.assert_frame_equal(rows(out), reference)
    # without the 100 % task's rows, `bench --engine ray` runs that task alone on Ray: the same rows again
    df = pd.read_parquet(os.path.join(out, "results.parquet"))
    df[df.strategy != "full"].to_parquet(os.path.join(out, "results.parquet"), index=False)
    part = cli("bench", *ARGS, "--engine", "ray", "--jobs", "2", "--dataroot", root, "--version", VERSION,
               "--out", out)
    assert part.returncode == 0, part.stderr[-3000:]
    assert "[bench] 1 tasks queued on Ray" in part.stdout and "[bench] done  seed0/full" in part.stdout
    assert part.stdout.count("[bench] done") == 1, part.stdout
    pd.testing.assert_frame_equal(rows(out), reference)
    assert "engine ray" in open(os.path.join(out, "REPORT.md")).read()


def test_bad_ray_address_is_one_line(root, tmp_path):
    addr = "127.0.0.1:1"
    out = tmp_path / "b"
    r = cli("bench", *ARGS, "--ray-address", addr, "--dataroot", root, "--version", VERSION, "--out", str(out))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert addr in r.stderr
    assert not (out / "runs").exists()  # nothing trained
