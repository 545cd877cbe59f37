"""`activead bench --strategies/--budgets/--eval-split`: bad values get one line, before any work."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from curation.benchmark import (
    PRESETS,
    parse_eval_splits,
    parse_fractions,
    parse_gammas,
    parse_seeds,
    parse_strategies,
)
from curation.errors import ActiveADError


def run_cli(*args):
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args],
                          capture_output=True, text=True)


@pytest.mark.parametrize("flag,value,needle", [
    ("--strategies", "random,nope", "unknown strategy 'nope'"),
    ("--budgets", "0.1,1.5", "(0, 1]"),
    ("--budgets", "0,0.2", "(0, 1]"),
    ("--budgets", "0.3,0.2", "increasing"),
    ("--budgets", "a", "fractions"),
    ("--eval-split", "val,holdout", "unknown or repeated split 'holdout'"),
    ("--eval-split", "train", "unknown or repeated split 'train'"),
    ("--gammas", "0,-0.5", "--gammas must be distinct finite numbers >= 0"),
    ("--gammas", "0.5,0.5", "--gammas must be distinct finite numbers >= 0"),
    ("--gammas", "nan", "--gammas must be distinct finite numbers >= 0"),
    ("--gammas", "0.1234561,0.1234562", "--gammas must be distinct finite numbers >= 0"),  # one run name
    ("--gammas", "half", "--gammas must be comma-separated numbers"),
    ("--seeds", "0,0", "--seeds must be distinct integers"),   # used to train, then break the folder for good
    ("--seeds", "1.5", "--seeds must be comma-separated integers"),
    ("--seeds", "-1", "--seeds must be distinct integers in [0, 4294967295]"),
    ("--seeds", "99999999999999999999999", "--seeds must be distinct integers in [0, 4294967295]"),
])
def test_bad_bench_flags_one_line(dataset, tmp_path, flag, value, needle):
    root, version, _ = dataset
    out = tmp_path / "b"
    r = run_cli("bench", "--preset", "quick", "--dataroot", root, "--version", version, "--out", str(out),
                flag, value)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert needle in r.stderr
    assert not out.exists() or not os.listdir(out)  # nothing trained, nothing written


@pytest.mark.parametrize("args,needle", [
    (["--engine", "bogus"], "--engine must be local or ray, got 'bogus'"),
    (["--jobs", "0"], "--jobs must be >= 1, got 0"),
])
def test_bad_engine_or_jobs_is_refused_before_the_pool_opens(tmp_path, args, needle):
    """A dataroot that does not exist: the engine's error comes first, so it was checked before the pool."""
    r = run_cli("bench", "--dataroot", str(tmp_path / "missing"), "--version", "v1.0-mini", "--out",
                str(tmp_path / "b"), *args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and needle in r.stderr, r.stderr


def test_parse_seeds_keeps_the_order():
    assert parse_seeds("2, 0,1") == (2, 0, 1) and parse_seeds("4294967295") == (4294967295,)


def test_parsers_accept_good_values(pool):
    assert parse_fractions("0.1, 0.2,0.3") == (0.1, 0.2, 0.3)
    assert parse_strategies("random,activead-plus") == ("random", "activead-plus")
    assert parse_gammas("0, 0.5,1") == (0.0, 0.5, 1.0) and parse_gammas("none") == () and parse_gammas("-0") == (0.0,)
    held_out = sorted(set(pool.clips.split.dropna()) - {"train"})
    assert parse_eval_splits(",".join(held_out), pool) == tuple(held_out)
    with pytest.raises(ActiveADError):
        parse_eval_splits("val,val", pool)


def test_paper_preset_holds_plus_and_its_ablations():
    pr = PRESETS["paper"]
    assert {"activead", "activead-plus", "random", "plus-no-criteria"} <= set(pr.strategies)
    assert pr.budgets == (0.1, 0.2, 0.3) and len(pr.seeds) == 3 and pr.eval_splits == ("val", "test")
    assert pr.planner == PRESETS["full"].planner == "lidar-bev-prior" and PRESETS["quick"].planner == "lidar-bev"
