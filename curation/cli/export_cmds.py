"""`activead manifest export`: hand the selected clips to a labeling tool."""

from __future__ import annotations

from typing import Annotated

import typer

from curation.cli.app import manifest_app
from curation.cli.common import DataRoot, Splits, Version, nonempty_path
from curation.io import dumps


@manifest_app.command("export")
def export(manifest: Annotated[str, typer.Argument(help="Manifest JSON whose selected clips to export.")],
           fmt: Annotated[str, typer.Option("--format", help="nuscenes, cvat, labelstudio or csv.")] = ...,
           out: Annotated[str, typer.Option("--out", callback=nonempty_path, help="Export folder (new or empty).")] = ...,
           copy: Annotated[bool, typer.Option("--copy", help="nuscenes: copy the sensor files instead of symlinking them.")] = False,
           annotations: Annotated[bool, typer.Option("--annotations", help="nuscenes: keep the source's boxes (sample_annotation, instance) of the clips.")] = False,
           force: Annotated[bool, typer.Option("--force", help="Use a pool whose fingerprint differs from the manifest's.")] = False,
           dataroot: DataRoot = None, version: Version = None, splits: Splits = None,
           as_json: Annotated[bool, typer.Option("--json", help="Print the export record as JSON.")] = False):
    """Write the manifest's selected clips as a nuScenes subset, CVAT 3D tasks, Label Studio tasks or
    CSV, with export.json (manifest id and sha256, one task per clip linking back to its clip id).
    Without --dataroot the pool recorded in the manifest is read."""
    from curation.export import export_manifest

    pool = None
    if dataroot is not None:
        from curation.cli.common import open_pool
        pool = open_pool(dataroot, version, splits)
    rec = export_manifest(manifest, fmt, out, pool=pool, copy=copy, annotations=annotations, force=force)
    if as_json:
        typer.echo(dumps({k: v for k, v in rec.items() if k != "clips"}))
        return
    m = rec["manifest"]
    typer.echo(f"exported {len(rec['tasks'])} clips of {manifest} (id {m['id']}, sha256 {m['sha256'][:12]}…) "
               f"as {fmt} -> {out}")
    if fmt == "nuscenes":
        t = rec["tables"]
        typer.echo(f"  {rec['version']}: {t['scene']} scenes, {t['sample']} samples, {t['sample_data']} sample_data, "
                   f"{t['ego_pose']} ego poses, {t['sample_annotation']} annotations; "
                   f"{rec['files_placed']} of {rec['files_referenced']} referenced files "
                   f"{'copied' if rec['copied'] else 'linked'} (the rest are absent in the source)")
    for task in rec["tasks"][:3]:
        typer.echo(f"  {task['clip_id']}: {', '.join(task['files'][:2])}{' …' if len(task['files']) > 2 else ''}")
    if len(rec["tasks"]) > 3:
        typer.echo(f"  … {len(rec['tasks']) - 3} more in {out}/export.json")
