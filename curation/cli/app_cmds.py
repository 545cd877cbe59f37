"""`activead app` (the marimo notebooks over a pool, on 127.0.0.1) and `activead view` (the viser
viewer of one clip)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from curation.cli.app import app
from curation.cli.common import DataRoot, Split, Splits, Version, open_pool
from curation.errors import ActiveADError

Host = Annotated[str, typer.Option("--host", help="Address to serve on (loopback unless you mean otherwise).")]
Port = Annotated[int | None, typer.Option("--port", help="Port to serve on; default: a free one.")]

NOTEBOOKS = ("ego_diversity.py", "review.py", "export_manifest.py", "benchmark.py")


def notebooks_dir() -> Path:
    """The repository's notebooks/ folder (next to the curation package)."""
    import curation

    d = Path(curation.__file__).resolve().parents[1] / "notebooks"
    if not all((d / n).exists() for n in NOTEBOOKS):
        raise ActiveADError(f"{d}: the notebooks ({', '.join(NOTEBOOKS)}) are not there; "
                            "run activead from a source checkout (pip install -e .)")
    return d


def _resolve_clip(pool, clip: str) -> str:
    if clip in pool.clips.index:
        return clip
    hit = pool.clips.index[pool.clips["scene_name"] == clip]
    if len(hit) == 1:
        return str(hit[0])
    raise ActiveADError(f"{pool.source.dataroot}: field 'clip': '{clip}' is neither a clip id nor a scene name "
                        f"of this pool ({len(pool)} clips, e.g. {pool.clip_ids[0]})")


@app.command("view")
def view(clip: Annotated[str, typer.Option("--clip", help="Clip id (scene token) or scene name.")],
         outputs: Annotated[str | None, typer.Option("--outputs", help="PlannerOutputs .npz to draw (plans, agents).")] = None,
         labels: Annotated[bool, typer.Option("--labels/--no-labels", help="Draw the clip's label boxes (reveals them through the Oracle).")] = False,
         dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
         host: Host = "127.0.0.1", port: Port = None,
         seconds: Annotated[float, typer.Option("--seconds", help="Stop after this many seconds (0: until Ctrl-C).")] = 0.0):
    """Open the 3D viewer of one clip (viser): ego, recorded and planned trajectories, agents, LiDAR."""
    from curation.viz.scene3d import ClipViewer

    pool = open_pool(dataroot, version, splits, split)
    cid = _resolve_clip(pool, clip)
    outs = None
    if outputs:
        from curation.outputs import load_outputs

        outs = load_outputs(outputs)
    lab = None
    if labels:
        from curation.oracle import Oracle

        oracle = Oracle(pool)
        oracle.reveal([cid])
        lab = oracle.labels([cid])
    viewer = ClipViewer(pool, cid, outputs=outs, labels=lab, host=host, port=port)
    typer.echo(f"viewing clip {cid} ({pool.clips.loc[cid, 'scene_name']}, {viewer.n_frames} key frames) "
               f"at {viewer.url}  (Ctrl-C to stop)")
    try:
        t_end = time.monotonic() + seconds if seconds > 0 else None
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


@app.command("app")
def run_app(dataroot: DataRoot = None, version: Version = None, splits: Splits = None, split: Split = None,
            host: Host = "127.0.0.1", port: Port = None,
            planner: Annotated[str, typer.Option("--planner", help="Planner of the first round.")] = "lidar-bev",
            train: Annotated[bool, typer.Option("--train/--no-train", help="Train the first round (cached) so review.py has outputs.")] = True,
            fraction: Annotated[float, typer.Option("--fraction", help="First-round budget as a fraction of the train clips.")] = 0.1,
            gamma: Annotated[float, typer.Option("--gamma", help="γ of the first round's Ego-Diversity.")] = 0.5,
            seed: Annotated[int, typer.Option("--seed", help="Seed of the first round.")] = 0,
            results: Annotated[str | None, typer.Option("--results", help="Bench results.parquet for benchmark.py.")] = None,
            check: Annotated[bool, typer.Option("--check", help="Prepare everything, start the server, check it answers, stop.")] = False):
    """Run the curation app: the marimo notebooks against a pool (default: the embedded one, built on
    first use), with the first planner round trained and cached for the review notebook."""
    from curation.pool.default import activead_home
    from curation.viz import notebook as nb
    from curation.viz.scene3d import free_port

    t0 = time.monotonic()
    nbdir = notebooks_dir()
    typer.echo("activead app: opening the pool ...", err=True)
    pool = open_pool(dataroot, version, splits, split)
    if split is None and "train" in set(pool.clips["split"].dropna()):
        split = "train"  # active learning runs over the train split; val/test stay held out
        pool = pool.split(split)
    src = pool.source
    typer.echo(f"activead app: pool {src.dataroot} ({src.version}): {len(pool)} clips "
               f"[{time.monotonic() - t0:.1f} s]", err=True)
    args = ["--dataroot", src.dataroot, "--version", src.version]
    if splits:
        args += ["--splits", splits]
    if split:
        args += ["--split", split]
    if train:
        cache = os.path.join(str(activead_home()), "app", "rounds")
        manifest_path, outputs_path = nb.first_round(pool, cache, fraction=fraction, gamma=gamma, planner=planner,
                                                     seed=seed, progress=True)
        args += ["--outputs", outputs_path, "--labeled", manifest_path]
        typer.echo(f"activead app: first round ready: {outputs_path} [{time.monotonic() - t0:.1f} s]", err=True)
    if results:
        args += ["--results", os.path.abspath(results)]
    port = port or free_port(host)
    env = {**os.environ, nb.SHARED_ARGS_ENV: "1"}
    cmd = [sys.executable, "-m", "marimo", "run", str(nbdir), "--host", host, "--port", str(port), "--headless",
           "--no-token", "--no-sandbox", "--", *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL if check else None)
    url = f"http://{host}:{port}"
    try:
        _wait_http(url, proc, timeout=120)
        typer.echo(f"activead app: ready at {url}  [{time.monotonic() - t0:.1f} s]  (Ctrl-C to stop)")
        if check:
            return
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()


def _wait_http(url: str, proc: subprocess.Popen, timeout: float) -> None:
    import urllib.request

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise ActiveADError(f"marimo exited with status {proc.returncode} before serving {url}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise ActiveADError(f"marimo did not answer at {url} within {timeout:g} s")
