"""curation.benchmark.rows_at, the report's one grouping of the results, against the boolean mask it replaces."""

import numpy as np
import pandas as pd
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.benchmark import check_complete, rows_at

BUDGETS = [0.1, 0.2, 0.1 + 1e-9, 0.3, float("nan"), 1.0]


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["random", "activead", None]), st.sampled_from(BUDGETS),
                          st.integers(0, 2), st.sampled_from(["L2_avg", "col_avg"])), max_size=40),
       st.sampled_from([0.1, 0.2, 0.3, 0.5]), st.sampled_from(["random", "activead"]), st.integers(0, 2),
       st.sampled_from(["L2_avg", "col_avg"]))
def test_rows_at_equals_the_mask(rows, budget, strategy, seed, metric):
    df = pd.DataFrame(rows, columns=["strategy", "budget", "seed", "metric"])
    df["value"] = np.arange(len(df), dtype=float)
    mask = (df.strategy == strategy) & (df.seed == seed) & np.isclose(df.budget.astype(float), budget) \
        & (df.metric == metric)
    got = rows_at(df, ["strategy", "seed", "metric"])(budget, strategy, seed, metric)
    assert got.dtype == np.int64 and got.tolist() == np.flatnonzero(mask.to_numpy()).tolist()
    by_strategy = rows_at(df, ["strategy"])(budget, strategy)
    assert by_strategy.tolist() == np.flatnonzero(((df.strategy == strategy)
                                                   & np.isclose(df.budget.astype(float), budget)).to_numpy()).tolist()


def test_check_complete_names_missing_repeated_and_nan_rows():
    from dataclasses import replace

    from curation.benchmark import PRESETS
    preset = replace(PRESETS["quick"], strategies=("random",), budgets=(0.1, 0.2), seeds=(0,), eval_splits=("val",))
    rows = [{"strategy": "random", "budget": b, "seed": 0, "eval_split": "val", "evaluation": "vad", "metric": m,
             "value": 0.5} for b in (0.1, 0.2) for m in ("L2_avg", "col_avg", "L2_1s", "L2_3s")]
    df = pd.DataFrame(rows)
    assert check_complete(df, preset) == []
    df.loc[0, "value"] = np.nan                               # random 0.1 L2_avg
    df = pd.concat([df, df.iloc[[5]]], ignore_index=True)     # random 0.2 col_avg twice
    df = df.drop(index=7)                                     # random 0.2 L2_3s missing
    assert check_complete(df, preset) == ["random budget 0.1 seed 0 val L2_avg: [nan]",
                                          "random budget 0.2 seed 0 val col_avg: [0.5, 0.5]",
                                          "random budget 0.2 seed 0 val L2_3s: []"]
