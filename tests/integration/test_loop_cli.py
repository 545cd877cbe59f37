"""`activead curate`, `activead loop` and `activead bench --preset quick` as a user runs them."""

import json
import math
import os
import subprocess
import sys

import pandas as pd
import pytest

from tests.builder import VERSION, build_dataset

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("clipool"))
    build_dataset(r, extra_scenes=34)
    return r


def cli(*args, env=None):
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args],
                          capture_output=True, text=True, env={**os.environ, **(env or {})})


def test_curate_writes_the_manifest_and_summary(root, tmp_path):
    out = tmp_path / "labels.json"
    r = cli("curate", "--dataroot", root, "--version", VERSION, "--planner", "ego-mlp", "--epochs", "20",
            "--budget", "0.3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())
    train = [c for c in json.loads(cli("pool", "info", "--dataroot", root, "--version", VERSION, "--json",
                                       "--split", "train").stdout)["clips"]]
    assert len(m["selected"]) == round(0.3 * len(train))
    assert len({s["id"] for s in m["selected"]}) == len(m["selected"])
    assert {s["id"] for s in m["selected"]} <= {c["clip_id"] for c in train}
    assert (tmp_path / "labels.csv").exists() and (tmp_path / "labels.summary.json").exists()
    assert "chose" in r.stdout and "subset:" in r.stdout and "round 1" in r.stdout
    # again with --resume: nothing retrained, same manifest
    again = cli("curate", "--dataroot", root, "--version", VERSION, "--planner", "ego-mlp", "--epochs", "20",
                "--budget", "0.3", "--out", str(tmp_path / "labels2.json"), "--run-dir",
                str(tmp_path / "labels.run"), "--resume")
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "labels2.json").read_text())["selected"] == m["selected"]


def test_curate_writes_the_manifest_its_twin_and_the_summary_as_one_unit(root, tmp_path):
    """A summary that cannot be written leaves the previous manifest and twin as they were (it was
    written after them, so a failure there replaced the manifest and then reported an error)."""
    out, summary = tmp_path / "labels.json", tmp_path / "labels.summary.json"
    base = ["curate", "--dataroot", root, "--version", VERSION, "--planner", "ego-mlp", "--epochs", "2",
            "--budget", "0.2", "--out", str(out)]
    assert cli(*base, "--seed", "0", "--run-dir", str(tmp_path / "r0")).returncode == 0
    before = {p: p.read_bytes() for p in (out, tmp_path / "labels.csv")}
    summary.unlink()
    summary.mkdir()  # the summary's path is now a folder: its write must fail
    r = cli(*base, "--seed", "3", "--run-dir", str(tmp_path / "r1"))
    assert r.returncode == 2 and f"{summary}: is a directory" in r.stderr, r.stderr
    assert {p: p.read_bytes() for p in before} == before
    assert sorted(n for n in os.listdir(tmp_path) if ".tmp-" in n) == []


