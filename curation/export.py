"""Hand-off of a manifest's selected clips to a labeling vendor: nuScenes subset, CVAT, Label Studio, CSV.

Every export is a folder holding ``export.json`` (``activead.export/v1``: the format, the manifest's
path, id and sha256, the pool, and one record per clip with its files) next to the format's own
files; each task links back to its clip id. The folder is built under a temporary name beside the
target and renamed at the end, so an interrupted export leaves nothing half-written. A target that
exists and is not empty is refused.

- ``nuscenes``: ``<out>/<version>/`` with the 13 tables filtered to the selected scenes (samples,
  their sample_data, the ego poses and calibrations these use, sensors, logs, maps of those logs;
  the taxonomies whole; sample_annotation and instance empty unless ``annotations``), the referenced
  sensor files, CAN bus files and map files symlinked (or copied with ``copy``) and a filtered
  ``splits.json``. The official devkit opens it (``NuScenes(version, dataroot=out)``).
- ``cvat``: one CVAT 3D task per clip, ``<scene>.zip`` in CVAT's documented "3D pointcloud" layout
  (``pointcloud/<frame>.pcd``; see the comment above :func:`write_cvat`), the LiDAR key frames as
  binary PCD v0.7 in the ego frame, and ``<scene>.json`` with the ego pose of every frame.
- ``labelstudio``: ``tasks.json``, a Label Studio task list, one task per clip; its ``data`` holds
  the clip's metadata, scores and links (absolute paths) to its LiDAR key frames.
- ``csv``: the manifest's CSV table (the same bytes as its CSV twin).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import zipfile

import numpy as np

from curation.errors import ActiveADError
from curation.io import _umask, atomic_dir, json_bytes
from curation.manifest import file_sha256, manifest_csv, read_manifest

SCHEMA = "activead.export/v1"
FORMATS = ("nuscenes", "cvat", "labelstudio", "csv")
ZIP_DATE = (2020, 1, 1, 0, 0, 0)      # fixed member timestamps: the same inputs give the same bytes
SMALL_TABLES = ("category", "attribute", "visibility")


class ExportError(ActiveADError):
    """An export that cannot be made (format, target folder, missing source file)."""


# --------------------------------------------------------------------------- shared
def manifest_ref(path: str) -> dict:
    """{"path", "id", "sha256"} of a manifest file. The id is the manifest's own ``id`` field if it
    has one, else the first 16 hex digits of its sha256 (a content id: the same file, the same id)."""
    sha = file_sha256(path)
    with open(path, encoding="utf-8") as f:
        mid = json.load(f).get("id")
    return {"path": os.path.abspath(path), "id": str(mid) if mid else sha[:16], "sha256": sha}


def check_target(out: str) -> None:
    """Refuse an empty path, a target that is a file, or a folder that is not empty (one line)."""
    if not str(out).strip():
        raise ExportError("an empty --out (it would name the current folder); name a new or empty folder")
    if os.path.lexists(out) and not os.path.isdir(out):
        raise ExportError(f"{out}: exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out):
        raise ExportError(f"{out}: export folder exists and is not empty; name a new or empty folder")


def _place(src: str, dst: str, copy: bool) -> None:
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    if copy:
        shutil.copyfile(src, dst)
    else:
        os.symlink(os.path.abspath(src), dst)


def _write(path: str, data: bytes) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:      # inside the private temporary export folder
        f.write(data)


def _json(obj, indent=1) -> bytes:
    return json_bytes(obj, indent=indent) + b"\n"


def _clip_records(manifest, pool) -> list[dict]:
    """One record per selected clip: id, scene name, rank, subset, category, speed, scores, split."""
    out = []
    for r in manifest.selected:
        rec = {k: r.get(k) for k in ("id", "scene_name", "rank", "subset", "category", "avg_speed")}
        rec["scores"] = r.get("scores")
        rec["split"] = pool.clips.at[r["id"], "split"] if r["id"] in pool.clip_slices else None
        rec["split"] = rec["split"] if isinstance(rec["split"], str) else None
        out.append(rec)
    return out


# --------------------------------------------------------------------------- nuScenes
def _table(root: str, name: str, required=("token",)) -> list[dict]:
    from curation.pool.jsontable import read_small
    return read_small(os.path.join(root, f"{name}.json"), required)


def nuscenes_tables(root: str, scene_tokens, annotations: bool = False) -> dict[str, list[dict]]:
    """The 13 tables of ``<dataroot>/<version>`` (= ``root``) restricted to ``scene_tokens``, each
    record unchanged, every reference resolvable inside the subset."""
    want = set(scene_tokens)
    scenes = [s for s in _table(root, "scene", ("token", "log_token")) if s["token"] in want]
    missing = want - {s["token"] for s in scenes}
    if missing:
        raise ExportError(f"{os.path.join(root, 'scene.json')}: no scene with token {sorted(missing)[0]}")
    samples = [s for s in _table(root, "sample", ("token", "scene_token")) if s["scene_token"] in want]
    stoks = {s["token"] for s in samples}
    sdata = [d for d in _table(root, "sample_data", ("token", "sample_token", "ego_pose_token",
                                                     "calibrated_sensor_token", "filename"))
             if d["sample_token"] in stoks]
    ego = {d["ego_pose_token"] for d in sdata}
    cals = {d["calibrated_sensor_token"] for d in sdata}
    t = {"scene": scenes, "sample": samples, "sample_data": sdata,
         "ego_pose": [e for e in _table(root, "ego_pose") if e["token"] in ego],
         "calibrated_sensor": [c for c in _table(root, "calibrated_sensor", ("token", "sensor_token"))
                               if c["token"] in cals]}
    sensors = {c["sensor_token"] for c in t["calibrated_sensor"]}
    t["sensor"] = [s for s in _table(root, "sensor") if s["token"] in sensors]
    logs = {s["log_token"] for s in scenes}
    t["log"] = [g for g in _table(root, "log") if g["token"] in logs]
    t["map"] = []
    for m in _table(root, "map", ("token", "log_tokens")):
        keep = [g for g in m["log_tokens"] if g in logs]
        if keep:
            t["map"].append({**m, "log_tokens": keep})
    for name in SMALL_TABLES:
        t[name] = _table(root, name)
    t["sample_annotation"], t["instance"] = [], []
    if annotations:
        t["sample_annotation"] = [a for a in _table(root, "sample_annotation", ("token", "sample_token",
                                                                                 "instance_token"))
                                  if a["sample_token"] in stoks]
        inst = {a["instance_token"] for a in t["sample_annotation"]}
        t["instance"] = [i for i in _table(root, "instance") if i["token"] in inst]
    return t


def write_nuscenes(tmp: str, manifest, pool, copy: bool, annotations: bool) -> tuple[list[dict], dict]:
    """The subset's tables, splits.json and linked files under ``tmp``; (tasks, counts)."""
    dataroot, version = pool.source.dataroot, pool.source.version
    root = os.path.join(dataroot, version)
    ids = manifest.ids
    tables = nuscenes_tables(root, ids, annotations)
    for name, recs in tables.items():
        _write(os.path.join(tmp, version, f"{name}.json"), json_bytes(recs, indent=0))
    names = {s["token"]: s["name"] for s in tables["scene"]}
    splits: dict[str, list[str]] = {}
    for cid in ids:
        sp = pool.clips.at[cid, "split"] if cid in pool.clip_slices else None
        if isinstance(sp, str):
            splits.setdefault(sp, []).append(names[cid])
    _write(os.path.join(tmp, version, "splits.json"), _json(splits, indent=None))
    files = [d["filename"] for d in tables["sample_data"]] + [m["filename"] for m in tables["map"]]
    locations = {g["location"] for g in tables["log"] if "location" in g}
    files += [os.path.join("maps", "expansion", f"{loc}.json") for loc in sorted(locations)]
    files += [os.path.join("can_bus", f) for n in names.values() for f in _can_files(dataroot, n)]
    from curation.pool.paths import resolve_inside, unsafe_relpaths
    listed = list(dict.fromkeys(f for f in files if f))
    bad = [f for f, b in zip(listed, unsafe_relpaths(listed), strict=True) if b]
    if bad:  # a table that names a file outside the dataroot is never read from or written to
        raise ExportError(f"{dataroot}: a table names the file '{bad[0]}', which leaves the dataset folder")
    placed = 0
    for rel in listed:
        if os.path.isfile(os.path.join(dataroot, rel)):
            # sensor files are linked unless --copy; the small CAN bus and map files are always copied,
            # so that readers that keep every file inside the dataroot (ours) open the export
            heavy = rel.split("/", 1)[0] in ("samples", "sweeps")
            _place(resolve_inside(dataroot, rel, field="filename"), os.path.join(tmp, rel), copy or not heavy)
            placed += 1
    by_scene: dict[str, list[str]] = {}
    sample_scene = {s["token"]: s["scene_token"] for s in tables["sample"]}
    for d in tables["sample_data"]:
        if os.path.isfile(os.path.join(dataroot, d["filename"])):
            by_scene.setdefault(sample_scene[d["sample_token"]], []).append(d["filename"])
    return [{"clip_id": cid, "scene_token": cid, "scene_name": names[cid], "files": sorted(by_scene.get(cid, []))}
            for cid in ids], {"files_placed": placed, "files_referenced": len(dict.fromkeys(files)),
                              "tables": {k: len(v) for k, v in tables.items()}}


