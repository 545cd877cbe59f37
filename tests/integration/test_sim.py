"""The simulated pool end to end: a small real SUMO build, read by our reader and by the devkit."""

import hashlib
import json
import math
import os

import numpy as np
import pytest

from curation.pool import load_nuscenes, rules
from curation.sim import build_pool
from curation.sim.build import SIM_RECORD
from curation.sim.lidar import SENSOR_Q, SENSOR_T

pytestmark = pytest.mark.integration
VERSION = "v1.0-sim"
CLIPS = 4


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("simpool"))
    summary = build_pool(out, clips=CLIPS, seed=3, workers=2, progress=False)
    return out, summary


def _digests(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _table(out, name):
    with open(os.path.join(out, VERSION, f"{name}.json")) as f:
        return json.load(f)


def test_layout_and_summary(built):
    out, s = built
    assert s["clips"] == CLIPS and sum(s["splits"].values()) == CLIPS
    for t in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
              "log", "scene", "sample", "sample_data", "sample_annotation", "map"):
        assert os.path.exists(os.path.join(out, VERSION, f"{t}.json")), t
    scenes = _table(out, "scene")
    assert all(len(sc["name"]) == 10 and sc["name"].startswith("scene-") for sc in scenes)
    with open(os.path.join(out, VERSION, "splits.json")) as f:
        splits = json.load(f)
    assert sorted(sum(splits.values(), [])) == sorted(sc["name"] for sc in scenes)
    with open(os.path.join(out, VERSION, "lanes.json")) as f:
        lanes = json.load(f)
    assert lanes["format"] == "activead.lanes/v1"
    logs = _table(out, "log")
    covered = {t for m in _table(out, "map") for t in m["log_tokens"]}
    assert {lg["token"] for lg in logs} <= covered
    for loc in {lg["location"] for lg in logs}:
        assert len(lanes["locations"][loc]["lanes"]) > 100
    assert {"sim-grid-north", "sim-grid-south", "sim-random-east"} == {lg["location"] for lg in logs}
    assert s["bytes"] > 0 and s["annotations"] > 0
    r = s["rejected_windows"]
    assert r["valid"] >= CLIPS and r["windows"] >= r["valid"]


def test_devkit_opens_the_pool(built):
    out, _ = built
    nus = pytest.importorskip("nuscenes.nuscenes")
    can_api = pytest.importorskip("nuscenes.can_bus.can_bus_api")
    from nuscenes.utils.data_classes import LidarPointCloud

    nusc = nus.NuScenes(version=VERSION, dataroot=out, verbose=False)
    assert len(nusc.scene) == CLIPS
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(os.path.join(out, sd["filename"]))
    assert pc.points.shape[0] == 4 and pc.points.shape[1] > 1000
    ann = nusc.get("sample_annotation", sample["anns"][0])
    assert nusc.get("instance", ann["instance_token"])["nbr_annotations"] >= 1
    can = can_api.NuScenesCanBus(dataroot=out)
    for sc in nusc.scene:
        msgs = can.get_messages(sc["name"], "pose")
        assert len(msgs) == 39 * 25 + 1
        assert set(msgs[0]) >= {"utime", "pos", "orientation", "vel", "accel", "rotation_rate"}


