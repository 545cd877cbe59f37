"""`activead pool build-sim`: simulate a town in SUMO and write it as a nuScenes-format pool."""

from __future__ import annotations

from typing import Annotated

import typer

from curation.cli.app import pool_app
from curation.cli.common import nonempty_path


@pool_app.command("build-sim")
def build_sim(
    out: Annotated[str, typer.Option("--out", callback=nonempty_path, help="Folder to write the dataset into (must not hold the version yet).")],
    clips: Annotated[int, typer.Option("--clips", help="Number of 20 s clips (70/15/15 train/val/test).")] = 1000,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the towns, the traffic and the LiDAR noise.")] = 0,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes for SUMO runs and LiDAR.")] = 1,
    version: Annotated[str, typer.Option("--version", help="Table folder name.")] = "v1.0-sim",
    traffic: Annotated[float, typer.Option("--traffic", help="Multiplier of every condition's vehicle and person "
                                           "rates (1.0: the default pool's demand).")] = 1.0,
    azimuths: Annotated[int, typer.Option("--azimuths", help="LiDAR columns per ring, 32 rings (180: the default "
                                          "pool's 2°; an HDL-32E has about 1,080).")] = 180,
    sweeps: Annotated[int, typer.Option("--sweeps", help="LiDAR sweeps between two key frames (0: key frames "
                                        "only, the default pool; nuScenes has about 9).")] = 0,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
):
    """Build a simulated pool: SUMO traffic, LiDAR sweeps, the 13 nuScenes tables, CAN bus, maps."""
    from curation.sim import build_pool

    s = build_pool(out, clips=clips, seed=seed, workers=workers, progress=progress, version=version,
                   traffic=traffic, azimuths=azimuths, sweeps=sweeps)
    typer.echo(f"wrote {s['clips']} clips ({', '.join(f'{k} {v}' for k, v in s['splits'].items())}) to "
               f"{s['dataroot']}/{s['version']}: {s['annotations']} boxes, {s['lidar_points'] / 1e6:.1f} M LiDAR "
               f"points, {s['bytes'] / 1e9:.2f} GB, {s['seconds']:.0f} s")
    typer.echo(f"open it with: activead pool info --dataroot {s['dataroot']} --version {s['version']}")