def _can_files(dataroot: str, scene_name: str) -> list[str]:
    d = os.path.join(dataroot, "can_bus")
    if not os.path.isdir(d):
        return []
    return sorted(f for f in os.listdir(d) if f.startswith(f"{scene_name}_") and f.endswith(".json"))


# --------------------------------------------------------------------------- CVAT
def pcd_bytes(xyzi: np.ndarray) -> bytes:
    """Binary PCD v0.7 (fields x y z intensity, float32, unorganised) of (N, 4) points."""
    p = np.ascontiguousarray(xyzi, dtype="<f4")
    if p.ndim != 2 or p.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got {p.shape}")
    n = p.shape[0]
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    return head.encode("ascii") + p.tobytes()


def lidar_in_ego(points: np.ndarray, translation, rotation) -> np.ndarray:
    """(N, 5) LIDAR_TOP points (sensor frame) -> (N, 4) x, y, z (ego frame: x forward, y left, z up,
    metres) and intensity, by the sensor's calibration (translation (3,), rotation wxyz (4,))."""
    from curation.pool.rules import quat_matrix
    xyz = points[:, :3].astype(np.float64) @ quat_matrix(rotation).T + np.asarray(translation, np.float64)
    return np.concatenate([xyz, points[:, 3:4].astype(np.float64)], axis=1)