def test_reader_agrees_with_the_simulators_record(built):
    out, _ = built
    pool = load_nuscenes(out, VERSION)
    with open(os.path.join(out, VERSION, SIM_RECORD)) as f:
        rec = json.load(f)
    assert len(pool) == CLIPS
    for cid, clip in pool.clips.iterrows():
        r = rec[clip["scene_name"]]
        assert clip["split"] == r["split"]
        assert clip["subset"] == r["condition"]  # from the description, by the keyword rule
        assert clip["n_frames"] == 40
        fr = pool.frames.iloc[pool.clip_slices[cid]]
        np.testing.assert_allclose(fr["speed"], r["speed"], atol=1e-3)  # CAN bus vel at the key frames
        np.testing.assert_allclose(fr[["x", "y"]].to_numpy(), r["xy"], atol=1e-3)
        np.testing.assert_allclose(np.unwrap(fr["yaw"].to_numpy()) - np.unwrap(r["yaw"]), 0.0, atol=1e-4)
        np.testing.assert_array_equal(np.diff(fr["timestamp_us"].to_numpy()), 500_000)
        # commands from the simulator's own trajectory
        xy, yaw = np.array(r["xy"]), np.array(r["yaw"])
        fut, _ = rules.future_indices(np.zeros(40, np.int64), np.full(40, 40))
        cmd = rules.command_from_future(rules.to_ego_frame(xy[fut], xy, yaw))
        assert [clip["n_right"], clip["n_left"], clip["n_straight"]] == np.bincount(cmd, minlength=3).tolist()
        # the rejected-window rules hold for every kept clip: moving, no jump
        assert max(r["speed"]) > 0.5
        assert np.linalg.norm(np.diff(xy, axis=0), axis=1).max() < 25.0


def test_splits_come_from_separate_runs(built):
    out, _ = built
    with open(os.path.join(out, VERSION, SIM_RECORD)) as f:
        rec = json.load(f)
    runs = {}
    for r in rec.values():
        runs.setdefault(r["run"], set()).add(r["split"])
    assert all(len(s) == 1 for s in runs.values())
    # one ego car never gives overlapping windows
    seen = {}
    for r in rec.values():
        key = (r["run"], r["ego"])
        for s0 in seen.get(key, []):
            assert abs(s0 - r["start_step"]) >= 40
        seen.setdefault(key, []).append(r["start_step"])


def _quat_rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_lidar_points_fall_in_the_annotated_boxes(built):
    """num_lidar_pts of each box agrees with the sweep's points inside it (frames are right)."""
    out, _ = built
    samples = {s["token"]: s for s in _table(out, "sample")}
    sd = {d["sample_token"]: d for d in _table(out, "sample_data")}
    poses = {p["token"]: p for p in _table(out, "ego_pose")}
    cal = _table(out, "calibrated_sensor")[0]
    np.testing.assert_allclose(cal["translation"], SENSOR_T)
    np.testing.assert_allclose(cal["rotation"], SENSOR_Q)
    anns = _table(out, "sample_annotation")
    by_sample = {}
    for a in anns:
        by_sample.setdefault(a["sample_token"], []).append(a)
    checked = seen_close = 0
    for tok in list(samples)[::7]:
        d = sd[tok]
        pts = np.fromfile(os.path.join(out, d["filename"]), dtype=np.float32).reshape(-1, 5)
        pose = poses[d["ego_pose_token"]]
        glob = (pts[:, :3] @ _quat_rot(cal["rotation"]).T + cal["translation"]) @ _quat_rot(pose["rotation"]).T \
            + pose["translation"]
        for a in by_sample.get(tok, []):
            w, ln, h = a["size"]
            yaw = rules.yaw_from_quaternion(np.array(a["rotation"]))
            dxy = glob[:, :2] - a["translation"][:2]
            lx = math.cos(yaw) * dxy[:, 0] + math.sin(yaw) * dxy[:, 1]
            ly = -math.sin(yaw) * dxy[:, 0] + math.cos(yaw) * dxy[:, 1]
            inside = ((np.abs(lx) <= ln / 2 + 0.15) & (np.abs(ly) <= w / 2 + 0.15)
                      & (glob[:, 2] >= -0.15) & (glob[:, 2] <= h + 0.15)).sum()
            # dropout and noise move a few points; spurious rain returns can land in a box
            assert inside >= 0.8 * a["num_lidar_pts"] - 2, (a["token"], inside, a["num_lidar_pts"])
            dist = np.hypot(*(np.array(a["translation"][:2]) - pose["translation"][:2]))
            if dist < 15.0 and a["num_lidar_pts"] > 0:
                seen_close += 1
            checked += 1
    assert checked > 50 and seen_close > 5


