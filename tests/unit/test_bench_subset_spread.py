"""bench/subset_spread.py: the split of a round's spread into the subset's and the training's part."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest


def _mod():
    path = Path(__file__).parents[2] / "bench" / "subset_spread.py"
    sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location("subset_spread", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(x_val, x_test, budget=0.3):
    return [{"subset_seed": 100 + s, "seed": k, "budget": budget, "eval_split": sp, "L2_avg": float(x[s, k]),
             "col_avg": float(x[s, k])} for sp, x in (("val", x_val), ("test", x_test))
            for s in range(x.shape[0]) for k in range(x.shape[1])]


def test_components_by_hand():
    m = _mod()
    x = np.array([[1.0, 3.0], [5.0, 7.0], [9.0, 11.0]])      # within var 2 each, subset means 2, 6, 10
    c = m.components(x)
    assert c["train_sd"] == pytest.approx(np.sqrt(2.0))
    assert c["subset_sd"] == pytest.approx(np.sqrt(16.0 - 2.0 / 2))
    assert m.components(np.array([[0.0, 2.0], [1.0, 1.0]]))["subset_sd"] == 0.0   # floored


def test_a_real_subset_effect_is_found_and_pure_training_noise_is_not():
    m = _mod()
    rng = np.random.default_rng(0)
    effect = rng.normal(0, 1.0, (40, 1))
    strong = effect + rng.normal(0, 0.2, (40, 3))
    s = m.summary(_rows(strong, effect + rng.normal(0, 0.2, (40, 3))))["0.3/L2_avg"]
    assert 0.7 < s["val"]["subset_sd"] < 1.4 and s["val"]["train_sd"] == pytest.approx(0.2, rel=0.2)
    assert s["r_val_test"] > 0.9 and abs(s["r_within"]) < 0.3
    assert s["val"]["subset_sd_hi"] >= s["val"]["subset_sd"]
    noise = rng.normal(0, 1.0, (40, 3))
    t = m.summary(_rows(noise, noise + rng.normal(0, 0.1, (40, 3))))["0.3/L2_avg"]
    assert t["val"]["subset_sd"] < 0.35 and t["val"]["subset_sd_hi"] < 0.6
    assert t["r_within"] > 0.9                                     # the same runs on both splits


def test_too_few_subsets_is_one_line():
    m = _mod()
    with pytest.raises(SystemExit, match="need >= 2 subsets"):
        m.summary(_rows(np.ones((1, 2)), np.ones((1, 2))))


def test_seed_lists_and_ranges():
    m = _mod()
    assert m.parse_seeds("1000-1003,7") == [1000, 1001, 1002, 1003, 7]
    for bad in ("abc", "5-2", "1-x", "-3", ""):
        with pytest.raises(SystemExit, match="subset_spread: --seeds: "):
            m.parse_seeds(bad, "--seeds")


@pytest.mark.parametrize("argv, message", [
    (["--budget", "1.5"], "--budget must be in \\(0, 1\\), got 1.5"),
    (["--subsets", "10-x"], "--subsets: '10-x' is not a seed"),
])
def test_bad_flags_are_one_line_before_any_pool_is_read(monkeypatch, tmp_path, argv, message):
    m = _mod()
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", str(tmp_path / "s.json"),
                                      "--dataroot", str(tmp_path / "no-such-pool"), *argv])
    with pytest.raises(SystemExit, match=message):
        m.main()
    assert not (tmp_path / "s.json").exists()
