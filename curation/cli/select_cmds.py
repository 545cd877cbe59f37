"""`activead select <strategy>` (one command per registered strategy and alias, options from its
Params), `activead strategies`, `activead score`, `activead manifest verify`: thin adapters over
:mod:`curation.api` and the registry :mod:`curation.strategies`."""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
from typing import Annotated

import typer

from curation import strategies
from curation.cli.app import app, manifest_app, select_app
from curation.cli.common import DataRoot, Split, Splits, TauC, Version, nonempty_path, open_pool
from curation.engine.cli import EngineOpt, RayAddressOpt
from curation.io import dumps
from curation.pool.rules import DEFAULT_TAU_C
from curation.select.criteria import DELTA_D, EPS_A

N = Annotated[int | None, typer.Option("--n", help="Number of clips to select.")]
Fraction = Annotated[float | None, typer.Option("--fraction", help="Select this fraction of the pool's clips instead of --n.")]
Labeled = Annotated[str | None, typer.Option("--labeled", help="Manifest of the previous round: its labeled and selected clips are excluded.")]
Seed = Annotated[int, typer.Option("--seed", min=0, max=strategies.SEED_MAX, help="Random seed (recorded in the manifest; null there for a selection that uses none, such as the criteria's top-n query).")]
Out = Annotated[str, typer.Option("--out", callback=nonempty_path, help="Manifest to write (JSON; a CSV twin is written next to it).")]
Outputs = Annotated[str, typer.Option("--outputs", help="PlannerOutputs file (activead.outputs/v1 .npz).")]
OutputsOpt = Annotated[str | None, typer.Option("--outputs", help="PlannerOutputs file (activead.outputs/v1 .npz), for strategies that read planner outputs or embeddings.")]
Force = Annotated[bool, typer.Option("--force", help="Use a --labeled manifest or --review made on another pool.")]
ReviewOpt = Annotated[str | None, typer.Option("--review", help="Review decisions (activead.review/v1): rejected clips are never selected, approved ones are taken first and count in the budget.")]
AllowFewer = Annotated[bool, typer.Option("--allow-fewer", help="If fewer candidates than the budget remain, take them all.")]
AsJson = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
Alpha = Annotated[float, typer.Option("--alpha", help="Weight α of the soft-collision criterion.")]
Beta = Annotated[float, typer.Option("--beta", help="Weight β of the agent-uncertainty criterion.")]
EpsA = Annotated[float, typer.Option("--eps-a", help="Agent score threshold εa.")]
DeltaD = Annotated[float, typer.Option("--delta-d", help="Distance offset δd (m) of agent uncertainty.")]

BudgetUnit = Annotated[str, typer.Option("--budget-unit", help="Unit of --budget: clips, frames (key frames), boxes (the planner's detections, from --outputs) or cost (--cost-csv or --cost-constant).")]
BudgetOpt = Annotated[float | None, typer.Option("--budget", help="Budget in --budget-unit (instead of --n/--fraction); the selection fills it without exceeding it.")]
CostCsv = Annotated[str | None, typer.Option("--cost-csv", help="CSV of clip_id,cost: each clip's cost, for --budget-unit cost.")]
CostConstant = Annotated[float | None, typer.Option("--cost-constant", help="The same cost for every clip, for --budget-unit cost.")]
BoxScore = Annotated[float | None, typer.Option("--box-score", help="Detections from this score up count as boxes (--budget-unit boxes; default 0.5).")]
CostFill = Annotated[str | None, typer.Option("--cost-fill", help="How the planning criteria fill a cost budget: ratio (score per unit cost, the default) or score (by score, skipping clips that do not fit).")]

ScheduleUnit = Annotated[str, typer.Option("--budget-unit", help="Unit of the budget fractions: clips, or the train split's frames, boxes (the labeled clips' realised boxes plus the planner's estimate for the rest; round 0 in key frames) or cost (--cost-csv or --cost-constant).")]


