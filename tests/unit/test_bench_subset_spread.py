"""bench/subset_spread.py: the split of a round's spread into the subset's and the training's part."""

import sys
from pathlib import Path

import numpy as np
import pytest

from curation.errors import ActiveADError
from tests.builder import bench_script


def _mod():
    sys.path.insert(0, str(Path(__file__).parents[2] / "bench"))    # it imports a sibling script
    return bench_script("subset_spread")


def _rows(x_val, x_test, budget=0.3):
    return [{"subset_seed": 100 + s, "seed": k, "budget": budget, "eval_split": sp, "L2_avg": float(x[s, k]),
             "col_avg": float(x[s, k])} for sp, x in (("val", x_val), ("test", x_test))
            for s in range(x.shape[0]) for k in range(x.shape[1])]


def test_components_by_hand():
    m = _mod()
    x = np.array([[1.0, 3.0], [5.0, 7.0], [9.0, 11.0]])      # seed 1 = seed 0 + 2 for every subset: no noise
    c = m.components(x)
    assert c["noise_sd"] == 0.0 and c["seed_sd"] == pytest.approx(np.sqrt(2.0))   # var of seed means 5, 7
    assert c["train_sd"] == pytest.approx(np.sqrt(2.0))
    assert c["subset_sd"] == pytest.approx(4.0)                                    # var of subset means 2, 6, 10
    y = np.array([[0.0, 2.0], [2.0, 0.0], [1.0, 1.0]])      # no shared seed part; residuals ±1, ±1, 0
    c = m.components(y)
    assert c["noise_sd"] == pytest.approx(np.sqrt(2.0)) and c["seed_sd"] == 0.0   # Σe² = 4 over (3−1)(2−1)
    assert c["subset_sd"] == 0.0                                                   # floored


def test_a_shared_seed_effect_does_not_hide_a_subset_effect():
    # the one-way split counted seed 1's shared offset as training noise and took it off the subsets' spread
    m = _mod()
    rng = np.random.default_rng(3)
    x = rng.normal(0, 1.0, (40, 1)) + np.array([[0.0, 4.0]]) + rng.normal(0, 0.2, (40, 2))
    c = m.components(x)
    assert 0.7 < c["subset_sd"] < 1.4 and c["noise_sd"] == pytest.approx(0.2, rel=0.3)
    assert c["seed_sd"] == pytest.approx(np.sqrt(8.0), rel=0.1)                     # var of (0, 4) = 8
    s = m.summary(_rows(x, x + rng.normal(0, 0.2, (40, 2))))["0.3/L2_avg"]
    assert s["val"]["seed_diff"] == pytest.approx(4.0, abs=0.15)
    assert s["r_within"] < 0.9       # the shared offset alone would make the runs' deviations agree (r near 1)


def test_a_real_subset_effect_is_found_and_pure_training_noise_is_not():
    m = _mod()
    rng = np.random.default_rng(0)
    effect = rng.normal(0, 1.0, (40, 1))
    strong = effect + rng.normal(0, 0.2, (40, 3))
    s = m.summary(_rows(strong, effect + rng.normal(0, 0.2, (40, 3))))["0.3/L2_avg"]
    assert 0.7 < s["val"]["subset_sd"] < 1.4 and s["val"]["train_sd"] == pytest.approx(0.2, rel=0.2)
    assert s["r_val_test"] > 0.9 and abs(s["r_within"]) < 0.3
    assert s["val"]["subset_sd_hi"] >= s["val"]["subset_sd"]
    assert s["val"]["subset_p"] < 0.001                           # 40 subsets with a real effect
    noise = rng.normal(0, 1.0, (40, 3))
    t = m.summary(_rows(noise, noise + rng.normal(0, 0.1, (40, 3))))["0.3/L2_avg"]
    assert t["val"]["subset_sd"] < 0.35 and t["val"]["subset_sd_hi"] < 0.6
    assert t["val"]["subset_p"] > 0.01
    assert t["r_within"] > 0.9                                     # the same runs on both splits


def test_too_few_subsets_is_one_line():
    m = _mod()
    with pytest.raises(ActiveADError, match="need >= 2 subsets"):
        m.summary(_rows(np.ones((1, 2)), np.ones((1, 2))))


def test_seed_lists_and_ranges():
    m = _mod()
    assert m.parse_seeds("1000-1003,7") == [1000, 1001, 1002, 1003, 7]
    for bad in ("abc", "5-2", "1-x", "-3", ""):
        with pytest.raises(ActiveADError, match="--seeds: "):
            m.parse_seeds(bad, "--seeds")


@pytest.mark.parametrize("argv, message", [
    (["--budget", "1.5"], "--budget must be in \\(0, 1\\), got 1.5"),
    (["--subsets", "10-x"], "--subsets: '10-x' is not a seed"),
    (["--gamma", "0.5"], "--gamma goes with --sampler ego-diversity"),
    (["--sampler", "ego-diversity"], "--gamma goes with --sampler ego-diversity"),
    (["--sampler", "ego-diversity", "--gamma", "-1"], "--gamma must be a finite number >= 0, got -1.0"),
])
def test_bad_flags_are_one_line_before_any_pool_is_read(monkeypatch, tmp_path, argv, message):
    m = _mod()
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", str(tmp_path / "s.json"),
                                      "--dataroot", str(tmp_path / "no-such-pool"), *argv])
    with pytest.raises(ActiveADError, match=message):
        m.main()
    assert not (tmp_path / "s.json").exists()


