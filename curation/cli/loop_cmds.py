"""`activead loop`, `activead curate` and `activead bench`."""

from __future__ import annotations

import os
import platform
import time
from typing import Annotated

import typer

from curation import strategies
from curation.cli.app import app
from curation.cli.common import DataRoot, Splits, TauC, Version, nonempty_path, open_pool
from curation.cli.planner_cmds import Device, make_planner, planner_options
from curation.cli.select_cmds import BoxScore, CostConstant, CostCsv, CostFill, ScheduleUnit, loop_cost_fields
from curation.engine.cli import EngineOpt, RayAddressOpt
from curation.errors import ActiveADError
from curation.pool.rules import DEFAULT_TAU_C
from curation.runlock import run_folder_lock

Strategy = Annotated[str, typer.Option("--strategy", help="A registered strategy (`activead strategies`): "
                                                          + ", ".join(strategies.names()))]
Planner = Annotated[str, typer.Option("--planner", help="Registered planner name.")]
Epochs = Annotated[int | None, typer.Option("--epochs", min=1, help="Training epochs per round (planner default if unset).")]
Seed = Annotated[int, typer.Option("--seed", min=0, max=strategies.SEED_MAX)]
Gamma = Annotated[float, typer.Option("--gamma", help="Ego-Diversity exponent γ.")]
Alpha = Annotated[float, typer.Option("--alpha", help="Weight of Soft Collision.")]
Beta = Annotated[float, typer.Option("--beta", help="Weight of Agent Uncertainty.")]
Resume = Annotated[bool, typer.Option("--resume", help="Continue a run in --out from its last finished round.")]
EngineName = EngineOpt
RayAddress = RayAddressOpt
BenchEngine = Annotated[str, typer.Option(
    "--engine", help="Where the benchmark's tasks run: local (this machine, --jobs processes) or ray (one Ray task "
                     "each; a local Ray instance with --jobs CPUs unless --ray-address).")]