# CVAT's documented 3D task layouts ("Data formats for a 3D task" in CVAT's manual,
# site/content/en/docs/manual/basics/create_an_annotation_task.md, https://docs.cvat.ai/docs/manual/
# basics/create_an_annotation_task/#data-formats-for-a-3d-task): an archive holding either the
# Velodyne/Kitti raw layout (velodyne_points/data/*.bin) or the "3D pointcloud" layout
#     pointcloud/00001.pcd
#     related_images/00001_pcd/<image>      (optional context images)
# We write the "3D pointcloud" layout, one archive per clip; the pool has no camera key frames
# to offer as related images, so related_images/ is left out.
def write_cvat(tmp: str, manifest, pool) -> list[dict]:
    from curation.pool.lidar import read_pool_sweep
    fr = pool.frames
    tasks = []
    for cid in manifest.ids:
        rows = pool.frame_rows([cid])
        name = str(pool.clips.at[cid, "scene_name"])
        buf = io.BytesIO()
        frames = []
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
            for k, row in enumerate(rows):
                rel = str(fr["lidar_path"].iloc[row])
                try:
                    pts = read_pool_sweep(pool.source.dataroot, rel)
                except ActiveADError as e:
                    raise ExportError(f"clip {cid} ({name}) frame {k}: {e}") from None
                xyzi = lidar_in_ego(pts, pool.lidar2ego_translation[row], pool.lidar2ego_rotation[row])
                member = f"pointcloud/{name}_{k:04d}.pcd"
                z.writestr(zipfile.ZipInfo(member, ZIP_DATE), pcd_bytes(xyzi))
                frames.append({"frame": k, "pointcloud": member, "sample_token": str(fr["sample_token"].iloc[row]),
                               "timestamp_us": int(fr["timestamp_us"].iloc[row]), "lidar_source": rel,
                               "ego_pose": {"translation": [float(fr[c].iloc[row]) for c in ("x", "y", "z")],
                                            "rotation": [float(v) for v in pool.ego_rotation[row]]},
                               "lidar2ego": {"translation": [float(v) for v in pool.lidar2ego_translation[row]],
                                             "rotation": [float(v) for v in pool.lidar2ego_rotation[row]]}})
        _write(os.path.join(tmp, f"{name}.zip"), buf.getvalue())
        task = {"task_name": f"{name} [{cid}]", "clip_id": cid, "scene_name": name, "archive": f"{name}.zip",
                "layout": "CVAT 3D pointcloud (pointcloud/*.pcd)",
                "points_frame": "ego (x forward, y left, z up, m); ego_pose maps it to the global frame (rotation wxyz)",
                "frames": frames}
        _write(os.path.join(tmp, f"{name}.json"), _json(task))
        tasks.append({"clip_id": cid, "scene_name": name, "files": [f"{name}.zip", f"{name}.json"]})
    return tasks


