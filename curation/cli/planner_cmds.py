"""`activead train`, `predict`, `evaluate`, `import-vad` and `manifest to-vad-infos`."""

from __future__ import annotations

import os
import time
from typing import Annotated

import typer

from curation.cli.app import app, manifest_app
from curation.cli.common import DataRoot, Splits, Version, nonempty_path, open_pool
from curation.engine.cli import EngineOpt, RayAddressOpt
from curation.errors import ActiveADError
from curation.io import dumps
from curation.planner import checkpoint_planner, progress_kw, save_fitted

Out = Annotated[str, typer.Option("--out", callback=nonempty_path, help="File to write (atomically).")]
Device = Annotated[str, typer.Option("--device", help="auto | cpu | cuda (auto: CUDA when present).")]


def planner_options(epochs: int | None = None, device: str = "auto") -> dict:
    """Planner-config keys of the CLI options that were given (``device`` only when not auto, so
    that a planner without the key still runs on its own default)."""
    return {k: v for k, v in (("epochs", epochs), ("device", None if device == "auto" else device)) if v is not None}


def make_planner(name: str, **options):
    """get_planner with CLI options; a planner that lacks one of them is a one-line error."""
    from curation.planner import PlannerOptionError, get_planner
    try:
        return get_planner(name, **options)
    except PlannerOptionError as e:
        raise ActiveADError(f"planner '{name}' takes no " + " / ".join(f"--{k}" for k in e.options)) from None


def _labeled_ids(path: str, pool, force: bool = False) -> list[str]:
    """The labeled set a manifest records; one made on another pool is refused unless ``force``
    (curation.api.previous_round, the rule of select --labeled)."""
    from curation import api

    ids, _ = api.previous_round(pool, path, force)
    unknown = [i for i in ids if i not in pool.clip_slices]
    if unknown:
        raise ActiveADError(f"{path}: {len(unknown)} labeled clip id(s) are not in this pool, first {unknown[0]}")
    return ids


@app.command("train")
def train(out: Out,
          planner: Annotated[str, typer.Option("--planner", help="Registered planner name.")] = "lidar-bev",
          labeled: Annotated[str | None, typer.Option("--labeled", help="Manifest JSON: train on its labeled set.")] = None,
          force: Annotated[bool, typer.Option("--force", help="Use a --labeled manifest made on another pool.")] = False,
          all_clips: Annotated[bool, typer.Option("--all", help="Train on every clip of --split.")] = False,
          epochs: Annotated[int | None, typer.Option("--epochs", min=1, help="Training epochs (planner default if unset).")] = None,
          seed: Annotated[int, typer.Option("--seed")] = 0,
          split: Annotated[str, typer.Option("--split", help="Split the training clips come from.")] = "train",
          dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
          progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
          device: Device = "auto"):
    """Train a planner from scratch on a labeled set (labels paid through the Oracle) and save it."""
    from curation.oracle import Oracle

    if (labeled is None) == (not all_clips):
        raise ActiveADError("give exactly one of --labeled M.json or --all")
    p = make_planner(planner, **planner_options(epochs, device))
    pool = open_pool(dataroot, version, splits)
    split_pool = pool.split(split)
    ids = split_pool.clip_ids if all_clips else [i for i in _labeled_ids(labeled, pool, force)
                                                 if i in split_pool.clip_slices]
    if not ids:
        raise ActiveADError(f"no labeled clip of split '{split}' to train on")
    kw = progress_kw(p.fit, progress)
    oracle = Oracle(pool)
    t0 = time.perf_counter()
    fitted = p.fit(pool, ids, oracle, seed=seed, **kw)
    dt = time.perf_counter() - t0
    save_fitted(fitted, out)  # a save that fails leaves the previous file at --out
    n = int(pool.clips.loc[ids, "n_frames"].sum())
    typer.echo(f"trained {planner} on {len(ids)} clips ({n} key frames, {oracle.cost} clips paid) in {dt:.1f} s "
               f"-> {out}")


