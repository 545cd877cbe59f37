"""``evaluate --metric vad`` against VAD's own recipe on a pool's clips, and ``geometric`` beside.

    .venv/bin/python bench/vad_metric.py                                  # 30 val clips of the default pool
    .venv/bin/python bench/vad_metric.py --clips 5 --dataroot D --version V [--split val]

VAD's recipe is tests/vad_reference.py (a step-by-step transcription of hustvl/VAD's metric, its
converter and test pipeline, run through the nuScenes devkit, cv2, skimage and torch). The chosen
clips are first copied into a small nuScenes-format dataset (the devkit then loads them in seconds
instead of the whole pool). Plans: constant velocity (the registered ``constant-velocity``
planner) and the recorded ego path plus a random walk of 0.5 m steps (seeded), which collides
often. Prints, per plan set and horizon, L2 (m) and collision (%) of ``metric vad``, of VAD's
recipe, their absolute difference, and ``metric geometric``; exits 1 if vad and the recipe differ
by more than 1e-3 m or 0.02 points anywhere (the acceptance bound of issue 16).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

TABLES_ALL = ("category", "attribute", "visibility", "sensor", "calibrated_sensor", "log", "map")


def _load(path: str):
    with open(path) as f:
        return json.load(f)


def copy_clips(dataroot: str, version: str, scene_tokens: list[str], out: str) -> None:
    """A nuScenes-format dataset at ``out/version`` holding only these scenes (maps linked)."""
    from curation.pool.writer import atomic_write_json

    src = os.path.join(dataroot, version)
    dst = os.path.join(out, version)
    os.makedirs(dst, exist_ok=True)
    for name in TABLES_ALL:
        atomic_write_json(os.path.join(dst, f"{name}.json"), _load(os.path.join(src, f"{name}.json")), indent=None)
    keep = set(scene_tokens)
    scenes = [s for s in _load(os.path.join(src, "scene.json")) if s["token"] in keep]
    if os.path.isdir(os.path.join(dataroot, "maps")):
        shutil.copytree(os.path.join(dataroot, "maps"), os.path.join(out, "maps"), dirs_exist_ok=True)
    os.makedirs(os.path.join(out, "can_bus"), exist_ok=True)
    for s in scenes:
        f = os.path.join(dataroot, "can_bus", f"{s['name']}_pose.json")
        if os.path.exists(f):
            shutil.copy(f, os.path.join(out, "can_bus"))
    samples = [s for s in _load(os.path.join(src, "sample.json")) if s["scene_token"] in keep]
    stoks = {s["token"] for s in samples}
    sd = [r for r in _load(os.path.join(src, "sample_data.json")) if r["sample_token"] in stoks]
    ptoks = {r["ego_pose_token"] for r in sd}
    poses = [r for r in _load(os.path.join(src, "ego_pose.json")) if r["token"] in ptoks]
    anns = _annotations(os.path.join(src, "sample_annotation.json"), stoks)
    itoks = {a["instance_token"] for a in anns}
    inst = [r for r in _load(os.path.join(src, "instance.json")) if r["token"] in itoks]
    for name, rec in (("scene", scenes), ("sample", samples), ("sample_data", sd), ("ego_pose", poses),
                      ("sample_annotation", anns), ("instance", inst)):
        atomic_write_json(os.path.join(dst, f"{name}.json"), rec, indent=None)


def _annotations(path: str, sample_tokens: set[str]) -> list[dict]:
    """The annotation records of these samples, streamed (the table can be several hundred MB)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from curation.pool.jsontable import Prefilter, read_columns

    lst = pa.list_
    schema = pa.schema([("token", pa.string()), ("sample_token", pa.string()), ("instance_token", pa.string()),
                        ("visibility_token", pa.string()), ("attribute_tokens", lst(pa.string())),
                        ("translation", lst(pa.float64())), ("size", lst(pa.float64())),
                        ("rotation", lst(pa.float64())), ("prev", pa.string()), ("next", pa.string()),
                        ("num_lidar_pts", pa.int64()), ("num_radar_pts", pa.int64())])
    need = pa.array(sorted(sample_tokens), type=pa.string())
    t = read_columns(path, schema, keep=lambda t: pc.is_in(t.column("sample_token"), value_set=need),
                     prefilter=Prefilter(tokens=("sample_token", sorted(sample_tokens))))
    return t.to_pylist()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataroot", default=None, help="Pool dataroot (default: the embedded default pool).")
    ap.add_argument("--version", default=None)
    ap.add_argument("--split", default="val")
    ap.add_argument("--clips", type=int, default=30, help="First N clips of the split (by clip id).")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=None, help="Where the copy of the clips goes (kept; reused if there).")
    args = ap.parse_args()

    from curation import api
    from curation.metrics import evaluate
    from curation.oracle import Oracle
    from curation.outputs import PlannerOutputs
    from curation.planner import get_planner
    from curation.pool import load_pool
    from curation.vad import ego_plan_to_lidar
    from tests.vad_reference import vad_pipeline

    full = api.open_pool(args.dataroot, args.version, None, None, build=False)
    ids = sorted(full.split(args.split).clip_ids)[:args.clips]
    tmp = args.workdir or tempfile.mkdtemp(prefix="vad-metric-")
    t0 = time.perf_counter()
    if not os.path.exists(os.path.join(tmp, full.source.version, "scene.json")):
        copy_clips(full.source.dataroot, full.source.version, ids, tmp)
    pool = load_pool(tmp, full.source.version).split(None)
    print(f"{len(ids)} {args.split} clips of {full.source.dataroot} copied to {tmp} in "
          f"{time.perf_counter() - t0:.1f} s; {len(pool.frames)} key frames")
    labels = Oracle(pool).reveal(pool.clip_ids)
    tokens = pool.frames["sample_token"].to_numpy().astype(str)
    F = len(tokens)
    cv = get_planner("constant-velocity").fit(pool, pool.clip_ids, None, args.seed).predict(pool, pool.clip_ids)
    assert (cv.sample_token == tokens).all()
    cv = cv.ego_plan
    rng = np.random.default_rng(args.seed)
    walk = np.repeat(pool.ego_fut[:, None], 3, 1) + 0.5 * rng.normal(size=(F, 3, 6, 2)).cumsum(2)
    bad = False
    for name, plans in (("constant-velocity", cv), ("recorded + 0.5 m random walk", walk)):
        plans = np.asarray(plans, dtype=np.float32)
        o = PlannerOutputs(sample_token=tokens, ego_plan=plans, agent_offsets=np.zeros(F + 1),
                           agent_xy=np.zeros((0, 2)), agent_score=np.zeros(0), agent_class=np.zeros(0),
                           agent_traj=np.zeros((0, 6, 6, 2)), agent_mode_prob=np.zeros((0, 6)))
        t0 = time.perf_counter()
        ours = evaluate(pool, o, labels, metric="vad")
        t_ours = time.perf_counter() - t0
        geo = evaluate(pool, o, labels, metric="geometric")
        q = ego_plan_to_lidar(plans.astype(np.float64), pool.lidar2ego_translation, pool.lidar2ego_rotation)
        steps = np.diff(np.concatenate([np.zeros((F, 3, 1, 2)), q], 2), axis=2).astype(np.float32)
        t0 = time.perf_counter()
        ref = vad_pipeline(tmp, full.source.version, list(tokens), steps)
        t_ref = time.perf_counter() - t0
        print(f"\n{name}: {ours['frames']} frames with 6 future steps (VAD's recipe: {ref['frames']}); "
              f"metric vad {t_ours:.1f} s, VAD's recipe {t_ref:.1f} s")
        print(f"{'':<10}{'vad':>10}{'VAD recipe':>12}{'|diff|':>10}{'geometric':>11}")
        for k in (1, 2, 3):
            for key, rkey, scale, tol in (("L2", "plan_L2", 1.0, 1e-3), ("collision", "plan_obj_box_col", 100.0, 0.02)):
                a, b, g = ours[key][f"{k}s"], scale * ref[f"{rkey}_{k}s"], geo[key][f"{k}s"]
                unit = "m" if key == "L2" else "%"
                print(f"{key[:3] + ' ' + str(k) + 's (' + unit + ')':<10}{a:>10.4f}{b:>12.4f}{abs(a - b):>10.1e}{g:>11.4f}")
                bad |= abs(a - b) > tol or ours["frames"] != ref["frames"]
    print("\nwithin 1e-3 m L2 and 0.02 points collision at every horizon:", "no" if bad else "yes")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/vad_metric.py")
