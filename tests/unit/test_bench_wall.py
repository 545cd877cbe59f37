"""extra.json's wall time counts every call, also one that fails after some tasks finished."""

from __future__ import annotations

import json
import os

import pytest
import torch

from curation.benchmark import NUMERIC_ENV, RECORDED_PACKAGES, Benchmark, Preset, sample_pool, tables_digest
from curation.engine.ray_bench import THREAD_ENV
from model.reference import EgoMLP

PRESET = Preset(budgets=(0.34,), seeds=(0,), planner="ego-mlp", planner_params={"epochs": 2},
                strategies=("random",), gammas=(), eval_splits=("val",))


class _FailsOnSecondFit(EgoMLP):
    fits = 0

    def fit(self, *a, **kw):
        type(self).fits += 1
        if type(self).fits == 2:
            raise RuntimeError("stopped")
        return super().fit(*a, **kw)


def test_tables_digest_follows_the_tables_bytes(dataset, tmp_path):
    """The digest changes when one table's bytes change, and not with the sensor files."""
    import shutil

    from curation.pool import load_pool
    root, version, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    before = tables_digest(load_pool(str(copy), version, progress=False))
    assert before == tables_digest(load_pool(root, version, progress=False))
    lidar = next(p for p in (copy / "samples").rglob("*") if p.is_file())
    lidar.write_bytes(lidar.read_bytes()[::-1])  # a sensor file: not covered
    assert tables_digest(load_pool(str(copy), version, progress=False)) == before
    log = copy / version / "log.json"
    log.write_text(log.read_text().replace("[", "[ ", 1))  # one table, one byte more
    assert tables_digest(load_pool(str(copy), version, progress=False)) != before


def test_a_failed_call_keeps_the_wall_time_of_its_finished_tasks(pool, tmp_path, monkeypatch):
    monkeypatch.setenv("MKL_CBWR", "AVX2")          # recorded as set (read by MKL when it loads, not now)
    monkeypatch.setenv("ACTIVEAD_TORCH_THREADS", "1")
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    out = str(tmp_path / "bench")
    with pytest.raises(RuntimeError, match="stopped"):  # the loop task finishes, the 100 % task fails
        Benchmark(pool, out, PRESET, lambda: _FailsOnSecondFit(epochs=2), progress=False, log=lambda *_: None).run()
    extra = json.load(open(os.path.join(out, "extra.json")))
    assert list(extra["task_s"]) == ["seed0/loop/random"]
    assert len(extra["calls"]) == 1 and extra["calls"][0]["wall_s"] >= extra["task_s"]["seed0/loop/random"] > 0
    assert extra["wall_s"] == extra["calls"][0]["wall_s"]
    env = extra["calls"][0]["environment"]  # what it ran on: packages and the pool (its eval splits)
    ran_on = sample_pool(pool, None, None, eval_splits=PRESET.eval_splits)
    assert env["pool_fingerprint"] == ran_on.fingerprint and env["packages"]["torch"] == torch.__version__
    assert set(env["packages"]) == set(RECORDED_PACKAGES) and env["python"].count(".") == 2
    assert env["pool_tables_sha256"] == tables_digest(pool) and len(env["pool_tables_sha256"]) == 64
    cpu = env["cpu"]  # and the kernels torch's arithmetic ran on
    assert cpu["torch_capability"] == torch.backends.cpu.get_cpu_capability() and isinstance(cpu["mkl"], bool)
    assert set(cpu["env"]) == set(THREAD_ENV + NUMERIC_ENV) and cpu["env"]["MKL_CBWR"] == "AVX2"
    assert cpu["env"]["ACTIVEAD_TORCH_THREADS"] == "1"
    assert cpu["env"]["ONEDNN_MAX_CPU_ISA"] is None
    # the resume is a second call; the total is the sum of both
    Benchmark(pool, out, PRESET, lambda: EgoMLP(epochs=2), progress=False, log=lambda *_: None).run()
    extra = json.load(open(os.path.join(out, "extra.json")))
    assert set(extra["task_s"]) == {"seed0/loop/random", "seed0/full"} and len(extra["calls"]) == 2
    assert extra["calls"][0]["started"] <= extra["calls"][1]["started"]
    assert extra["wall_s"] == pytest.approx(sum(c["wall_s"] for c in extra["calls"]), abs=0.11)


class _FailsAtOnce(EgoMLP):
    def fit(self, *a, **kw):
        raise RuntimeError("stopped at once")


def test_a_call_that_fails_before_any_task_finishes_is_recorded(pool, tmp_path):
    out = str(tmp_path / "bench")
    with pytest.raises(RuntimeError, match="stopped at once"):
        Benchmark(pool, out, PRESET, lambda: _FailsAtOnce(epochs=2), progress=False, log=lambda *_: None).run()
    extra = json.load(open(os.path.join(out, "extra.json")))
    assert "task_s" not in extra and len(extra["calls"]) == 1 and extra["wall_s"] == extra["calls"][0]["wall_s"] >= 0


@pytest.mark.parametrize("cpuinfo, processor, model", [
    (b"processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t: avx2\n", "x86_64", "AMD EPYC 7B13"),
    (b"processor\t: 0\nmodel name\t: \xffCPU\n", "", "\ufffdCPU"),       # not UTF-8: replaced, kept
    (b"processor\t: 0\nBogoMIPS\t: 50.00\n", "aarch64", "aarch64"),       # no model name (aarch64 Linux)
    (b"processor\t: 0\nBogoMIPS\t: 50.00\n", "", None),
    (b"model name without a colon\n", "", None),
    (None, "x86_64", "x86_64"),                                           # no such file
    (None, "", None),
])
def test_cpu_record_names_the_cpu_or_says_none(tmp_path, monkeypatch, cpuinfo, processor, model):
    import platform

    import curation.benchmark as bm
    path = tmp_path / "cpuinfo"
    if cpuinfo is not None:
        path.write_bytes(cpuinfo)
    monkeypatch.setattr(bm, "CPUINFO", str(path))
    monkeypatch.setattr(platform, "processor", lambda: processor)
    assert bm.cpu_record()["model"] == model


def test_cpu_record_never_fails_a_call(monkeypatch, tmp_path):
    """A field that cannot be read is None; the record is made all the same."""
    import platform

    import curation.benchmark as bm

    def boom():
        raise RuntimeError("no capability here")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", boom)
    monkeypatch.setattr(torch.backends.mkl, "is_available", boom)
    monkeypatch.setattr(platform, "processor", boom)
    monkeypatch.setattr(bm, "CPUINFO", str(tmp_path))          # a folder: open() raises
    rec = bm.cpu_record()
    assert rec["model"] is None and rec["torch_capability"] is None and rec["mkl"] is None
    assert set(rec["env"]) == set(THREAD_ENV + NUMERIC_ENV)