def parse_schedule(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ActiveADError(f"--schedule must be comma-separated fractions, got '{text}'") from None
    if not vals:
        raise ActiveADError("--schedule is empty")
    return vals


def sensor_inputs_of(planner):
    """The planner's raw-input rasters for VAAL and ActiveFT's encoder; a planner without its own
    (ego-mlp, constant velocity) borrows the built-in LiDAR planner's BEV when it is installed."""
    fn = getattr(planner, "sensor_inputs", None)
    if callable(fn):
        return fn
    try:
        from curation.planner import get_planner
        fn = getattr(get_planner("lidar-bev"), "sensor_inputs", None)
    except ActiveADError:
        return None
    return fn if callable(fn) else None


def make_engine(engine: str, ray_address: str | None):
    """None for the in-process path, else an engine (``--ray-address`` implies ray)."""
    if engine == "local" and ray_address is None:
        return None
    from curation.engine import engine_from_options
    return engine_from_options(engine, ray_address)


@app.command("loop")
def loop(out: Annotated[str, typer.Option("--out", callback=nonempty_path, help="Run folder (rounds are checkpointed here).")],
         strategy: Strategy = "activead",
         schedule: Annotated[str, typer.Option("--schedule", help="Cumulative budgets, fractions of the train split.")] = "0.1,0.2,0.3",
         seed: Seed = 0, epochs: Epochs = None, planner: Planner = "lidar-bev", gamma: Gamma = 0.5,
         tau_c: TauC = DEFAULT_TAU_C, alpha: Alpha = 1.0, beta: Beta = 1.0, resume: Resume = False,
         dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
         cache: Annotated[str | None, typer.Option("--cache", help="Share trained rounds between runs here.")] = None,
         engine: EngineName = "local", ray_address: RayAddress = None, device: Device = "auto",
         budget_unit: ScheduleUnit = "clips", cost_csv: CostCsv = None, cost_constant: CostConstant = None,
         box_score: BoxScore = None, cost_fill: CostFill = None):
    """Algorithm 1: train from scratch, predict on the unlabeled clips, select, per round."""
    from curation.loop import LoopConfig, run_loop
    cfg = LoopConfig(strategy, schedule=parse_schedule(schedule), seed=seed, gamma=gamma, tau_c=tau_c, alpha=alpha,
                     beta=beta, planner=planner, planner_params=planner_options(epochs),
                     **loop_cost_fields(budget_unit, cost_csv, cost_constant, box_score, cost_fill))  # checked first
    p = make_planner(planner, **planner_options(epochs, device))  # the device is checked before the pool opens
    pool = open_pool(dataroot, version, splits, None, tau_c)
    eng = make_engine(engine, ray_address)
    try:
        res = run_loop(pool, p, cfg, out, resume=resume, cache_dir=cache, sensor_inputs=sensor_inputs_of(p), engine=eng)
    finally:
        if eng is not None:
            eng.close()
    for r in res:
        m = r.metrics
        typer.echo(f"round {r.round}: {r.budget} labeled clips  val L2 avg {m['L2']['avg']:.3f} m  "
                   f"collision avg {m['collision']['avg']:.3f} %  -> {len(r.next_ids)} selected next")
    typer.echo(f"run folder: {os.path.abspath(out)}")


@app.command("curate")
def curate(out: Annotated[str, typer.Option("--out", callback=nonempty_path, help="Manifest of every clip to label (JSON + CSV twin).")],
           budget: Annotated[float, typer.Option("--budget", help="Fraction of the train split to label.")] = 0.3,
           rounds: Annotated[int, typer.Option("--rounds", min=1, help="Selection rounds (the budget in equal steps).")] = 3,
           seed: Seed = 0, epochs: Epochs = None, planner: Planner = "lidar-bev", gamma: Gamma = 0.5,
           tau_c: TauC = DEFAULT_TAU_C, alpha: Alpha = 1.0, beta: Beta = 1.0, resume: Resume = False,
           run_dir: Annotated[str | None, typer.Option("--run-dir", help="Where rounds are checkpointed (default: beside --out).")] = None,
           strategy: Annotated[str | None, typer.Option("--strategy", help="Registered strategy (default: the one that won on val, see `activead strategies`).")] = None,
           dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
           engine: EngineName = "local", ray_address: RayAddress = None, device: Device = "auto",
           budget_unit: ScheduleUnit = "clips", cost_csv: CostCsv = None, cost_constant: CostConstant = None,
           box_score: BoxScore = None, cost_fill: CostFill = None):
    """The main job of a data lead: the selection schedule on the pool (by default the strategy
    that won the benchmark on val), ending in the manifest of every clip to label, with a summary
    of what was chosen and why."""
    from curation import loop as L
    from curation import strategies as S
    chosen = S.get(strategy).name if strategy else S.CURATE_DEFAULT
    why = ("given with --strategy" if strategy else f"the default: {S.CURATE_DEFAULT_WHY}")
    if not 0 < budget <= 1:
        raise ActiveADError(f"--budget must be in (0, 1], got {budget}")
    schedule = tuple(round(budget * (i + 1) / rounds, 6) for i in range(rounds))
    cfg = L.LoopConfig(chosen, schedule=schedule, seed=seed, gamma=gamma, tau_c=tau_c, alpha=alpha, beta=beta,
                       planner=planner, planner_params=planner_options(epochs),
                       **loop_cost_fields(budget_unit, cost_csv, cost_constant, box_score, cost_fill))  # checked first
    p = make_planner(planner, **planner_options(epochs, device))
    pool = open_pool(dataroot, version, splits, None, tau_c)
    n_train = len(pool.split(cfg.train_split))
    n_label = L.budgets(n_train, (budget,))[0]
    if rounds > n_label:  # rounds capped by the clips to label, before anything trains
        raise ActiveADError(f"--rounds {rounds}: the budget {budget:g} of {n_train} {cfg.train_split} clips is "
                            f"{n_label} clip(s), so at most {n_label} round(s)")
    run_dir = run_dir or os.path.splitext(os.path.abspath(out))[0] + ".run"
    eng = make_engine(engine, ray_address)
    try:  # the manifest, its CSV twin and the summary are written as one unit
        _, summary = L.curate(pool, p, cfg, run_dir, out, resume=resume, sensor_inputs=sensor_inputs_of(p), engine=eng,
                              note=f"strategy {chosen}: {why}",
                              summary_path=os.path.splitext(os.path.abspath(out))[0] + ".summary.json",
                              summary_extra={"strategy": {"name": chosen, "why": why}})
    finally:
        if eng is not None:
            eng.close()
    typer.echo(f"strategy: {chosen} ({why})")
    typer.echo(format_summary(summary))
    typer.echo(f"manifest: {os.path.abspath(out)} ({summary['chosen']} clips)")


def format_summary(s: dict) -> str:
    lines = [f"chose {s['chosen']} of {s['pool']} training clips"]
    for col in ("subset", "category"):
        parts = [f"{k} {v['count']} ({100 * v['chosen']:.0f}% vs {100 * v['pool']:.0f}% of the pool)" for k, v in s[col].items()]
        lines.append(f"  {col}: " + ", ".join(parts))
    for r in s["rounds"]:
        t = f"  round {r['round']}: {r['labeled']} labeled"
        if "val_L2_avg" in r:
            t += f", val L2 avg {r['val_L2_avg']:.3f} m, collision avg {r['val_collision_avg']:.3f} %"
        if "criteria" in r:
            t += ", picks vs candidates: " + ", ".join(
                f"{k} {v['picked_mean']:.3g}/{v['candidates_mean']:.3g}" for k, v in r["criteria"].items())
        lines.append(t)
    return "\n".join(lines)


@app.command("bench")
def bench(out: Annotated[str, typer.Option("--out", callback=nonempty_path, help="Benchmark folder (results.parquet, REPORT.md, charts).")],
          preset: Annotated[str, typer.Option("--preset", help="quick, full or paper (curation.benchmark.PRESETS).")] = "quick",
          seeds: Annotated[str | None, typer.Option("--seeds", help="Comma-separated seeds (preset default if unset).")] = None,
          planner: Annotated[str | None, typer.Option("--planner", help="Planner (preset default if unset).")] = None,
          epochs: Epochs = None,
          jobs: Annotated[int, typer.Option("--jobs", help="Tasks run at once, each in its own process with one torch thread.")] = 1,
          report_only: Annotated[bool, typer.Option("--report-only", help="Rebuild REPORT.md and the charts from the results so far; train nothing.")] = False,
          strategies: Annotated[str | None, typer.Option("--strategies", help="Comma-separated strategies (preset default if unset).")] = None,
          budgets_: Annotated[str | None, typer.Option("--budgets", help="Comma-separated budgets, fractions of the train split in (0, 1] (preset default if unset).")] = None,
          gammas: Annotated[str | None, typer.Option("--gammas", help="Comma-separated γ of Table 4's sweep (Ego-Diversity at the first budget), or 'none' (preset default if unset: quick and full 0,0.5,0.8,1; paper none).")] = None,
          eval_split: Annotated[str | None, typer.Option("--eval-split", help="Comma-separated held-out splits to evaluate every round (default: val,test, those the pool has; the first is the loop's primary).")] = None,
          dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
          engine: BenchEngine = "local", ray_address: RayAddress = None, device: Device = "auto",
          budget_unit: ScheduleUnit = "clips", cost_csv: CostCsv = None, cost_constant: CostConstant = None,
          box_score: BoxScore = None, cost_fill: CostFill = None):
    """Every strategy × budget × seed, the 100% planner, the γ sweep; writes results.parquet and REPORT.md."""
    import functools
    from dataclasses import replace

    from curation import benchmark as B
    if preset not in B.PRESETS:
        raise ActiveADError(f"--preset must be one of {', '.join(B.PRESETS)}, got '{preset}'")
    pr = B.PRESETS[preset]
    if seeds:
        pr = replace(pr, seeds=B.parse_seeds(seeds))
    if planner:
        pr = replace(pr, planner=planner)
    if epochs:
        pr = replace(pr, planner_params={**pr.planner_params, "epochs": epochs})
    if strategies:
        pr = replace(pr, strategies=B.parse_strategies(strategies))
    if budgets_:
        pr = replace(pr, budgets=B.parse_fractions(budgets_))
    if gammas is not None:
        pr = replace(pr, gammas=B.parse_gammas(gammas))
    if budget_unit != "clips" or cost_csv or cost_constant or box_score is not None or cost_fill:
        pr = replace(pr, cost=loop_cost_fields(budget_unit, cost_csv, cost_constant, box_score, cost_fill))
    B.check_run_options(jobs, engine, ray_address)  # before the pool opens
    options = {**pr.planner_params, **planner_options(device=device)}  # the planner config of every task
    probe = make_planner(pr.planner, **options)  # a bad --device or planner option: one line, before the pool opens
    pool = open_pool(dataroot, version, splits, None, DEFAULT_TAU_C)
    if eval_split:
        pr = replace(pr, eval_splits=B.parse_eval_splits(eval_split, pool))
    else:  # the preset's splits that the pool has (a pool without a test split is evaluated on val)
        have = set(pool.clips.split.dropna())
        pr = replace(pr, eval_splits=B.parse_eval_splits(",".join(e for e in pr.eval_splits if e in have)
                                                         or ",".join(pr.eval_splits), pool))
    t0 = time.perf_counter()
    b = B.Benchmark(pool, out, pr, functools.partial(make_planner, pr.planner, **options),
                    sensor_inputs=sensor_inputs_of(probe), jobs=jobs, engine=engine, ray_address=ray_address)
    with run_folder_lock(b.out):  # one benchmark at a time in a folder
        if report_only:  # no training; rows of a metric kernel that is missing come from the saved plans
            b.fill_evaluations()
            b.fill_realised()  # benchmarks older than the record: the labeled sets' realised boxes
            results = b.rows
        else:
            results = b.run()
    missing = B.check_complete(results, pr)
    charts = []
    try:
        from curation.viz.charts import metric_budget_chart, result_view, save_png

        # the charts' view: the last eval split (test where there is one) and its headline kernel
        groups = B.result_groups(results, pr.eval_splits[-1:])
        primary = result_view(results, pr.eval_splits[-1], groups[0][1]) if groups else results.iloc[:0]
        for m in ("L2_avg", "col_avg"):
            path = os.path.join(b.out, f"{m}_vs_budget.png")
            sub = primary[primary.strategy.isin(B.TABLE2 + ("full",)) & (primary.metric == m)]
            save_png(metric_budget_chart(sub, m), path)
            charts.append(path)
        if b.extra.get("realised"):  # L2 against the realised boxes labeled (docs/DESIGN.md §11)
            from curation.viz.charts import metric_boxes_chart
            path = os.path.join(b.out, "L2_avg_vs_boxes.png")
            save_png(metric_boxes_chart(B.realised_points(primary, b.extra["realised"]), "L2_avg"), path)
            charts.append(path)
    except ImportError:
        pass
    header = (f"preset `{preset}`, planner `{pr.planner}` {pr.planner_params}, device {device}, seeds {list(pr.seeds)}, "
              f"engine {b.engine}, jobs {jobs}, "
              f"strategies {list(pr.strategies)}, budgets {list(pr.budgets)}, "
              f"{len(b.pool.split('train'))} train clips, evaluated on "
              + " and ".join(f"{len(b.pool.split(e))} {e}" for e in pr.eval_splits) + " clips "
              f"(metric kernels {', '.join(B.EVALUATIONS)}; the headline is the first) of "
              f"`{pool.source.dataroot}` ({pool.source.version}); machine: {platform.node()} "
              f"({os.cpu_count()} CPUs, {platform.processor() or platform.machine()}); wall time this call "
              f"{time.perf_counter() - t0:.0f} s with loading and this report, the runs of all calls "
              f"{b.extra.get('wall_s', 0):.0f} s; the tasks took "
              f"{sum(b.extra.get('task_s', {}).values()) / 3600:.2f} worker-hours.")
    if missing:
        header += (f"\n\n**Partial**: {len(missing)} cells of the preset are missing (first: {missing[0]}). "
                   f"Tasks finished: {len(b.extra.get('task_s', {}))}. Resume with the same command; rows here are not recomputed.")
    report = B.write_report(b.out, results, b.extra, pr, header, charts)
    typer.echo(f"results: {b.results_path}\nreport: {report}")
    if missing and report_only:
        typer.echo(f"the benchmark is incomplete: {len(missing)} missing or non-finite cells, first: {missing[0]}")
    elif missing:
        raise ActiveADError(f"the benchmark is incomplete: {len(missing)} missing or non-finite cells, first: {missing[0]}")
