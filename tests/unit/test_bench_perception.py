"""The benchmark's perception rows (detection AP, motion minADE / minFDE / MR) and the report's
appendix table: from a tiny benchmark on the fixture pool, and filled by `bench --report-only`
from the rounds' checkpoints when a round kept no perception metrics."""

from __future__ import annotations

import functools
import glob
import json
import os
import shutil

import numpy as np
import pandas as pd
import pytest

from curation.benchmark import APPENDIX, PERCEPTION, Benchmark, Preset
from curation.errors import ActiveADError
from curation.loop import PERCEPTION_FILE
from curation.metrics_perception import perception_metrics, perception_summary, read_perception
from curation.oracle import Oracle
from model.lidar_bev import LidarBEVPlanner

EPOCHS = 1
PRESET = Preset(budgets=(0.34, 0.67), seeds=(0,), planner="lidar-bev", planner_params={"epochs": EPOCHS},
                strategies=("random",), gammas=(), eval_splits=("val",))
factory = functools.partial(LidarBEVPlanner, epochs=EPOCHS, min_steps=0, batch_size=8)


@pytest.fixture(scope="module")
def bench(pool, tmp_path_factory):
    """A finished tiny benchmark (random at 1 and 2 of the 3 train clips, the 100 % planner)."""
    out = str(tmp_path_factory.mktemp("bench"))
    b = Benchmark(pool, out, PRESET, factory, progress=False, log=lambda *_: None)
    b.run()
    return out


def _planning(df):
    p = df[df.evaluation != PERCEPTION].reset_index(drop=True)
    return p.astype({"strategy": object, "eval_split": object, "evaluation": object, "metric": object})


def test_every_round_and_the_full_planner_get_perception_rows(pool, bench):
    df = pd.read_parquet(os.path.join(bench, "results.parquet"))
    per = df[df.evaluation == PERCEPTION]
    cells = set(zip(per.strategy, per.budget, per.seed, per.eval_split, strict=True))
    assert cells == {("random", 0.34, 0, "val"), ("random", 0.67, 0, "val"), ("full", 1.0, 0, "val")}
    for cell in cells:
        sub = per[(per.strategy == cell[0]) & (per.budget == cell[1])]
        assert set(APPENDIX) <= set(sub.metric), cell
        assert sub.value.map(np.isfinite).all() and sub.metric.is_unique
        v = sub.set_index("metric").value
        assert 0 <= v["mAP"] <= 1 and 0 <= v["MR"] <= 1 and v["minFDE"] >= 0 and v["frames"] == 45
    # the rows are the metrics of the round's own planner, re-predicted here from its checkpoint
    val = pool.split("val")
    labels = Oracle(pool, free_splits=("val",)).labels(val.clip_ids)
    ckpt = os.path.join(bench, "cache", "full", "seed0", "planner.ckpt")
    want = perception_summary(perception_metrics(factory().load(ckpt).predict(val, val.clip_ids), labels))
    got = per[per.strategy == "full"].set_index("metric").value.to_dict()
    assert got.keys() == want.keys()
    np.testing.assert_allclose([got[k] for k in want], list(want.values()), rtol=1e-6, atol=1e-9)
    # each round cache keeps its metrics as JSON beside the plans
    stored = glob.glob(os.path.join(bench, "cache", "*", PERCEPTION_FILE.format(split="val")))
    assert len(stored) == 2 and all(os.path.exists(os.path.join(os.path.dirname(p), "plans_val.npz")) for p in stored)