def loop_cost_fields(budget_unit: str = "clips", cost_csv: str | None = None, cost_constant: float | None = None,
                     box_score: float | None = None, cost_fill: str | None = None) -> dict:
    """The LoopConfig fields of ``--budget-unit`` and its options in ``loop``, ``curate`` and ``bench``
    (none for clips, so a run in clips keeps its identity)."""
    from curation import api

    api.cost_budget(budget_unit, 1.0, cost_csv=cost_csv, cost_constant=cost_constant, box_score=box_score,
                    fill=cost_fill)  # checks the combination
    if budget_unit == "clips":
        return {}
    out = {"budget_unit": budget_unit, "cost_csv": cost_csv and os.path.abspath(cost_csv),
           "cost_constant": cost_constant}
    if box_score is not None:
        out["box_score"] = box_score
    if cost_fill is not None:
        out["cost_fill"] = cost_fill
    return out


SCORE_FIELDS = ("clip_id", "DE", "SC", "AU", "DE_norm", "SC_norm", "AU_norm", "score", "rank")


def _pool(dataroot, version, splits, split, tau_c=DEFAULT_TAU_C):
    return open_pool(dataroot, version, splits, split, tau_c)


def _labeled(pool, labeled: str | None, force: bool) -> tuple[list[str], int]:
    """(labeled ids, this round's number)."""
    from curation import api

    return api.previous_round(pool, labeled, force)


def _print_selection(pool, sel, m, labeled, out, as_json):
    if as_json:
        rec = {"manifest": out, "strategy": m.strategy, "round": m.round, "budget": m.budget, "selected": m.selected}
        if m.cost is not None:  # a budget in frames, boxes or cost
            rec["cost"] = m.cost
        typer.echo(dumps(rec))
        return
    typer.echo(f"{m.strategy}: selected {len(m.selected)} of {len(pool) - len(labeled)} unlabeled clips "
               f"(round {m.round}) -> {out}")
    if m.cost is not None:
        c = m.cost
        typer.echo(f"estimated cost {c['total']:g} of the budget {c['budget']:g} {c['unit']}"
                   + (f" (fill: {c['fill']})" if sel.scores is not None else ""))
    if sel.allocation is not None:
        t = sel.allocation
        typer.echo(f"{'subset':<7}{'cat':<5}{'avail':>7}{'P':>8}{'quota':>7}{'picked':>8}")
        for r in t.itertuples(index=False):
            typer.echo(f"{r.subset:<7}{r.category:<5}{r.available:>7}{r.P:>8.3f}{r.quota:>7}{r.picked:>8}")


# ---------------------------------------------------------------------------- one command per strategy
def _option_of(f: dataclasses.Field) -> tuple[object, object]:
    """(annotation, default) of a Params field as a typer option ``--field-name``."""
    flag = "--" + f.name.replace("_", "-")
    help_ = f.metadata.get("help", "")
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    default = f.default
    if t == "bool":
        return Annotated[bool, typer.Option(f"{flag}/--no-{flag[2:]}", help=help_)], default
    if t.startswith("tuple"):
        return Annotated[str, typer.Option(flag, help=help_ + " (comma-separated)")], ",".join(default)
    py = {"float": float, "int": int, "str": str}[t]
    return Annotated[py, typer.Option(flag, help=help_)], default


