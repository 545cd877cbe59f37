"""`activead pool info` and `activead pool build-default`."""

from __future__ import annotations

from typing import Annotated

import typer

from curation.cli.app import pool_app
from curation.cli.common import DataRoot, Split, Splits, TauC, Version, open_pool
from curation.io import dumps
from curation.pool.rules import DEFAULT_TAU_C

INFO_FIELDS = ("clip_id", "scene_name", "split", "weather", "lighting", "subset", "category", "n_frames",
               "n_left", "n_right", "n_straight", "avg_speed")


@pool_app.command("info")
def info(dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
         tau_c: TauC = DEFAULT_TAU_C,
         as_json: Annotated[bool, typer.Option("--json", help="Print one record per clip as JSON.")] = False):
    """Print the subset × category table with clip counts and speed quartiles (m/s)."""
    pool = open_pool(dataroot, version, splits, split, tau_c)
    if as_json:
        c = pool.clips.reset_index()
        clips = []
        for rec in c[list(INFO_FIELDS)].to_dict(orient="records"):
            for k in ("n_frames", "n_left", "n_right", "n_straight"):
                rec[k] = int(rec[k])
            rec["avg_speed"] = float(rec["avg_speed"])
            rec["split"] = rec["split"] if isinstance(rec["split"], str) else None
            clips.append(rec)
        typer.echo(dumps({"clips": clips}))
        return
    typer.echo(format_info(pool))


@pool_app.command("build-default")
def build_default(progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True):
    """Build the embedded default pool under $ACTIVEAD_HOME (once: about 4 GB, a few minutes); commands
    without --dataroot also build it on first use, saying so first."""
    from curation.pool.default import default_pool_ready, default_pool_root, ensure_default_pool

    if default_pool_ready():
        typer.echo(f"the default pool is already built: {default_pool_root()}")
        return
    root, version = ensure_default_pool(progress=progress, build=True)
    typer.echo(f"built the default pool: {root} ({version})")


def format_info(pool) -> str:
    """The subset × category table as text, with totals."""
    t = pool.info_table()
    src = pool.source
    from curation.pool.default import sim_build_params
    from curation.sim.lidar import DEFAULT_AZIMUTHS

    built = sim_build_params(src.dataroot)
    sim = ""
    if built:
        sim = (f"; simulated: seed {built.get('seed', '?')}, traffic {built.get('traffic', '1')}×, "
               f"{built.get('azimuths', DEFAULT_AZIMUTHS)} LiDAR azimuths")
        if built.get("sweeps", "0") != "0":
            sim += f", {built['sweeps']} sweeps between key frames"
    lines = [f"pool {src.dataroot} ({src.version}){' split ' + src.split if src.split else ''}: "
             f"{len(pool)} clips, {len(pool.frames)} key frames, τc = {pool.tau_c:g}{sim}",
             f"{'subset':<7}{'cat':<5}{'clips':>7}{'share':>8}{'v_q25':>8}{'v_q50':>8}{'v_q75':>8}"]
    n = max(len(pool), 1)
    for r in t.itertuples(index=False):
        lines.append(f"{r.subset:<7}{r.category:<5}{r.clips:>7}{100 * r.clips / n:>7.1f}%"
                     f"{r.speed_q25:>8.2f}{r.speed_q50:>8.2f}{r.speed_q75:>8.2f}")
    sub = pool.clips.groupby("subset").size()
    cat = pool.clips.groupby("category").size()
    lines.append("subsets: " + "  ".join(f"{k} {int(sub.get(k, 0))}" for k in ("DS", "DR", "NS", "NR")))
    lines.append("categories: " + "  ".join(f"{k} {int(cat.get(k, 0))}" for k in ("S", "L", "R", "O")))
    return "\n".join(lines)