@app.command("predict")
def predict(checkpoint: Annotated[str, typer.Option("--checkpoint", help="Checkpoint from `activead train`.")],
            out: Out,
            split: Annotated[str | None, typer.Option("--split", help="Predict the clips of this split (default: all).")] = None,
            planner: Annotated[str | None, typer.Option("--planner", help="Planner name (default: from the checkpoint).")] = None,
            dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
            progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
            engine: EngineOpt = "local", ray_address: RayAddressOpt = None, device: Device = "auto"):
    """Write activead.outputs/v1 for every key frame of the split's clips."""
    from curation.outputs import save_outputs

    try:
        name = planner or checkpoint_planner(checkpoint)
    except ActiveADError as e:  # a checkpoint another planner wrote: it knows its own format
        if os.path.isfile(checkpoint):
            raise ActiveADError(f"{e}; for a planner's own checkpoint format give --planner NAME") from None
        raise
    if not name:
        raise ActiveADError(f"{checkpoint}: no planner name recorded; pass --planner")
    fitted = make_planner(name, **planner_options(device=device)).load(checkpoint)
    pool = open_pool(dataroot, version, splits).split(split)
    kw = progress_kw(fitted.predict, progress)
    t0 = time.perf_counter()
    if engine == "local" and ray_address is None:
        o = fitted.predict(pool, pool.clip_ids, **kw)
    else:
        from curation.engine import ModelRef, engine_from_options
        with engine_from_options(engine, ray_address) as eng:
            o = eng.predict(ModelRef(checkpoint, name), pool, pool.clip_ids)
    dt = time.perf_counter() - t0
    save_outputs(out, o)
    typer.echo(f"predicted {o.n_frames} key frames of {len(pool)} clips with {name} in {dt:.1f} s "
               f"({o.n_frames / max(dt, 1e-9):.0f} frames/s), {int(o.agent_offsets[-1])} agents -> {out}")


def format_metrics(res: dict) -> str:
    def row(name, r):
        if r["frames"] == 0:
            return f"{name:<10}{'-':>8}{'':>8}{'':>8}{'':>8}  |{'-':>8}{'':>8}{'':>8}{'':>8}  |{'-':>8}{0:>8}"
        l2, c, cr = r["L2"], r["collision"], r["collision_rotated"]
        return (f"{name:<10}" + "".join(f"{l2[k]:>8.3f}" for k in ("1s", "2s", "3s", "avg")) + "  |"
                + "".join(f"{c[k]:>8.3f}" for k in ("1s", "2s", "3s", "avg")) + "  |"
                + f"{cr['avg']:>8.3f}{r['frames']:>8}")
    lines = [f"{'':<10}{'L2 (m)':>8}{'':>24}  |{'collision (%)':>16}{'':>16}  |{'rot (%)':>8}",
             f"{'group':<10}" + "".join(f"{k:>8}" for k in ("1s", "2s", "3s", "avg")) + "  |"
             + "".join(f"{k:>8}" for k in ("1s", "2s", "3s", "avg")) + f"  |{'avg':>8}{'frames':>8}",
             row("all", res)]
    lines += [row(k, v) for k, v in res["by_condition"].items()]
    lines += [row(f"cat {k}", v) for k, v in res["by_category"].items()]
    return "\n".join(lines)