def _select_command(strat: strategies.Strategy):
    """The typer command of ``activead select <name>``: common options plus the Params fields."""
    fields = [f for f in dataclasses.fields(strat.params) if not f.metadata.get("init")]
    needs_outputs = bool({"outputs", "embedding"} & set(strat.needs))
    common = [("n", N, None), ("fraction", Fraction, None), ("labeled", Labeled, None), ("seed", Seed, 0),
              ("out", Out, ...),
              ("outputs", Outputs if needs_outputs else OutputsOpt, ... if needs_outputs else None),
              ("force", Force, False), ("allow_fewer", AllowFewer, False), ("review", ReviewOpt, None),
              ("tau_c", TauC, DEFAULT_TAU_C), ("dataroot", DataRoot, None), ("version", Version, None),
              ("splits", Splits, None), ("split", Split, None), ("as_json", AsJson, False),
              ("budget_unit", BudgetUnit, "clips"), ("budget", BudgetOpt, None), ("cost_csv", CostCsv, None),
              ("cost_constant", CostConstant, None), ("box_score", BoxScore, None), ("cost_fill", CostFill, None)]
    if strat.runs_on_engine:
        common += [("engine", EngineOpt, "local"), ("ray_address", RayAddressOpt, None)]
    params = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=ann, default=d)
              for name, ann, d in common]
    for f in fields:
        ann, d = _option_of(f)
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=ann, default=d))

    def command(**kw):
        _run_select(strat, [f.name for f in fields], kw)

    command.__signature__ = inspect.Signature(params)
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = strat.help + (f"  Needs: {', '.join(strat.needs)}." if strat.needs else "")
    command.__name__ = "select_" + "".join(c if c.isalnum() else "_" for c in strat.name)
    return command


def _run_select(strat: strategies.Strategy, param_names: list[str], kw: dict) -> None:
    from curation import api

    pool = _pool(kw["dataroot"], kw["version"], kw["splits"], kw["split"], kw["tau_c"])
    values = {k: kw[k] for k in param_names}
    n, cost = api.cost_budget(kw["budget_unit"], kw["budget"], kw["n"], kw["fraction"], kw["cost_csv"],
                              kw["cost_constant"], kw["box_score"], kw["cost_fill"])
    engine_name, address = kw.get("engine", "local"), kw.get("ray_address")
    if engine_name == "local" and address is None:
        sel, m, lab = api.select_and_write(pool, strat.name, kw["out"], n, kw["fraction"], kw["labeled"],
                                           values, kw["seed"], kw["outputs"], allow_fewer=kw["allow_fewer"],
                                           review=kw["review"], force=kw["force"], cost=cost)
    else:
        from curation.engine import engine_from_options
        with engine_from_options(engine_name, address) as eng:
            sel, m, lab = api.select_and_write(pool, strat.name, kw["out"], n, kw["fraction"],
                                               kw["labeled"], values, kw["seed"], kw["outputs"], engine=eng,
                                               allow_fewer=kw["allow_fewer"], review=kw["review"],
                                               force=kw["force"], cost=cost)
    _print_selection(pool, sel, m, lab, kw["out"], kw["as_json"])


def register_select_commands() -> None:
    """One ``select`` command per registered strategy (its aliases hidden beside it)."""
    have = {c.name for c in select_app.registered_commands}
    for strat in strategies.STRATEGIES.values():
        cmd = _select_command(strat)
        for i, name in enumerate((strat.name, *strat.aliases)):
            if name not in have:
                select_app.command(name, hidden=i > 0, help=cmd.__doc__)(cmd)
                have.add(name)


register_select_commands()


@app.command("strategies")
def list_strategies(as_json: AsJson = False):
    """The registered strategies with their aliases, needs and parameters (defaults)."""
    cat = strategies.catalogue()
    if as_json:
        typer.echo(dumps(cat))
        return
    for s in cat["strategies"]:
        alias = f" (aliases {', '.join(s['aliases'])})" if s["aliases"] else ""
        params = ", ".join(f"{k}={v}" for k, v in s["params"].items()) or "-"
        typer.echo(f"{s['name']}{alias}\n  needs: {', '.join(s['needs']) or 'nothing'}\n  params: {params}")


def _finite(v: float):
    return float(v) if math.isfinite(float(v)) else None