def _arm(sampler, gamma, means, noise=0.0, seeds=2):
    """Rows of one arm: subset s has mean means[s] on both splits, runs ± noise about it."""
    return [{"sampler": sampler, "gamma": gamma, "subset_seed": s, "seed": k, "budget": 0.1, "eval_split": sp,
             "L2_avg": means[s] + noise * (-1) ** k, "col_avg": means[s]}
            for sp in ("val", "test") for s in range(len(means)) for k in range(seeds)]


def test_compare_by_hand():
    m = _mod()
    arms = {"ego-diversity γ=0.5": _arm("ego-diversity", 0.5, [1.0, 3.0], noise=0.5),
            "random": _arm("random", None, [2.0, 2.0, 5.0])}
    c = m.compare(arms, "ego-diversity γ=0.5")["val/L2_avg"]
    ref, rnd = c["ego-diversity γ=0.5"], c["random"]
    assert ref["mean"] == 2.0 and ref["se"] == pytest.approx(np.sqrt(2.0) / np.sqrt(2))   # sd of (1, 3) / sqrt 2
    assert ref["diff"] == 0.0 and ref["subsets"] == 2 and ref["runs"] == 4
    assert rnd["mean"] == 3.0 and rnd["se"] == pytest.approx(np.sqrt(3.0) / np.sqrt(3))
    assert rnd["diff"] == 1.0 and rnd["diff_2se"] == pytest.approx(2 * np.hypot(1.0, 1.0))
    assert rnd["ratio"] == pytest.approx(1.5)


def test_compare_wants_the_same_training_seeds_in_every_arm():
    m = _mod()
    arms = {"random": _arm("random", None, [1.0, 2.0], seeds=2), "ego-diversity γ=1": _arm("ego-diversity", 1.0, [1.0, 2.0], seeds=3)}
    with pytest.raises(ActiveADError, match="--compare: the arms hold other training seeds"):
        m.compare(arms, "random")


def test_one_arm_per_file(tmp_path):
    m = _mod()
    with pytest.raises(ActiveADError, match="x.json: rows of 2 samplers/gammas"):
        m.arm_of(_arm("random", None, [1.0, 2.0]) + _arm("ego-diversity", 1.0, [1.0, 2.0]), "x.json")
    assert m.arm_of(_arm("ego-diversity", 0.8, [1.0, 2.0]), "x.json") == "ego-diversity γ=0.8"
    assert m.arm_of([{k: v for k, v in r.items() if k not in ("sampler", "gamma")}
                     for r in _arm("random", None, [1.0])], "old.json") == "random"    # files from before the flag


def test_a_file_of_another_arm_is_refused_before_any_pool_is_read(monkeypatch, tmp_path):
    m = _mod()
    out = tmp_path / "s.json"
    m.pb.write_results(str(out), {"rows": _arm("random", None, [1.0, 2.0])})
    before = out.read_bytes()
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", str(out), "--dataroot", str(tmp_path / "none"),
                                      "--sampler", "ego-diversity", "--gamma", "1"])
    with pytest.raises(ActiveADError, match="holds another sampler or gamma's rows"):
        m.main()
    assert out.read_bytes() == before


def test_compare_cli_joins_files_and_checks_the_reference(monkeypatch, tmp_path, capsys):
    m = _mod()
    a, b1, b2 = (str(tmp_path / n) for n in ("a.json", "b1.json", "b2.json"))
    m.pb.write_results(a, {"rows": _arm("ego-diversity", 0.5, [1.0, 1.2])})
    rows = _arm("random", None, [2.0, 2.2, 2.1, 2.3])
    m.pb.write_results(b1, {"rows": [r for r in rows if r["subset_seed"] < 2]})
    m.pb.write_results(b2, {"rows": [r for r in rows if r["subset_seed"] >= 2]})
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", a, "--compare", f"{a},{b1}+{b2}",
                                      "--reference", a, "--summary-out", str(tmp_path / "c.json")])
    m.main()
    out = capsys.readouterr().out
    assert "random" in out and "4 subsets, 8 runs" in out and "beyond 2 se" in out
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", a, "--compare", a, "--reference", b1])
    with pytest.raises(ActiveADError, match="--reference must be one of --compare's files"):
        m.main()


def test_compare_refuses_an_arm_of_one_subset_and_two_files_of_one_arm(monkeypatch, tmp_path):
    m = _mod()
    with pytest.raises(ActiveADError, match="--compare: arm random has 1 subset\\(s\\) on val, want >= 2"):
        m.compare({"random": _arm("random", None, [1.0])}, "random")
    a, b = str(tmp_path / "a.json"), str(tmp_path / "b.json")
    for p in (a, b):
        m.pb.write_results(p, {"rows": _arm("random", None, [1.0, 2.0])})
    monkeypatch.setattr(sys, "argv", ["subset_spread.py", "--out", a, "--compare", f"{a},{b}", "--reference", a])
    with pytest.raises(ActiveADError, match="--compare: two files hold the same arm"):
        m.main()