def test_bad_arguments_are_domain_errors(tmp_path, built):
    from curation.errors import ActiveADError

    with pytest.raises(ActiveADError, match="clips"):
        build_pool(str(tmp_path / "x"), clips=0, progress=False)
    with pytest.raises(ActiveADError, match="already exists"):
        build_pool(built[0], clips=1, progress=False)
    for bad in (0.0, 9.0, float("nan")):
        with pytest.raises(ActiveADError, match=r"--traffic must be between 0.25 and 4.0 .*got"):
            build_pool(str(tmp_path / "t"), clips=1, progress=False, traffic=bad)
    for bad in (10, 5000):
        with pytest.raises(ActiveADError, match=r"--azimuths must be an integer between 36 and 2160 .*got"):
            build_pool(str(tmp_path / "t"), clips=1, progress=False, azimuths=bad)
    assert not os.path.exists(tmp_path / "t")


def test_traffic_and_azimuths(built, tmp_path):
    """The same seed with twice the demand and twice the LiDAR columns (half the clips, for time):
    more agents around the ego, more returns per sweep, both recorded."""
    out, base = built
    dense = str(tmp_path / "dense")
    s = build_pool(dense, clips=CLIPS // 2, seed=3, workers=2, progress=False, traffic=2.0, azimuths=360)
    assert (s["traffic"], s["azimuths"], base["traffic"], base["azimuths"]) == (2.0, 360, 1.0, 180)
    assert s["annotations"] / s["clips"] > 1.5 * base["annotations"] / base["clips"]   # 2.2x when written
    assert s["lidar_points"] / s["clips"] > 1.5 * base["lidar_points"] / base["clips"]  # 2.1x
    with open(os.path.join(dense, ".complete")) as f:
        assert f.read().split()[-2:] == ["traffic=2", "azimuths=360"]
    with open(os.path.join(out, ".complete")) as f:
        assert "traffic" not in f.read()
    from curation.cli.pool_cmds import format_info
    from curation.pool import load_pool

    first = format_info(load_pool(dense, VERSION, progress=False)).splitlines()[0]
    assert first.endswith("; simulated: seed 3, traffic 2×, 360 LiDAR azimuths")
    first = format_info(load_pool(out, VERSION, progress=False)).splitlines()[0]
    assert first.endswith("; simulated: seed 3, traffic 1×, 180 LiDAR azimuths")


def test_same_seed_and_sweeps_between_key_frames(built, tmp_path):
    """The same seed with one worker (the fixture has two) and --sweeps 2: every file of the key
    frames byte for byte the same (the same seed gives the same bytes whatever the worker count),
    two sweeps in every 0.5 s interval as non-key sample_data on the key frames' chain (the devkit's
    multi-sweep reader walks it), read back by load_lidar_sweeps and stacked by the BEV when its
    history step asks for them."""
    out, base = built
    sw = str(tmp_path / "sweeps")
    s = build_pool(sw, clips=CLIPS, seed=3, workers=1, progress=False, sweeps=2)
    assert s["sweeps"] == 2 and base["sweeps"] == 0
    a, b = _digests(out), _digests(sw)
    between = {k for k in b if k.startswith("sweeps/")}
    assert len(between) == CLIPS * 39 * 2 and set(b) - set(a) == between and set(a) <= set(b)
    changed = {k for k in a if a[k] != b[k]}  # the key frames' LiDAR, boxes, maps, scenes: identical
    assert changed == {f"{VERSION}/sample_data.json", f"{VERSION}/ego_pose.json", ".complete", ".activead-build"}
    # the two tables that gain the sweeps: the key frames' records the same but for the chain's links
    key = {d["token"]: d for d in _table(sw, "sample_data") if d["is_key_frame"]}
    links = ("prev", "next")
    assert {t: {f: v for f, v in d.items() if f not in links} for t, d in key.items()} == \
        {d["token"]: {f: v for f, v in d.items() if f not in links} for d in _table(out, "sample_data")}
    poses = {p["token"]: p for p in _table(sw, "ego_pose")}
    assert all(poses[p["token"]] == p for p in _table(out, "ego_pose"))
    with open(os.path.join(sw, ".complete")) as f:
        assert f.read().split()[-1] == "sweeps=2"

    from curation.cli.pool_cmds import format_info
    from curation.pool import load_pool
    from curation.pool.nuscenes import load_lidar_sweeps
    from model.bev import BEVConfig, clip_bev

    pool = load_pool(sw, VERSION, progress=False)
    assert format_info(pool).splitlines()[0].endswith("180 LiDAR azimuths, 2 sweeps between key frames")
    ls = load_lidar_sweeps(sw, VERSION)
    assert len(ls.sample_token) == CLIPS * 39 * 2
    fr = pool.frames.set_index("sample_token")
    dt = fr.loc[ls.sample_token, "timestamp_us"].to_numpy() - ls.timestamp_us  # tied to the nearest key frame
    assert set(np.unique(dt).tolist()) == {-166_667, 166_667}
    # a sweep's ego pose lies between its key frames' (the ego moves at most ~20 m/s)
    key_xy = fr.loc[ls.sample_token, ["x", "y"]].to_numpy()
    assert np.hypot(*(ls.pose[:, :2] - key_xy).T).max() < 12.0
    assert len(load_lidar_sweeps(out, VERSION).sample_token) == 0

    clip = pool.clips.index[0]
    keyed = clip_bev(pool, clip, BEVConfig())
    assert np.array_equal(keyed, clip_bev(load_pool(out, VERSION, progress=False), clip, BEVConfig()))
    stepped = clip_bev(pool, clip, BEVConfig(history_step_s=1 / 6))
    assert np.array_equal(stepped & 0x3F, keyed & 0x3F)          # the current sweep's planes are the same
    assert not np.array_equal(stepped >> 6, keyed >> 6)           # the history planes show other sweeps
    assert not (stepped[0] >> 6).any()                            # nothing before the clip's first key frame

    nus = pytest.importorskip("nuscenes.nuscenes")
    from nuscenes.utils.data_classes import LidarPointCloud

    nusc = nus.NuScenes(version=VERSION, dataroot=sw, verbose=False)
    sample = nusc.get("sample", nusc.get("sample", nusc.scene[0]["first_sample_token"])["next"])
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=4)
    assert np.allclose(np.unique(np.round(times, 3)), [0.0, 0.167, 0.333, 0.5])


