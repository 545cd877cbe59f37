"""bench/inference.py and bench/velocity.py run end to end on a saved motion-bev checkpoint."""

import json
from pathlib import Path

import pytest

from curation.oracle import Oracle
from curation.planner import get_planner
from tests.builder import bench_script


@pytest.fixture(scope="module")
def checkpoint(pool, tmp_path_factory):
    train = list(pool.split("train").clip_ids)[:2]
    path = str(tmp_path_factory.mktemp("ckpt") / "m.pt")
    get_planner("motion-bev", epochs=1, width=8).fit(pool, train, Oracle(pool), seed=0).save(path)
    return path


def test_inference_prints_and_writes_each_warm_run(checkpoint, pool, dataset, tmp_path, capsys):
    root, version, _ = dataset
    out = tmp_path / "inf.json"
    assert bench_script("inference").main(["--checkpoints", checkpoint, "--splits", "val", "--repeats", "2",
                                      "--dataroot", root, "--version", version, "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    val = pool.split("val")
    n_val = get_planner("motion-bev").load(checkpoint).predict(val, val.clip_ids).n_frames
    assert row["planner"] == "motion-bev" and row["split"] == "val" and row["frames"] == n_val > 0
    assert len(row["fps"]) == 2 and min(row["fps"]) <= row["median_fps"] <= max(row["fps"])
    assert "median" in capsys.readouterr().out


def test_inference_rejects_no_repeats(checkpoint):
    with pytest.raises(SystemExit):
        bench_script("inference").main(["--checkpoints", checkpoint, "--repeats", "0"])


def test_velocity_reports_the_head_beside_the_still_baseline(checkpoint, dataset, tmp_path):
    root, version, _ = dataset
    out = tmp_path / "vel.json"
    bench_script("velocity").main(["--checkpoint", checkpoint, "--split", "val", "--score", "0.0", "--match", "100",
                              "--dataroot", root, "--version", version, "--out", str(out)])
    res = json.loads(out.read_text())
    assert res["agents"] > 0 and {"still", "mode", "head"} <= set(res)
    assert res["config"]["planner"] == "motion-bev"


@pytest.mark.parametrize("script,flag", [("velocity", "--checkpoint"), ("inference", "--checkpoints")])
def test_a_missing_checkpoint_is_one_line(script, flag, tmp_path):
    """A bench script reports a domain error as the CLI does: one line on stderr, exit 2."""
    import subprocess
    import sys
    path = Path(__file__).parents[2] / "bench" / f"{script}.py"
    r = subprocess.run([sys.executable, str(path), flag, str(tmp_path / "nope.ckpt")], capture_output=True,
                       text=True)
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"bench/{script}.py: error: {tmp_path / 'nope.ckpt'}: checkpoint not found\n"
