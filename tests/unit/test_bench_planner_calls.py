"""bench/planner.py records what each call ran on: a call that writes appends its environment to
the JSON's "calls" and tags its rows with the call's index; a resumed call that writes nothing
appends nothing; a malformed "calls" is one line naming the file."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]


def _run(out: Path, planners: str, budgets: str = "1.0") -> subprocess.CompletedProcess:
    env = {**os.environ, "ACTIVEAD_TORCH_THREADS": "1", "MKL_CBWR": "AVX2"}
    return subprocess.run([sys.executable, str(ROOT / "bench" / "planner.py"), "--builder", "--out", str(out),
                           "--planners", planners, "--budgets", budgets, "--seeds", "0", "--eval-splits", "val"],
                          capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)


def test_each_call_that_writes_records_its_environment_and_tags_its_rows(tmp_path):
    out = tmp_path / "p.json"
    assert _run(out, "constant-velocity").returncode == 0
    first = json.loads(out.read_text())
    assert len(first["calls"]) == 1 and [r["call"] for r in first["rows"]] == [0]
    env = first["calls"][0]["environment"]
    assert env["cpu"]["env"]["MKL_CBWR"] == "AVX2" and env["cpu"]["env"]["ACTIVEAD_TORCH_THREADS"] == "1"
    assert len(env["pool_tables_sha256"]) == 64 and first["calls"][0]["started"].endswith("+00:00")
    assert _run(out, "constant-velocity").returncode == 0         # nothing new to train: no call recorded
    assert json.loads(out.read_text()) == first
    assert _run(out, "constant-velocity", "1.0,0.5").returncode == 0
    data = json.loads(out.read_text())
    assert len(data["calls"]) == 2 and data["calls"][0] == first["calls"][0]
    assert {r["budget"]: r["call"] for r in data["rows"]} == {1.0: 0, 0.5: 1}


@pytest.mark.parametrize("field, value", [("calls", 3), ("calls", {"a": 1}), ("curve", "x"), ("rows", None)])
def test_a_malformed_results_file_is_one_line_naming_it(tmp_path, field, value):
    from curation.errors import ActiveADError
    from tests.builder import bench_script
    P = bench_script("planner")
    out = tmp_path / "p.json"
    out.write_text(json.dumps({"rows": [], "curve": [], field: value}))
    with pytest.raises(ActiveADError, match=f"field '{field}' is not a list") as e:
        P.read_results(str(out))
    assert str(out) in str(e.value) and "\n" not in str(e.value)
    assert P.read_results(str(tmp_path / "none.json")) == {"rows": [], "curve": [], "calls": []}