def test_report_only_refills_the_rows_from_the_checkpoints(dataset, pool, bench, tmp_path):
    from typer.testing import CliRunner

    import curation.cli  # noqa: F401  (registers the commands)
    from curation.cli.app import app

    root, version, _ = dataset
    out = str(tmp_path / "old")
    shutil.copytree(bench, out)
    before = pd.read_parquet(os.path.join(out, "results.parquet"))
    # a benchmark of an older version: no perception rows, no perception metrics kept in the rounds
    before[before.evaluation != PERCEPTION].to_parquet(os.path.join(out, "results.parquet"), index=False)
    for p in glob.glob(os.path.join(out, "cache", "**", "perception_*.json"), recursive=True):
        os.remove(p)
    os.remove(os.path.join(out, "cache", "full", "seed0", "planner.ckpt"))   # a 100 % run without a checkpoint
    args = ["bench", "--out", out, "--preset", "quick", "--strategies", "random", "--budgets", "0.34,0.67",
            "--seeds", "0", "--eval-split", "val", "--planner", "lidar-bev", "--epochs", str(EPOCHS),
            "--dataroot", root, "--version", version, "--report-only"]
    r = CliRunner().invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert r.output.count("re-predicting val") == 2 and "[bench] start" not in r.output   # nothing trained
    after = pd.read_parquet(os.path.join(out, "results.parquet"))
    pd.testing.assert_frame_equal(_planning(after), _planning(before))            # planning rows untouched
    key = ["strategy", "budget", "seed", "eval_split", "metric"]
    old = before[(before.evaluation == PERCEPTION) & (before.strategy != "full")].sort_values(key)
    new = after[after.evaluation == PERCEPTION].sort_values(key)
    assert set(new.strategy) == {"random"}                                       # full has nothing to re-predict
    assert list(new.metric) == list(old.metric)
    np.testing.assert_allclose(new.value.to_numpy(), old.value.to_numpy(), rtol=1e-6, atol=1e-9)
    assert len(glob.glob(os.path.join(out, "cache", "*", "perception_val.json"))) == 2   # stored for next time
    report = open(os.path.join(out, "REPORT.md")).read()
    assert "# Appendix: perception and prediction" in report
    table = report.split("## Appendix: perception and prediction per strategy × budget [val]")[1]
    assert "| strategy | budget | " + " | ".join(APPENDIX) + " |" in table
    assert "| random | 34% |" in table and "| random | 67% |" in table and "| full | 100% |" not in table
    # a second call finds every row: nothing re-predicted, the same results
    r = CliRunner().invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0 and "re-predicting" not in r.output
    pd.testing.assert_frame_equal(pd.read_parquet(os.path.join(out, "results.parquet")), after)


def test_report_of_the_tiny_benchmark_has_the_appendix_with_the_full_row(bench):
    from curation.benchmark import write_report
    df = pd.read_parquet(os.path.join(bench, "results.parquet"))
    text = open(write_report(bench, df, {}, PRESET, "header")).read()
    table = text.split("per strategy × budget [val]")[1]
    assert "| random | 34% |" in table and "| full | 100% |" in table
    row = next(line for line in table.splitlines() if line.startswith("| full | 100% |"))
    mean_ap = df[(df.strategy == "full") & (df.evaluation == PERCEPTION) & (df.metric == "mAP")].value.iloc[0]
    assert row.split(" | ")[2] == f"{mean_ap:.3f}"
    # the planning tables leave the perception rows out
    assert "metric `perception`" not in text and text.count("\n# Appendix") == 1


def test_a_broken_stored_perception_file_is_one_line_naming_file_and_field(tmp_path, bench):
    src = glob.glob(os.path.join(bench, "cache", "*", "perception_val.json"))[0]
    res = read_perception(src)
    assert perception_summary(res)["frames"] == 45
    bad = dict(res, detection={**res["detection"], "mAP": "high"})
    path = str(tmp_path / "perception_val.json")
    with open(path, "w") as f:
        json.dump(bad, f)
    with pytest.raises(ActiveADError, match=r"perception_val.json: field 'detection.mAP' is 'high', not a number"):
        read_perception(path)
    del bad["motion"]
    with open(path, "w") as f:
        json.dump(bad, f)
    with pytest.raises(ActiveADError, match=r"field 'detection.mAP'|field 'motion' is missing"):
        read_perception(path)
    with open(path, "w") as f:
        f.write("[1, 2")
    with pytest.raises(ActiveADError, match="perception_val.json"):
        read_perception(path)
