"""How many random labels is a strategy's selection worth? Its random-equivalent budget.

    .venv/bin/python bench/label_efficiency.py bench/results/2026-12-22/random-curve \
        bench/results/2026-12-22/paper --strategies activead,activead-plus,plus-no-criteria,plus-reducible \
        --out bench/results/2026-12-22/random-curve/label-efficiency.json

The random learning curve is random's seed-mean L2 avg (VAD's metric) at every budget the folders
hold, with the 100 % planner at 1.0, made non-increasing (pool-adjacent-violators) and read by
linear interpolation. A strategy's equivalent budget at budget b is where that curve reaches its
seed-mean L2; its label efficiency is that over b (1.0: as good as random). The same reading gives
the random budget that the issue's targets ask for: L2 ≤ 0.97 × random's at b, and L2 within 2 %
of the 100 % planner's. Rows of several folders are pooled; a row present in two folders must
hold the same value there (the same code and seed give the same bytes). Prints one table per
eval split; ``--out`` writes ``{"curve": {split: [[budget, L2, fitted L2], ..]}, "rows": [...]}``.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from curation.errors import ActiveADError


def non_increasing(y: np.ndarray) -> np.ndarray:
    """The least-squares non-increasing fit of ``y`` ((n,), equal weights; pool-adjacent-violators)."""
    blocks: list[list[float]] = []  # [mean, count]
    for v in np.asarray(y, dtype=np.float64):
        blocks.append([float(v), 1.0])
        while len(blocks) > 1 and blocks[-2][0] < blocks[-1][0]:
            m2, c2 = blocks.pop()
            m1, c1 = blocks.pop()
            blocks.append([(m1 * c1 + m2 * c2) / (c1 + c2), c1 + c2])
    return np.concatenate([np.full(int(c), m) for m, c in blocks])


def equivalent_budget(budgets: np.ndarray, l2: np.ndarray, value: float) -> float:
    """The smallest budget at which the curve (``budgets`` ascending (n,), fractions; ``l2`` (n,), m,
    made non-increasing) reaches ``value`` (m), by linear interpolation between its points. NaN when
    ``value`` lies above the curve's first point (worse than its smallest budget) or below its last."""
    b = np.asarray(budgets, dtype=np.float64)
    if b.ndim != 1 or b.shape != np.shape(l2) or len(b) < 1 or np.any(np.diff(b) <= 0):
        raise ValueError(f"equivalent_budget: budgets {b.tolist()} must ascend, one per L2 value")
    y = non_increasing(np.asarray(l2, dtype=np.float64))
    reached = np.flatnonzero(y <= value)
    if len(reached) == 0 or (reached[0] == 0 and value > y[0]):
        return float("nan")
    i = int(reached[0])
    if i == 0 or y[i] == value:
        return float(b[i])
    return float(b[i - 1] + (y[i - 1] - value) / (y[i - 1] - y[i]) * (b[i] - b[i - 1]))


def pooled(folders) -> pd.DataFrame:
    """The folders' results.parquet rows, duplicates (same keys) dropped after checking they agree."""
    from curation.benchmark import KEYS, read_results
    try:
        rows = read_results(folders)
    except ActiveADError as e:
        raise ActiveADError(f"{e}") from None
    rows["budget"] = rows.budget.astype(float).round(6)
    values = rows.groupby(KEYS).value  # max and min skip NaN; a group of NaN only spreads 0
    spread = (values.max() - values.min()).fillna(0.0)
    if (spread > 1e-12).any():
        raise ActiveADError(f"rows differ between folders, first {spread[spread > 1e-12].index[0]}")
    return rows.drop_duplicates(KEYS).reset_index(drop=True)


def l2_rows(rows: pd.DataFrame, split: str) -> pd.DataFrame:
    """The rows of VAD's L2 avg on ``split``."""
    return rows[(rows.eval_split == split) & (rows.evaluation == "vad") & (rows.metric == "L2_avg")]


