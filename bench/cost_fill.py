"""Which fill should the planning criteria use under a budget in boxes: score per box (``ratio``) or
score alone (``score``)? Measured with saved planner outputs, no long benchmark (docs/DESIGN.md §11).

From a finished loop run on the default pool (its round-0 labeled set and the round's cached planner
outputs on the unlabeled train clips), for a few budgets in boxes it selects with activead under
both fills and prints, per pick: clips, estimated and realised boxes (the Oracle's count), the
criteria mass bought (Σ of the combined score L), and the val L2 / collision of a cheap planner
(``--planner``, default ego-mlp) trained on the labeled set plus the pick. The budgets are the
estimated boxes of activead's pick of N clips (N = the run's second budget less its first) times
0.5, 1 and 2, so the clips pick at 1× costs the same.

    python bench/cost_fill.py --run RUN_DIR --cache CACHE_DIR [--planner ego-mlp] [--seeds 0,1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="a loop run folder (run.json, rounds/00/state.json)")
    ap.add_argument("--cache", required=True, help="the run's round cache (holds the round-0 unlabeled.npz)")
    ap.add_argument("--planner", default="ego-mlp")
    ap.add_argument("--seeds", default="0,1,2", help="planner seeds of the downstream fit")
    ap.add_argument("--scales", default="0.5,1,2")
    a = ap.parse_args()

    import numpy as np

    from curation import api, strategies
    from curation.cost import Budget, CostModel, select_within_budget
    from curation.loop import ActiveLearningLoop, LoopConfig, fit_seed
    from curation.metrics import evaluate
    from curation.oracle import Oracle
    from curation.outputs import load_outputs
    from curation.planner import get_planner

    with open(os.path.join(a.run, "run.json")) as f:
        run = json.load(f)
    cfg = run["config"]
    cfg = LoopConfig(**{**cfg, "schedule": tuple(cfg["schedule"]),
                        "extra_eval_splits": tuple(cfg.get("extra_eval_splits", ()))})
    pool = api.open_pool(progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        loop = ActiveLearningLoop(pool, None, cfg, tmp, cache_dir=a.cache, progress=False)
    with open(os.path.join(a.run, "rounds", "00", "state.json")) as f:
        labeled = [r["id"] for r in json.load(f)["labeled"]]
    outputs = load_outputs(os.path.join(a.cache, loop.cache_key(0, labeled), "unlabeled.npz"))
    train, val = loop.train, loop.val
    oracle = Oracle(pool)
    n = run["budgets"][1] - run["budgets"][0]
    strat = strategies.get("activead")
    inputs = strategies.Inputs(outputs=outputs)
    seed = fit_seed(cfg.seed, 1)
    clips_pick = strat.select("query", train, n, labeled, None, seed, inputs)
    scores = clips_pick.scores
    model = CostModel("boxes")
    est = model.estimate(train, scores.index, outputs)
    base = float(est[clips_pick.ids].sum())
    val_labels = oracle.labels(val.clip_ids)
    print(f"default pool, run {a.run}: {len(labeled)} labeled, {len(scores)} candidates, planner outputs of "
          f"round 0 ({cfg.planner}); downstream {a.planner}, seeds {a.seeds}")
    print(f"{'pick':<22}{'clips':>6}{'est boxes':>11}{'real boxes':>12}{'Σ score':>9}{'L2 avg':>9}{'col avg':>9}")
    seeds = [int(s) for s in a.seeds.split(",")]

    def report(name, ids):
        oracle.reveal(list(labeled) + list(ids))
        real = int(oracle.box_counts(ids).sum())
        l2, col = [], []
        t = time.perf_counter()
        for s in seeds:
            fitted = get_planner(a.planner).fit(train, list(labeled) + list(ids), oracle, seed=s)
            m = evaluate(val, fitted.predict(val, val.clip_ids), val_labels)
            l2.append(m["L2"]["avg"])
            col.append(m["collision"]["avg"])
        print(f"{name:<22}{len(ids):>6}{int(est[ids].sum()):>11}{real:>12}{scores.loc[ids, 'score'].sum():>9.2f}"
              f"{np.mean(l2):>9.4f}{np.mean(col):>9.3f}   ({time.perf_counter() - t:.0f} s)")

    oracle.reveal(list(scores.index))  # measurement only: how well the estimate tracks the realised boxes
    real_all = oracle.box_counts(list(scores.index)).astype(float)
    rho = float(np.corrcoef(est.rank(), real_all.rank())[0, 1])
    print(f"estimate vs realised boxes over the candidates: Spearman {rho:.3f}, Σ est {int(est.sum())}, "
          f"Σ realised {int(real_all.sum())} (the estimate counts detections scoring >= {model.box_score})")
    oracle = Oracle(pool)
    report(f"clips n={n}", clips_pick.ids)
    for scale in (float(x) for x in a.scales.split(",")):
        b = round(base * scale)
        for fill in ("ratio", "score"):
            sel = select_within_budget(strat, "query", train, Budget(float(b), model, fill), labeled, None, seed,
                                       inputs)
            report(f"{fill} {b} boxes", sel.ids)


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/cost_fill.py")