# --------------------------------------------------------------------------- Label Studio
def labelstudio_tasks(manifest, pool, ref: dict) -> list[dict]:
    """Label Studio's import format: a list of {"data": {...}, "meta": {...}}, one per clip; the data
    fields are the clip's metadata, scores and the absolute paths of its LiDAR key frames."""
    tasks = []
    fr = pool.frames
    for rec in _clip_records(manifest, pool):
        cid = rec["id"]
        rows = pool.frame_rows([cid]) if cid in pool.clip_slices else np.zeros(0, np.int64)
        lidar = [os.path.join(pool.source.dataroot, p) for p in fr["lidar_path"].to_numpy()[rows] if p]
        data = {"clip_id": cid, "scene_name": rec["scene_name"], "rank": rec["rank"], "split": rec["split"],
                "subset": rec["subset"], "category": rec["category"], "avg_speed": rec["avg_speed"]}
        for k, v in (rec["scores"] or {}).items():
            data[k if k != "rank" else "score_rank"] = v
        data.update({"n_frames": len(rows), "lidar": lidar, "lidar_first": lidar[0] if lidar else None})
        tasks.append({"data": data, "meta": {"clip_id": cid, "manifest_id": ref["id"],
                                             "manifest_sha256": ref["sha256"]}})
    return tasks


# --------------------------------------------------------------------------- entry point
def export_manifest(manifest_path: str, fmt: str, out: str, pool=None, copy: bool = False,
                    annotations: bool = False, force: bool = False) -> dict:
    """Export the manifest's selected clips to ``out`` in ``fmt``; returns the ``export.json`` record.

    ``pool`` defaults to the pool the manifest records; a pool with another fingerprint is refused
    unless ``force``."""
    from curation.manifest import check_pool
    from curation.pool import PoolSource, open_source

    if fmt not in FORMATS:
        raise ExportError(f"--format must be one of {', '.join(FORMATS)}, got '{fmt}'")
    check_target(out)
    m = read_manifest(manifest_path)
    ref = manifest_ref(manifest_path)
    if pool is None:
        pool = open_source(PoolSource.from_dict(m.pool_source), tau_c=m.pool_tau_c)
    check_pool(m, pool, force, manifest_path)
    unknown = [c for c in m.ids if c not in pool.clip_slices]
    if unknown and fmt != "csv":
        raise ExportError(f"{manifest_path}: {len(unknown)} selected clip(s) are not in the pool, first {unknown[0]}")
    record = {"schema": SCHEMA, "format": fmt, "manifest": ref, "strategy": m.strategy, "round": m.round,
              "pool": {"source": m.pool_source, "fingerprint": m.pool_fingerprint}, "clips": _clip_records(m, pool)}
    stem = os.path.splitext(os.path.basename(manifest_path))[0]
    with atomic_dir(out) as tmp:
        if fmt == "nuscenes":
            tasks, extra = write_nuscenes(tmp, m, pool, copy, annotations)
            record.update({"version": pool.source.version, "copied": bool(copy), "annotations": bool(annotations),
                           **extra})
        elif fmt == "cvat":
            tasks = write_cvat(tmp, m, pool)
        elif fmt == "labelstudio":
            ls = labelstudio_tasks(m, pool, ref)
            _write(os.path.join(tmp, "tasks.json"), _json(ls))
            tasks = [{"clip_id": t["data"]["clip_id"], "files": ["tasks.json"], "task_index": i}
                     for i, t in enumerate(ls)]
        else:
            _write(os.path.join(tmp, f"{stem}.csv"), manifest_csv(m))
            tasks = [{"clip_id": c, "files": [f"{stem}.csv"], "row": i + 1} for i, c in enumerate(m.ids)]
        record["tasks"] = tasks
        _write(os.path.join(tmp, "export.json"), _json(record))
        os.chmod(tmp, 0o777 & ~_umask())          # mkdtemp made it private; the export is an ordinary folder
    return record
