"""The planner benchmark as data: every planner × budget × seed, evaluated on val and test.

    .venv/bin/python bench/planner.py --out bench/results/2026-12-16/planner.json          # everything
    .venv/bin/python bench/planner.py --out P.json --planners ego-mlp,agent-bev --budgets 1.0 --seeds 0
    .venv/bin/python bench/planner.py --out P.json --curve-budgets 0.1,1.0 --curve-steps 250,500,1000,2000
    .venv/bin/python bench/planner.py --builder --out /tmp/p.json --epochs 1                # tests/builder.py's pool

Planners (``--planners``): constant-velocity, ego-mlp, lidar-bev, agent-bev, motion-bev, and
lidar-bev-nolabels / lidar-bev-prior-nolabels / agent-bev-nolabels / motion-bev-nolabels (trained with the plan loss only, ``labels: false``: no boxes or agent futures
revealed), and lidar-bev-free (``plan_unlabeled: true``: the plan loss also on the unlabeled train
clips, whose recorded trajectories cost nothing; boxes only for the budget's clips), and
lidar-bev-prior (``ego_prior: true``: the plan head's ego branch fitted first as the ego-status MLP
and frozen), and map-bev / map-bev-nolabels (``map_plan: true``: the plan head also reads the map's
drivable area ahead, ``curation.pool.maps.road_strip``), and map-bev-prior (both).
Budgets are fractions of the train split: 1.0 is every clip, below it a random choice of
round(b · n) clips (``random_selection`` with the row's seed). Each (planner, budget, seed) trains
once (fit seed = seed) and is evaluated on every ``--eval-splits`` split; the JSON
``{"rows": [{"planner", "labels", "budget", "seed", "eval_split", "L2_1s", ..., "L2_avg", "col_1s",
..., "col_avg", "colrot_avg", "frames", "train_s", "steps", "infer_fps", "min_steps"}], "curve": [...]}``
is rewritten atomically after every training, and rows already in it are skipped (run it in parts,
or again after an interruption). ``--curve-*`` trains agent-bev for exactly N optimiser steps
(``min_steps`` = N, one epoch) per budget and records val L2 / collision against N under "curve":
the measurement behind agent-bev's ``min_steps`` floor. ``--history-step S`` gives the learned
planners ``history_step_s = S`` (their BEV's history planes from the sweeps between key frames, on a
pool that has them: ``pool build-sim --sweeps``); rows record it and are keyed by it. ``--save-dir``
writes each trained planner's checkpoint (for ``bench/velocity.py``). Each call that writes a row
or a curve point appends ``{"started", "environment"}`` to the JSON's "calls" (the environment of
``curation.benchmark.environment``: packages, CPU, the pool's digests; the same code, pool and
seed train to other numbers on another CPU's kernels, bench/results/2026-12-25/numeric-env) and
tags its rows and curve points with that call's index, "call". Prints each training's time and
inference frames/s, and at the end the table.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from curation.errors import ActiveADError  # noqa: E402

# name -> (registered planner, extra planner parameters)
VARIANTS = {
    "constant-velocity": ("constant-velocity", {}),
    "ego-mlp": ("ego-mlp", {}),
    "lidar-bev": ("lidar-bev", {}),
    "agent-bev": ("agent-bev", {}),
    "agent-bev-nolabels": ("agent-bev", {"labels": False}),
    "lidar-bev-nolabels": ("lidar-bev", {"labels": False}),
    "lidar-bev-free": ("lidar-bev", {"plan_unlabeled": True}),
    "lidar-bev-prior": ("lidar-bev-prior", {}),
    "lidar-bev-prior-nolabels": ("lidar-bev-prior", {"labels": False}),
    "motion-bev": ("motion-bev", {}),
    "motion-bev-nolabels": ("motion-bev", {"labels": False}),
    "map-bev": ("map-bev", {}),
    "map-bev-nolabels": ("map-bev", {"labels": False}),
    "map-bev-prior": ("map-bev-prior", {}),
}
LEARNED_EPOCHS = ("lidar-bev", "lidar-bev-prior", "agent-bev", "motion-bev", "map-bev", "map-bev-prior")    # the planners --epochs applies to
METRICS = [f"{m}_{h}" for m in ("L2", "col") for h in ("1s", "2s", "3s", "avg")]


def parse_list(text: str, kind=str, flag: str = "a list") -> list:
    """'a,b' -> [kind(a), kind(b)]; a value that is not a ``kind`` is a one-line error naming ``flag``."""
    try:
        return [kind(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ActiveADError(f"{flag}: {text!r} is not comma-separated {kind.__name__} values") from None


def parse_budgets(text: str, flag: str = "--budgets") -> list[float]:
    """Fractions of the train split, each in (0, 1], in the order given."""
    vals = parse_list(text, float, flag)
    bad = [v for v in vals if not 0 < v <= 1]
    if bad:
        raise ActiveADError(f"{flag}: {bad[0]:g} is not a fraction in (0, 1]")
    return vals


def read_results(path: str, missing_ok: bool = True) -> dict:
    """The results JSON ({"rows": [...], "curve": [...], "calls": [...]}); a missing file is empty when
    ``missing_ok`` (a run starts it), else, like a malformed one, a one-line error naming it."""
    if missing_ok and not os.path.exists(path):
        return {"rows": [], "curve": [], "calls": []}
    from curation.pool.jsontable import load_json

    data = load_json(path, "results file")
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise ActiveADError(f"{path}: field 'rows' is not a list")
    for field in ("curve", "calls"):                 # optional: absent from older files
        if not isinstance(data.setdefault(field, []), list):
            raise ActiveADError(f"{path}: field '{field}' is not a list")
    return data


def start_call(data: dict, pool) -> int:
    """Append this call's ``curation.benchmark.call_record`` to ``data["calls"]``; its index."""
    from curation.benchmark import call_record
    data["calls"].append(call_record(pool))
    return len(data["calls"]) - 1