def test_loop_refuses_an_existing_run_and_bad_schedule(root, tmp_path):
    r = cli("loop", "--strategy", "random", "--schedule", "0.3,0.2", "--planner", "ego-mlp", "--dataroot", root,
            "--version", VERSION, "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and "schedule must be increasing" in r.stderr and "Traceback" not in r.stderr
    r = cli("loop", "--strategy", "nope", "--planner", "ego-mlp", "--dataroot", root, "--version", VERSION,
            "--out", str(tmp_path / "r"))
    assert r.returncode == 2 and "unknown strategy 'nope'" in r.stderr


def test_bench_quick_tables_are_complete_and_finite(root, tmp_path):
    out = tmp_path / "bench"
    r = cli("bench", "--preset", "quick", "--planner", "ego-mlp", "--epochs", "20", "--dataroot", root,
            "--version", VERSION, "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    df = pd.read_parquet(out / "results.parquet")
    assert list(df.columns) == ["strategy", "budget", "seed", "eval_split", "evaluation", "metric", "value"]
    from curation.benchmark import PRESETS
    quick = PRESETS["quick"].strategies
    assert set(quick) | {"full", "ed-gamma0", "ed-gamma0.5", "ed-gamma0.8", "ed-gamma1"} <= set(df.strategy)
    # the fixture pool has no test split: evaluated on val, every row for both metric kernels
    # (and the appendix's detection / motion rows, curation.benchmark.PERCEPTION)
    assert set(df.eval_split) == {"val"} and set(df.evaluation) == {"vad", "geometric", "perception"}
    assert df[df.evaluation != "perception"].groupby("evaluation").size().nunique() == 1
    main = df[df.metric.isin(["L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg"])]
    assert main.value.map(math.isfinite).all()
    for s in quick:
        for kind in ("vad", "geometric"):
            sub = main[(main.strategy == s) & (main.evaluation == kind)]
            assert sorted(sub.budget.unique()) == [0.1, 0.2, 0.3], (s, kind)
    report = (out / "REPORT.md").read_text()
    for t in ("Table 2", "Table 3", "Table 4", "Table 5", "Fig. 5"):
        assert t in report
    body = report.split("## Table 2")[1]
    assert "| activead | 30% |" in body and "| full | 100% |" in body
    assert (out / "L2_avg_vs_budget.png").stat().st_size > 1000
    # resuming a finished benchmark recomputes nothing and gives the same results
    r2 = cli("bench", "--preset", "quick", "--planner", "ego-mlp", "--epochs", "20", "--dataroot", root,
             "--version", VERSION, "--out", str(out))
    assert r2.returncode == 0 and "[bench]" not in r2.stdout
    assert pd.read_parquet(out / "results.parquet").equals(df)
    # two worker processes give the very same results
    r3 = cli("bench", "--preset", "quick", "--planner", "ego-mlp", "--epochs", "20", "--dataroot", root,
             "--version", VERSION, "--out", str(tmp_path / "bench2"), "--jobs", "2")
    assert r3.returncode == 0, r3.stderr[-3000:]
    assert pd.read_parquet(tmp_path / "bench2" / "results.parquet").equals(df)
    extra = json.loads((tmp_path / "bench2" / "extra.json").read_text())
    assert set(extra["task_s"]) >= {"seed0/loop/activead", "seed0/full", "seed0/gamma/0.8"}
    assert len(extra["calls"]) == 1 and extra["wall_s"] == extra["calls"][0]["wall_s"] > 0
    first = json.loads((out / "extra.json").read_text())  # two calls: the run and its resume
    assert len(first["calls"]) == 2 and first["wall_s"] == pytest.approx(sum(c["wall_s"] for c in first["calls"]), abs=0.11)
    # --report-only trains nothing; on a partial folder it says what is missing
    part = tmp_path / "partial"
    part.mkdir()
    df[df.strategy != "vaal"].to_parquet(part / "results.parquet", index=False)
    r4 = cli("bench", "--preset", "quick", "--planner", "ego-mlp", "--dataroot", root, "--version", VERSION,
             "--out", str(part), "--report-only")
    assert r4.returncode == 0 and "[bench]" not in r4.stdout and "incomplete" in r4.stdout, r4.stderr[-2000:]
    assert "**Partial**" in (part / "REPORT.md").read_text() and not (part / "runs").exists()


@pytest.mark.parametrize("args,message", [
    (["curate", "--budget", "1.5", "--out", "x.json"], "--budget must be in (0, 1], got 1.5"),
    (["bench", "--preset", "huge", "--out", "b"], "--preset must be one of quick, full, paper, got 'huge'"),
    (["bench", "--preset", "quick", "--jobs", "0", "--out", "b"], "--jobs must be >= 1, got 0"),
    (["loop", "--schedule", "0.1,abc", "--out", "r"], "--schedule must be comma-separated fractions"),
])
def test_bad_arguments_give_one_line(root, tmp_path, args, message):
    args = [str(tmp_path / a) if a in ("x.json", "b", "r") else a for a in args]
    r = cli(*args, "--dataroot", root, "--version", VERSION)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(tmp_path) == []  # nothing written