def test_bad_sweeps_is_one_line(tmp_path):
    from curation.errors import ActiveADError
    for bad in (-1, 10, 1.5, True):
        with pytest.raises(ActiveADError, match=r"--sweeps must be an integer between 0 and 9 .*got"):
            build_pool(str(tmp_path / "t"), clips=1, progress=False, sweeps=bad)
    assert not os.path.exists(tmp_path / "t")


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_a_killed_build_leaves_no_workers_running(tmp_path):
    """SIGKILL to the build: its worker processes notice within half a second (a watch thread each,
    whatever the worker is doing) and end, instead of going on writing into the folder."""
    import signal
    import subprocess
    import sys
    import time

    from tests.procs import alive, children

    code = (f"from curation.sim import build_pool; build_pool({str(tmp_path / 'p')!r}, clips=40, seed=5, "
            f"workers=2, progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))))
    workers: set[int] = set()
    try:
        deadline = time.time() + 60
        while time.time() < deadline and len(workers) < 3:   # two workers and the resource tracker
            workers = children(proc.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the build started no workers"
        time.sleep(3)                                         # inside their SUMO runs
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 45
        while time.time() < deadline and any(alive(w) for w in workers):
            time.sleep(0.5)
        assert not any(alive(w) for w in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in workers:   # a failed run leaves none behind either
            if alive(w):
                os.kill(w, signal.SIGKILL)