def curve(rows: pd.DataFrame, split: str) -> tuple[np.ndarray, np.ndarray]:
    """Random's budgets (ascending) and seed-mean L2 avg on ``split``, with the 100 % planner at 1.0."""
    r = l2_rows(rows, split)
    pts = r[r.strategy == "random"].groupby("budget").value.mean()
    full = r[r.strategy == "full"].value
    if len(full):
        pts.loc[1.0] = full.mean()
    pts = pts.sort_index()
    if not len(pts):
        raise ActiveADError(f"no random or 100 % rows (vad, L2_avg) on split '{split}'")
    return pts.index.to_numpy(dtype=np.float64), pts.to_numpy(dtype=np.float64)


def efficiency_rows(rows: pd.DataFrame, strategies, budgets, split: str, b: np.ndarray, y: np.ndarray) -> list[dict]:
    """Per strategy and budget on ``split``: its seed-mean L2 avg and the budget at which random's
    curve (``b``, ``y`` from :func:`curve`) reaches it, with the targets' equivalent budgets."""
    r = l2_rows(rows, split)
    full = float(y[-1]) if len(b) and b[-1] == 1.0 else float("nan")
    out = []
    for s in ("random", *strategies):
        for bud in budgets:
            v = r[(r.strategy == s) & np.isclose(r.budget, bud)].value
            if not len(v):
                continue
            base = float(r[(r.strategy == "random") & np.isclose(r.budget, bud)].value.mean())
            eq = equivalent_budget(b, y, float(v.mean()))
            out.append({"eval_split": split, "strategy": s, "budget": bud, "seeds": len(v), "L2_avg": float(v.mean()),
                        "equivalent_budget": eq, "efficiency": eq / bud,
                        "target_0.97_random": equivalent_budget(b, y, 0.97 * base),
                        "target_1.02_full": equivalent_budget(b, y, 1.02 * full)})
    return out


def _pct(x: float) -> str:
    return "outside the curve" if not np.isfinite(x) else f"{100 * x:.0f} %"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", help="benchmark folders (each with results.parquet)")
    ap.add_argument("--strategies", default="", help="comma-separated strategies besides random")
    ap.add_argument("--budgets", default="0.2,0.3")
    ap.add_argument("--splits", default="val,test")
    ap.add_argument("--out", default=None, help="JSON file to write (atomically)")
    args = ap.parse_args(argv)
    from curation.benchmark import parse_fractions, require_rows
    from curation.io import atomic_write_json
    budgets = parse_fractions(args.budgets, "--budgets")  # the arguments before the folders are read
    strategies = [s for s in args.strategies.split(",") if s]
    rows = pooled(args.folders)
    require_rows(rows, ", ".join(args.folders), strategy=strategies, split=args.splits.split(","))
    result = {"curve": {}, "rows": []}
    for split in args.splits.split(","):
        b, y = curve(rows, split)
        fit = non_increasing(y)
        result["curve"][split] = [[float(x), float(v), float(f)] for x, v, f in zip(b, y, fit)]
        print(f"\n{split}: random's curve (seed-mean L2 avg, m; the fit read where it differs): "
              + ", ".join(f"{100 * x:.0f} % {v:.3f}" + (f" ({f:.3f})" if f != v else "")
                          for x, v, f in zip(b, y, fit)))
        print("| strategy | budget | seeds | L2 avg (m) | random-equivalent budget | efficiency |")
        print("|---|---|---|---|---|---|")
        er = efficiency_rows(rows, strategies, budgets, split, b, y)
        for e in er:
            print(f"| {e['strategy']} | {100 * e['budget']:.0f} % | {e['seeds']} | {e['L2_avg']:.3f} | "
                  f"{_pct(e['equivalent_budget'])} | {e['efficiency']:.2f} |")
        for bud in budgets:
            t = next((e for e in er if e["strategy"] == "random" and e["budget"] == bud), None)
            if t:
                print(f"targets at {100 * bud:.0f} %: 0.97 × random's L2 is random at {_pct(t['target_0.97_random'])}; "
                      f"1.02 × the 100 % planner's is random at {_pct(t['target_1.02_full'])}")
        result["rows"] += er
    if args.out:
        atomic_write_json(args.out, result, indent=1)
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/label_efficiency.py")