def write_results(path: str, data: dict) -> None:
    from curation.pool.writer import atomic_write_json
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write_json(path, data, indent=1)


def train_ids(train, budget: float, seed: int) -> list[str]:
    from curation.loop import budgets
    from curation.select.diversity import random_selection
    if budget >= 1.0:
        return list(train.clip_ids)
    n = budgets(len(train), [budget])[0]
    return random_selection(train, n, seed=seed).ids


def metric_row(res: dict) -> dict:
    row = {f"{m}_{h}": res["L2" if m == "L2" else "collision"][h] for m in ("L2", "col") for h in ("1s", "2s", "3s", "avg")}
    row["colrot_avg"] = res["collision_rotated"]["avg"]
    row["frames"] = res["frames"]
    return row


def run_one(pool, name: str, budget: float, seed: int, splits: list[str], args, extra: dict | None = None,
            ids: list[str] | None = None):
    """Train one variant and evaluate it: (list of rows, fitted). ``ids``: the labeled train clips
    (default :func:`train_ids` with the row's seed)."""
    from curation.metrics import evaluate
    from curation.oracle import Oracle
    from curation.planner import get_planner

    reg, params = VARIANTS[name]
    params = {**params, **(extra or {})}
    if reg in LEARNED_EPOCHS and args.epochs:
        params.setdefault("epochs", args.epochs)
    if reg in LEARNED_EPOCHS and args.min_steps is not None:
        params.setdefault("min_steps", args.min_steps)
    if reg in LEARNED_EPOCHS and getattr(args, "history_step", None):
        params.setdefault("history_step_s", args.history_step)
    if reg != "constant-velocity" and args.device:
        params["device"] = args.device
    planner = get_planner(reg, **params)
    train = pool.split("train")
    ids = train_ids(train, budget, seed) if ids is None else list(ids)
    oracle = Oracle(pool)
    t0 = time.perf_counter()
    fit_kw = {"progress": True} if reg != "constant-velocity" else {}
    fitted = planner.fit(train, ids, oracle, seed, **fit_kw)
    train_s = time.perf_counter() - t0
    hist = getattr(fitted, "history", [])
    cfg = getattr(fitted, "config", None)
    labels = bool(getattr(cfg, "labels", False)) if reg in LEARNED_EPOCHS else False
    rows = []
    for sp_name in splits:
        sp = pool.split(sp_name)
        t0 = time.perf_counter()
        o = fitted.predict(sp, sp.clip_ids)
        dt = time.perf_counter() - t0
        res = evaluate(sp, o, Oracle(pool).labels(sp.clip_ids))
        rows.append({"planner": reg, "labels": labels, "plan_unlabeled": bool(getattr(cfg, "plan_unlabeled", False)),
                     "budget": float(budget), "seed": int(seed),
                     "eval_split": sp_name, **metric_row(res), "train_s": round(train_s, 1),
                     "steps": int(hist[-1]["steps"]) if hist and "steps" in hist[-1] else None,
                     "infer_fps": round(o.n_frames / max(dt, 1e-9), 1), "clips": len(ids), "paid": oracle.cost,
                     "min_steps": getattr(cfg, "min_steps", None), "epochs": getattr(cfg, "epochs", None),
                     "history_step_s": float(getattr(cfg, "history_step_s", 0.0))})
    return rows, fitted


