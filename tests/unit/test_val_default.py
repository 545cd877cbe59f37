"""The rule that picks `activead curate`'s default from the val rows (curation.benchmark)."""

import pandas as pd

from curation.benchmark import COLUMNS, val_default, val_ranking


def _rows(ratios: dict[str, tuple[float, float, float, float]]) -> pd.DataFrame:
    """Per strategy (L2 @20 %, col @20 %, L2 @30 %, col @30 %) as ratios to random (L2 0.6 m, col 1 %),
    two seeds each, val and test (test made to disagree, so that reading it would show)."""
    rows = []
    for s, (l2a, ca, l2b, cb) in {"random": (1, 1, 1, 1), **ratios}.items():
        for split, flip in (("val", 1.0), ("test", -1.0)):
            for seed in (0, 1):
                for b, l2, col in ((0.2, l2a, ca), (0.3, l2b, cb)):
                    for m, v in (("L2_avg", 0.6 * (1 + flip * (l2 - 1))), ("col_avg", 1 + flip * (col - 1))):
                        rows.append((s, b, seed, split, "vad", m, v))
    return pd.DataFrame(rows, columns=COLUMNS)


def test_a_lead_on_collision_alone_is_not_a_default():
    r = _rows({"col-only": (1.02, 0.60, 1.01, 0.60), "both": (0.99, 0.95, 0.99, 0.97),
               "half": (0.97, 0.90, 1.01, 0.90)})
    rank = val_ranking(r, ["random", "col-only", "both", "half"])
    assert list(rank.strategy)[:3] == ["col-only", "half", "both"]        # the mean ratio ranks it first
    assert val_default(rank) == "both"                                      # worse L2 at 30 %: "half" is out too


def test_no_strategy_qualifies():
    r = _rows({"worse": (1.01, 0.5, 1.0, 0.5)})
    assert val_default(val_ranking(r, ["random", "worse"])) is None
    assert val_default(val_ranking(r, ["random"])) is None                  # the baseline is never the default
