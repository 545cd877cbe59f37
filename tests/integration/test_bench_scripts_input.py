"""Bad input to the bench/ scripts: one line on stderr, `bench/<name>.py: error: ...`, exit 2, never a
traceback and never a silent empty answer (an audit found tracebacks, exit 1 and exit 0 with an empty
table for these)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
RECORD = "bench/results/2026-12-24/paper-prior"  # a committed benchmark folder


@pytest.fixture(scope="module")
def junk(tmp_path_factory):
    d = tmp_path_factory.mktemp("junk")
    (d / "bad.json").write_text("{not json")
    (d / "rows.json").write_text('{"rows": 3}')
    (d / "bench").mkdir()
    (d / "bench" / "results.parquet").write_bytes(b"not a parquet file")
    return d


CASES = [
    ("planner", ["--out", "{d}/absent.json", "--table"], "{d}/absent.json: results file not found"),
    ("planner", ["--out", "{d}/bad.json", "--table"], "{d}/bad.json: malformed JSON"),
    ("planner", ["--out", "{d}/rows.json", "--table"], "{d}/rows.json: field 'rows' is not a list"),
    ("planner", ["--out", "{d}/p.json", "--budgets", "abc"], "--budgets: 'abc' is not comma-separated float values"),
    ("planner", ["--out", "{d}/p.json", "--budgets", "7"], "--budgets: 7 is not a fraction in (0, 1]"),
    ("planner", ["--out", "{d}/p.json", "--planners", "bogus"], "--planners: unknown 'bogus'"),
    ("planner", ["--out", "{d}/p.json", "--eval-splits", "bogus"], "--eval-splits: unknown split 'bogus'"),
    ("planner", ["--out", "{d}/p.json", "--history-step", "-0.5"], "--history-step: -0.5 is not a number of seconds"),
    ("planner", ["--out", "{d}/p.json", "--history-step", "nan"], "--history-step: nan is not a number of seconds"),
    ("paired", ["{d}/bench", "--strategies", "activead"], "{d}/bench/results.parquet: not a readable parquet file"),
    ("paired", [RECORD, "--strategies", "nope"], "no rows of strategy 'nope'"),
    ("paired", [RECORD, "--strategies", "activead", "--baseline", "nope"], "no rows of strategy 'nope'"),
    ("paired", [RECORD, "--strategies", "activead", "--splits", "holdout"], "no rows of split 'holdout'"),
    ("label_efficiency", ["{d}/absent"], "{d}/absent/results.parquet: file not found"),
    ("label_efficiency", [RECORD, "--strategies", "nope"], "no rows of strategy 'nope'"),
    ("label_efficiency", [RECORD, "--budgets", "abc"], "--budgets must be comma-separated fractions"),
    ("subset_spread", ["--out", "{d}/absent.json", "--summary"], "{d}/absent.json: results file not found"),
    ("subset_spread", ["--out", "{d}/bad.json", "--summary"], "{d}/bad.json: malformed JSON"),
    ("subset_spread", ["--out", "{d}/s.json", "--budget", "2"], "--budget must be in (0, 1), got 2.0"),
    ("selection_mix", ["{d}/absent"], "{d}/absent: no runs/ folder"),
    ("selection", ["--only", "bogus"], "--only: unknown part 'bogus'"),
    ("similar", ["--clips", "0"], "--clips 0 must be >= 1"),
    ("headroom", ["--out", "{d}/h.json", "--models", "bogus"], "--models: unknown model 'bogus'"),
]


@pytest.mark.parametrize("name, args, message", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input_to_a_bench_script_is_one_line(junk, name, args, message):
    p = subprocess.run([sys.executable, f"bench/{name}.py", *[a.format(d=junk) for a in args]], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith(f"bench/{name}.py: error: ") and message.format(d=junk) in p.stderr, p.stderr


def test_a_closed_pipe_ends_a_bench_script_quietly():
    """`bench/paired.py ... | head` printed Python's BrokenPipeError traceback; now exit 1, no traceback."""
    p = subprocess.Popen([sys.executable, "bench/paired.py", RECORD, "--strategies", "activead"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()                         # the reader is gone before the first line is written
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 1 and "Traceback" not in err and "BrokenPipe" not in err, err