@app.command("evaluate")
def evaluate(outputs: Annotated[str, typer.Option("--outputs", help="activead.outputs/v1 file.")],
             split: Annotated[str, typer.Option("--split", help="Held-out split to evaluate on.")] = "val",
             dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
             as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON.")] = False,
             metric: Annotated[str, typer.Option("--metric", help="vad: VAD's own computation (LiDAR frame, "
                                                 "its rasterisation and filters); geometric: exact boxes in the "
                                                 "ego frame.")] = "vad"):
    """Planning L2 and collision (also per condition and category) of saved outputs, and nuScenes
    detection AP with TP errors and motion minADE/minFDE/miss rate over the K modes."""
    import numpy as np

    from curation.metrics import METRICS
    from curation.metrics import evaluate as run
    from curation.oracle import Oracle
    from curation.outputs import load_outputs

    if metric not in METRICS:
        raise ActiveADError(f"--metric must be one of {', '.join(METRICS)}, got '{metric}'")
    o = load_outputs(outputs)
    pool = open_pool(dataroot, version, splits)
    sp = pool.split(split)
    rows = sp.rows_for_tokens(o.sample_token)
    if not (rows >= 0).any():
        raise ActiveADError(f"{outputs}: none of its {o.n_frames} frames belongs to split '{split}'")
    clips = list(dict.fromkeys(sp.frames["clip_id"].to_numpy()[rows[rows >= 0]]))
    oracle = Oracle(pool)
    if not all(oracle.is_free(c) for c in clips):  # the train split's labels are what the loop pays for
        raise ActiveADError(f"--split {split}: evaluate reads the labels of a held-out split "
                            f"({', '.join(sorted(oracle.free_splits))}); those of '{split}' are bought through the loop")
    labels = oracle.labels(clips)
    res = run(sp.subset(clips), o, labels, metric=metric)
    from curation.metrics_perception import format_perception, perception_metrics
    res["perception"] = perception_metrics(o, labels)  # detection AP / TP errors, motion minADE/minFDE/MR
    if as_json:
        typer.echo(dumps(res))
    else:
        typer.echo(f"{outputs} on split {split}: {res['frames']} key frames with 6 future steps "
                   f"({int(np.sum(rows >= 0))} of {o.n_frames} output frames in the split), metric {metric}")
        typer.echo(format_metrics(res))
        typer.echo(format_perception(res["perception"]))


@app.command("import-vad")
def import_vad(results: Annotated[str, typer.Option("--results", help="VAD test output pkl (tools/test.py --out).")],
               infos: Annotated[str, typer.Option("--infos", help="VAD infos pkl of the same split.")],
               out: Out,
               score_min: Annotated[float, typer.Option("--score-min", min=0.0, max=1.0, help="Drop boxes scoring below this (0-1).")] = 0.0):
    """Convert VAD's test outputs to activead.outputs/v1 (ego frame, cumulative positions; VAD's
    LiDAR-path plans moved to the ego origin with the calibration's lever arm)."""
    from curation.outputs import save_outputs
    from curation.vad import load_pickle, vad_to_outputs

    o, had_scores = vad_to_outputs(load_pickle(results), load_pickle(infos), results, infos, score_min)
    save_outputs(out, o)
    typer.echo(f"imported {o.n_frames} samples, {int(o.agent_offsets[-1])} agents -> {out}")
    if not had_scores:
        typer.echo("note: the results carry no 'traj_scores'; mode probabilities are uniform, so AU "
                   "(agent uncertainty) is uninformative", err=True)


@manifest_app.command("to-vad-infos")
def to_vad_infos(manifest: Annotated[str, typer.Option("--manifest", help="Manifest JSON.")],
                 infos: Annotated[str, typer.Option("--infos", help="VAD infos pkl to restrict.")],
                 out: Out,
                 selected_only: Annotated[bool, typer.Option("--selected-only", help="Only this round's selection, not the clips labeled before.")] = False):
    """Write VAD's infos pkl restricted to the manifest's labeled set (same structure and metadata)."""
    from curation.manifest import read_manifest
    from curation.vad import infos_subset, load_pickle, write_pickle

    m = read_manifest(manifest)
    ids = m.ids if selected_only else m.labeled_after
    data = load_pickle(infos)
    sub = infos_subset(data, ids, infos)
    write_pickle(out, sub)
    n = len(sub["infos"] if isinstance(sub, dict) else sub)
    typer.echo(f"wrote {n} samples of {len(ids)} clips -> {out}")
