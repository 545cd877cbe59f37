"""`bench --report-only` fills the realised cost of runs recorded before the loop kept it:
from each round's labeled set, exactly what the loop records."""

from __future__ import annotations

import json
import os

import pytest

from curation.benchmark import Benchmark, Preset
from curation.errors import ActiveADError
from model.reference import EgoMLP

PRESET = Preset(budgets=(0.34, 0.67), seeds=(0,), planner="ego-mlp", planner_params={"epochs": 2},
                strategies=("random", "ego-diversity"), gammas=(), eval_splits=("val",))


def _factory():
    return EgoMLP(epochs=2)


def test_fill_realised_equals_what_the_loop_recorded(pool, tmp_path):
    out = str(tmp_path / "bench")
    b = Benchmark(pool, out, PRESET, _factory, progress=False, log=lambda *_: None)
    b.run()
    recorded = json.load(open(os.path.join(out, "extra.json")))["realised"]
    assert set(recorded) == {"random/seed0", "ego-diversity/seed0"}
    assert recorded["random/seed0"]["0.34"]["clips"] == 1 and recorded["random/seed0"]["0.67"]["boxes"] > 0
    # an older benchmark: no record; report-only's fill gives it back, equal, and then adds nothing
    extra = json.load(open(os.path.join(out, "extra.json")))
    extra.pop("realised")
    with open(os.path.join(out, "extra.json"), "w") as f:
        json.dump(extra, f)
    old = Benchmark(pool, out, PRESET, _factory, progress=False, log=lambda *_: None)
    assert old.fill_realised() == 4
    assert json.load(open(os.path.join(out, "extra.json")))["realised"] == recorded
    assert Benchmark(pool, out, PRESET, _factory, progress=False, log=lambda *_: None).fill_realised() == 0


def test_fill_realised_refuses_a_state_naming_a_foreign_clip(pool, tmp_path):
    out = str(tmp_path / "bench")
    Benchmark(pool, out, PRESET, _factory, progress=False, log=lambda *_: None).run()
    extra_path = os.path.join(out, "extra.json")
    extra = json.load(open(extra_path))
    extra.pop("realised")
    with open(extra_path, "w") as f:
        json.dump(extra, f)
    state = os.path.join(out, "runs", "random", "seed0", "rounds", "00", "state.json")
    s = json.load(open(state))
    s["labeled"][0]["id"] = "not-a-clip"
    with open(state, "w") as f:
        json.dump(s, f)
    with pytest.raises(ActiveADError, match=r"state\.json: field 'labeled' names clip 'not-a-clip'"):
        Benchmark(pool, out, PRESET, _factory, progress=False, log=lambda *_: None).fill_realised()