def row_key(r: dict) -> tuple:
    return (r["planner"], bool(r["labels"]), bool(r.get("plan_unlabeled", False)), float(r["budget"]),
            int(r["seed"]), r["eval_split"], float(r.get("history_step_s", 0.0)))


def print_table(rows: list[dict]) -> None:
    print(f"{'planner':<20}{'labels':>7}{'budget':>7}{'seed':>5}{'split':>6}" + "".join(f"{m:>8}" for m in METRICS)
          + f"{'train s':>9}{'fps':>8}")
    for r in sorted(rows, key=lambda r: (r["eval_split"], -r["budget"], r["planner"], not r["labels"], r["seed"])):
        name = r["planner"] + ("+free" if r.get("plan_unlabeled") else "")
        print(f"{name:<20}{str(r['labels']):>7}{r['budget']:>7.2f}{r['seed']:>5}{r['eval_split']:>6}"
              + "".join(f"{r[m]:>8.3f}" for m in METRICS) + f"{r['train_s']:>9.1f}{r['infer_fps']:>8.0f}")


def markdown_table(rows: list[dict]) -> str:
    """The rows as a README table, mean over the seeds present (their count in column n)."""
    import numpy as np
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["eval_split"], -r["budget"], r["planner"], not r["labels"],
                           bool(r.get("plan_unlabeled", False))), []).append(r)
    out = ["| split | planner | labels | free trajectories | budget | n | " + " | ".join(METRICS) + " | train s | infer frames/s |",
           "|---|---|---|---|---|---|" + "---|" * (len(METRICS) + 2)]
    for key in sorted(groups):
        g = groups[key]
        r = g[0]
        cells = [f"{np.mean([x[m] for x in g]):.3f}" for m in METRICS]
        out.append(f"| {r['eval_split']} | {r['planner']} | {str(r['labels']).lower()} | "
                   f"{str(bool(r.get('plan_unlabeled', False))).lower()} | {r['budget']:.0%} | {len(g)} | "
                   + " | ".join(cells) + f" | {np.mean([x['train_s'] for x in g]):.0f} | "
                   f"{np.mean([x['infer_fps'] for x in g]):,.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="results JSON (read first: rows in it are skipped)")
    ap.add_argument("--dataroot")
    ap.add_argument("--version")
    ap.add_argument("--builder", action="store_true", help="use tests/builder.py's dataset")
    ap.add_argument("--builder-scenes", type=int, default=0, help="random scenes added to the builder's six")
    ap.add_argument("--planners", default=",".join(VARIANTS), help=f"subset of {','.join(VARIANTS)}")
    ap.add_argument("--budgets", default="1.0,0.1,0.3", help="fractions of the train split")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--eval-splits", default="val,test")
    ap.add_argument("--epochs", type=int, help="lidar-bev / agent-bev epochs (default: each planner's)")
    ap.add_argument("--min-steps", type=int, help="lidar-bev / agent-bev optimiser-step floor (default: each planner's)")
    ap.add_argument("--history-step", type=float, help="lidar-bev / motion-bev: the BEV's history planes show the "
                    "LiDAR sweeps nearest to t - k x this many s (a pool with sweeps between its key frames)")
    ap.add_argument("--save-dir", help="write each trained planner's checkpoint here "
                    "(<planner>-b<budget>-s<seed>[-h<history step>].ckpt; for bench/velocity.py)")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), help="planner device (default: auto)")
    ap.add_argument("--curve-budgets", default="", help="learning curve: budgets to train agent-bev at")
    ap.add_argument("--curve-steps", default="", help="learning curve: optimiser steps per training")
    ap.add_argument("--table", action="store_true", help="print the JSON's rows as a markdown table and exit")
    ap.add_argument("--curve-planner", default="agent-bev", choices=tuple(VARIANTS)[2:])
    args = ap.parse_args()
    if args.table:
        print(markdown_table(read_results(args.out, missing_ok=False)["rows"]))
        return
    unknown = [p for p in parse_list(args.planners) if p not in VARIANTS]
    if unknown:  # every argument is checked before the pool is read
        raise ActiveADError(f"--planners: unknown {unknown[0]!r} (one of {', '.join(VARIANTS)})")
    budgets, seeds = parse_budgets(args.budgets), parse_list(args.seeds, int, "--seeds")
    curve_budgets, steps = parse_budgets(args.curve_budgets, "--curve-budgets"), parse_list(args.curve_steps, int,
                                                                                         "--curve-steps")
    bad = [s for s in parse_list(args.eval_splits) if s not in ("val", "test")]
    if bad:
        raise ActiveADError(f"--eval-splits: unknown split {bad[0]!r} (val, test)")
    if args.history_step is not None and not 0 <= args.history_step <= 10:
        raise ActiveADError(f"--history-step: {args.history_step:g} is not a number of seconds in [0, 10]")

    import torch

    from curation.pool import load_pool
    from model.common import set_threads

    if args.builder:
        from tests.builder import VERSION, build_dataset
        root = tempfile.mkdtemp(prefix="activead-builder-")
        atexit.register(shutil.rmtree, root, True)  # the fixture pool is this run's only
        os.environ.setdefault("ACTIVEAD_HOME", os.path.join(root, "home"))
        build_dataset(root, extra_scenes=args.builder_scenes)
        args.dataroot, args.version = root, VERSION
    pool = load_pool(args.dataroot, args.version)
    present = set(pool.clips["split"].dropna())
    splits = [s for s in parse_list(args.eval_splits) if s in present]      # the builder's pool has no test split
    print(f"pool {pool.source.dataroot} ({pool.source.version}): " + ", ".join(
        f"{s} {len(pool.split(s))} clips / {len(pool.split(s).frames)} frames" for s in ("train", *splits))
        + f"; torch {torch.__version__}, {set_threads()} thread(s)", flush=True)
    data = read_results(args.out)
    have = {row_key(r) for r in data["rows"]}
    call = None                                    # this call's index in data["calls"], once it writes

    def tag(items: list[dict]) -> list[dict]:
        nonlocal call
        if call is None:
            call = start_call(data, pool)
        return [{**x, "call": call} for x in items]

    for budget in budgets:
        for name in parse_list(args.planners):
            reg, params = VARIANTS[name]
            labels = reg in LEARNED_EPOCHS and params.get("labels", True)
            free = bool(params.get("plan_unlabeled", False))
            step = float(args.history_step or 0.0) if reg in LEARNED_EPOCHS else 0.0
            for seed in seeds:
                if all((reg, labels, free, budget, seed, s, step) in have for s in splits):
                    continue
                rows, fitted = run_one(pool, name, budget, seed, splits, args)
                rows = tag(rows)
                if args.save_dir and hasattr(fitted, "save"):
                    os.makedirs(args.save_dir, exist_ok=True)
                    fitted.save(os.path.join(args.save_dir, f"{name}-b{budget:g}-s{seed}"
                                             + (f"-h{step:g}" if step else "") + ".ckpt"))
                data["rows"] = [r for r in data["rows"] if row_key(r) not in {row_key(x) for x in rows}] + rows
                have |= {row_key(r) for r in rows}
                write_results(args.out, data)
                r = rows[0]
                print(f"{name} budget {budget:g} seed {seed}: trained on {r['clips']} clips in {r['train_s']:.1f} s"
                      f" ({r['steps']} steps), inference {r['infer_fps']:.0f} frames/s; "
                      + ", ".join(f"{x['eval_split']} L2 {x['L2_avg']:.3f} m col {x['col_avg']:.3f} %" for x in rows),
                      flush=True)

    for budget in curve_budgets:
        for n in steps:
            key = (args.curve_planner, budget, 0, n)
            if any((c["planner"], c["budget"], c["seed"], c["steps"]) == key for c in data["curve"]):
                continue
            rows, fitted = run_one(pool, args.curve_planner, budget, 0, ["val"], args,
                                   extra={"epochs": 1, "min_steps": n})
            r = rows[0]
            data["curve"] += tag([{"planner": args.curve_planner, "budget": budget, "seed": 0, "steps": r["steps"],
                                   "eval_split": "val", "L2_avg": r["L2_avg"], "col_avg": r["col_avg"],
                                   "train_s": r["train_s"]}])
            write_results(args.out, data)
            print(f"curve {args.curve_planner} budget {budget:g}: {r['steps']} steps in {r['train_s']:.1f} s -> "
                  f"val L2 avg {r['L2_avg']:.3f} m, col avg {r['col_avg']:.3f} %", flush=True)
    if data["rows"]:
        print()
        print_table(data["rows"])


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/planner.py")