@app.command("score")
def score(outputs: Outputs = ..., alpha: Alpha = 1.0, beta: Beta = 1.0, eps_a: EpsA = EPS_A,
          delta_d: DeltaD = DELTA_D, labeled: Labeled = None, force: Force = False, dataroot: DataRoot = None,
          version: Version = None, splits: Splits = None, split: Split = None, as_json: AsJson = False,
          engine: EngineOpt = "local", ray_address: RayAddressOpt = None):
    """Score the unlabeled clips by DE, SC, AU from planner outputs; print them by rank."""
    from curation import api
    from curation.outputs import load_outputs

    pool = _pool(dataroot, version, splits, split)
    lab, _ = _labeled(pool, labeled, force)
    if engine == "local" and ray_address is None:
        s = api.score_round(pool, load_outputs(outputs), lab, alpha, beta, eps_a, delta_d)
    else:
        from curation.engine import engine_from_options
        with engine_from_options(engine, ray_address) as eng:
            s = api.score_round(pool, load_outputs(outputs), lab, alpha, beta, eps_a, delta_d, engine=eng)
    s = s.sort_values("rank")
    if as_json:
        recs = []
        for cid, r in zip(s.index, s.itertuples(index=False), strict=True):
            rec = {"clip_id": str(cid)}
            for k in SCORE_FIELDS[1:-1]:
                rec[k] = _finite(getattr(r, k))  # JSON never carries NaN: a non-finite value is null
            rec["rank"] = int(r.rank)
            recs.append(rec)
        typer.echo(dumps({"clips": recs}))
        return
    names = pool.clips["scene_name"]
    typer.echo(f"{'rank':>5}  {'clip_id':<34}{'scene':<14}{'DE':>8}{'SC':>9}{'AU':>9}{'score':>8}")
    for cid, r in zip(s.index, s.itertuples(index=False), strict=True):
        typer.echo(f"{int(r.rank):>5}  {cid:<34}{names[cid]:<14}{r.DE:>8.3f}{r.SC:>9.3f}{r.AU:>9.3f}{r.score:>8.3f}")


@manifest_app.command("verify")
def verify(manifests: Annotated[list[str], typer.Argument(help="Manifest JSON files to check.")],
           dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
           as_json: AsJson = False):
    """Re-check manifests: re-run each one's strategy, parameters and inputs (files checked by sha256)
    and compare every recorded field and the CSV twin; exit 0 if all agree, 1 if any does not, 2 if
    one could not be checked.

    Without --dataroot the pool recorded in each manifest is opened; each pool is opened once for all
    the manifests that name it (a benchmark folder's rounds:
    ``activead manifest verify DIR/runs/*/seed*/rounds/*/manifest.json``). With several manifests each
    line names its file, one that cannot be checked (e.g. its pool is gone) is an ERROR line and the
    others are still checked, and a last line counts them; --json writes one object per manifest per
    line."""
    from curation.errors import ActiveADError
    from curation.manifest import open_manifest_pool, read_manifest, verify_manifest
    from curation.pool import PoolSource

    read = [(path, read_manifest(path)) for path in manifests]   # a bad file stops before any re-run
    pools: dict[tuple, object] = {}
    good = failed = 0
    for path, m in read:
        tau_c = float(m.params.get("tau_c", m.pool_tau_c))
        try:
            if dataroot is not None:
                key = ("dataroot", split if split is not None else m.pool_source.get("split"), tau_c)
                if key not in pools:
                    pools[key] = _pool(dataroot, version, splits, key[1], tau_c)
            else:
                key = (PoolSource.from_dict(m.pool_source),)
                if key not in pools:   # verify_manifest re-thresholds a pool opened at another tau_c
                    pools[key] = open_manifest_pool(m)
            ok, msg = verify_manifest(m, pools[key], path=path)
        except ActiveADError as e:
            if len(read) == 1:
                raise
            failed += 1
            typer.echo(dumps({"manifest": path, "ok": False, "error": str(e)}) if as_json else f"ERROR: {path}: {e}")
            continue
        good += ok
        if as_json:
            typer.echo(dumps({"manifest": path, "ok": ok, "message": msg}))
        else:
            typer.echo(f"{'OK' if ok else 'MISMATCH'}: " + (f"{path}: " if len(read) > 1 else "") + msg)
    if len(read) > 1 and not as_json:
        typer.echo(f"{good} of {len(read)} manifests verified" + (f", {failed} could not be checked" if failed else ""))
    raise typer.Exit(2 if failed else 0 if good == len(read) else 1)
