"""bench/label_efficiency.py: the random-equivalent budget, by hand and by property."""


import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import ActiveADError
from tests.builder import bench_script

LE = bench_script("label_efficiency")


def test_non_increasing_pools_violators_by_hand():
    assert LE.non_increasing(np.array([3.0, 1.0, 2.0, 0.5])).tolist() == [3.0, 1.5, 1.5, 0.5]
    assert LE.non_increasing(np.array([1.0, 2.0, 3.0])).tolist() == [2.0, 2.0, 2.0]


def test_equivalent_budget_by_hand():
    b, y = np.array([0.1, 0.3, 1.0]), np.array([0.8, 0.7, 0.6])
    assert LE.equivalent_budget(b, y, 0.75) == pytest.approx(0.2)
    assert LE.equivalent_budget(b, y, 0.7) == pytest.approx(0.3)
    assert LE.equivalent_budget(b, y, 0.65) == pytest.approx(0.65)
    assert np.isnan(LE.equivalent_budget(b, y, 0.81)) and np.isnan(LE.equivalent_budget(b, y, 0.59))
    with pytest.raises(ValueError, match="must ascend"):
        LE.equivalent_budget(np.array([0.3, 0.1]), np.array([0.7, 0.8]), 0.75)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 5.0), min_size=1, max_size=12), st.floats(0.0, 5.0), st.floats(0.0, 5.0))
def test_the_fit_is_non_increasing_keeps_the_mean_and_the_reading_is_monotone(y, v1, v2):
    y = np.array(y)
    fit = LE.non_increasing(y)
    assert np.all(np.diff(fit) <= 1e-12) and fit.sum() == pytest.approx(y.sum())
    b = np.linspace(0.1, 1.0, len(y))
    lo, hi = sorted((v1, v2))
    e_lo, e_hi = LE.equivalent_budget(b, y, lo), LE.equivalent_budget(b, y, hi)
    if np.isfinite(e_lo) and np.isfinite(e_hi):  # a lower L2 never needs fewer random labels
        assert e_lo >= e_hi - 1e-12 and b[0] <= e_hi and e_lo <= b[-1]


def _rows(strategy, budget, values, split="val"):
    return [{"strategy": strategy, "budget": budget, "seed": s, "eval_split": split, "evaluation": "vad",
             "metric": "L2_avg", "value": v} for s, v in enumerate(values)]


def test_table_folders_and_targets(tmp_path, capsys):
    a, c = tmp_path / "curve", tmp_path / "other"
    a.mkdir(), c.mkdir()
    pd.DataFrame(_rows("random", 0.1, [0.8, 0.8]) + _rows("random", 0.3, [0.7, 0.7]) + _rows("full", 1.0, [0.6, 0.6])
                 ).to_parquet(a / "results.parquet")
    pd.DataFrame(_rows("random", 0.3, [0.7, 0.7]) + _rows("x", 0.3, [0.64, 0.66])).to_parquet(c / "results.parquet")
    LE.main([str(a), str(c), "--strategies", "x", "--budgets", "0.3", "--splits", "val", "--out", str(tmp_path / "e.json")])
    out = capsys.readouterr().out
    assert "| x | 30 % | 2 | 0.650 | 65 % | 2.17 |" in out and "| random | 30 % | 2 | 0.700 | 30 % | 1.00 |" in out
    # 0.97 × 0.7 = 0.679: random at 0.3 + 0.021 / 0.1 × 0.7; 1.02 × 0.6 = 0.612: at 0.3 + 0.088 / 0.1 × 0.7
    assert "0.97 × random's L2 is random at 45 %" in out and "the 100 % planner's is random at 92 %" in out
    bad = tmp_path / "bad"
    bad.mkdir()
    pd.DataFrame(_rows("random", 0.3, [0.7, 0.71])).to_parquet(bad / "results.parquet")
    with pytest.raises(ActiveADError, match="rows differ between folders"):
        LE.main([str(a), str(bad), "--splits", "val"])


def test_a_split_without_random_rows_is_one_line(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    pd.DataFrame(_rows("x", 0.3, [0.7])).to_parquet(a / "results.parquet")
    with pytest.raises(ActiveADError, match="no random or 100 % rows .* on split 'val'"):
        LE.main([str(a), "--splits", "val"])
    with pytest.raises(ActiveADError, match=r".*nowhere/results.parquet: file not found"):
        LE.main([str(a), str(tmp_path / "nowhere"), "--splits", "val"])
