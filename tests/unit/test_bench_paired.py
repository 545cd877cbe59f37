"""bench/paired.py: the seed-paired comparison against a baseline, by hand."""


import pandas as pd
import pytest

from curation.errors import ActiveADError
from tests.builder import bench_script


def _rows(strategy, budget, l2, col):
    return [{"strategy": strategy, "budget": budget, "seed": s, "eval_split": "val", "evaluation": "vad",
             "metric": m, "value": v} for s, (a, c) in enumerate(zip(l2, col, strict=True))
            for m, v in (("L2_avg", a), ("col_avg", c))]


def test_ratio_paired_difference_and_two_sigma_by_hand(tmp_path, capsys):
    res = pd.DataFrame(_rows("random", 0.2, [1.0, 2.0, 3.0], [1.0, 1.0, 1.0])
                       + _rows("x", 0.2, [0.9, 1.8, 3.0], [0.5, 1.0, 1.5]) + _rows("full", 1.0, [0.5, 0.5, 0.5], [0, 0, 0]))
    t = bench_script("paired").paired_table(res, ["x"], budgets=(0.2,), split="val").iloc[0]
    assert t["n"] == 3 and t["L2_avg"] == pytest.approx(1.9) and t["L2_avg/base"] == pytest.approx(0.95)
    assert t["L2_avg_diff"] == pytest.approx(-0.1)                      # diffs -0.1, -0.2, 0
    assert t["L2_avg_2sigma"] == pytest.approx(2 * 0.1)                 # their std is 0.1
    assert t["col_avg_diff"] == pytest.approx(0.0) and t["col_avg_2sigma"] == pytest.approx(2 * 0.5)
    assert t["L2/100%"] == pytest.approx(1.9 / 0.5)
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        res.to_parquet(tmp_path / name / "results.parquet")
    with pytest.raises(ActiveADError, match="is in more than one folder"):
        bench_script("paired").main([str(tmp_path / "a"), str(tmp_path / "b"), "--strategies", "x"])
    bench_script("paired").main([str(tmp_path / "a"), "--strategies", "x", "--budgets", "0.2", "--splits", "val"])
    assert "val, against random" in capsys.readouterr().out


def test_a_folder_without_results_is_one_line_naming_the_file(tmp_path):
    with pytest.raises(ActiveADError, match=r"nowhere/results\.parquet: file not found$"):
        bench_script("paired").main([str(tmp_path / "nowhere"), "--strategies", "x"])


def test_table2_is_the_mean_and_population_std_over_the_pooled_seeds():
    res = pd.DataFrame(_rows("random", 0.1, [1.0, 3.0], [0.5, 1.5]) + _rows("x", 0.1, [2.0, 2.0], [1.0, 1.0])
                       + _rows("full", 1.0, [0.5, 0.5], [0.2, 0.2]))
    lines = bench_script("paired").table2(res, ["random", "x", "absent"], budgets=(0.1,), split="val").split("\n")
    assert lines[0] == "| strategy | 10 % |"
    assert lines[2] == "| random | 2.000 ± 1.000 / 1.00 ± 0.50 |"            # ddof 0, as REPORT.md
    assert lines[3] == "| x | 2.000 ± 0.000 / 1.00 ± 0.00 |"
    assert lines[4] == "| absent |  |" and lines[5] == "| 100 % | 0.500 ± 0.000 / 0.20 ± 0.00 |"
