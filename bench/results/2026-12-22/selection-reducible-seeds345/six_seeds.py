"""Seeds 0-5 of random, plus-no-criteria and plus-reducible: the two folders' rows together.

    .venv/bin/python bench/results/2026-12-22/selection-reducible-seeds345/six_seeds.py
"""
import pandas as pd, numpy as np
a = pd.read_parquet("bench/results/2026-12-22/selection-reducible/results.parquet"); b = pd.read_parquet("bench/results/2026-12-22/selection-reducible-seeds345/results.parquet")
d = pd.concat([a, b]); d = d[(d.evaluation == "vad") & d.metric.isin(["L2_avg", "col_avg"])]
S = ["random", "plus-no-criteria", "plus-reducible"]
for split in ("val", "test"):
    print(f"\n{split} (seeds {sorted(b.seed.unique())} + 0-2)")
    full = d[(d.eval_split == split) & (d.strategy == "full") & (d.metric == "L2_avg")].set_index("seed").value
    print(f"  100 %: L2 {full.mean():.3f} ± {full.std():.3f} (n={len(full)})")
    for s in S:
        for bu in (0.2, 0.3):
            row = [f"  {s:17s} {bu:.0%}"]
            for m in ("L2_avg", "col_avg"):
                x = d[(d.eval_split == split) & (d.strategy == s) & (d.budget == bu) & (d.metric == m)].set_index("seed").value
                r = d[(d.eval_split == split) & (d.strategy == "random") & (d.budget == bu) & (d.metric == m)].set_index("seed").value
                diff = (x - r).dropna()
                row.append(f"{m} {x.mean():.3f}±{x.std():.3f} ratio {x.mean()/r.mean():.3f} diff {diff.mean():+.3f} 2σ {2*diff.std():.3f} n={len(diff)}")
            print(" | ".join(row))
