"""The BEV's history from the sweeps between key frames (BEVConfig.history_step_s), and their reader."""

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import PoolError
from curation.pool import load_nuscenes
from curation.pool.nuscenes import load_lidar_sweeps
from curation.sim.render import interpolate_between
from model.bev import BEVConfig, _Sweeps, history_sources, load_bev
from tests.builder import VERSION, build_dataset, clip_of


def _timeline(n_key: int, between: int) -> _Sweeps:
    """Key frames every 0.5 s with ``between`` sweeps evenly between them (µs), in time order."""
    ts, key = [], []
    for k in range(n_key):
        t0 = k * 500_000
        ts.append(t0)
        key.append(k)
        if k + 1 < n_key:
            for s in range(1, between + 1):
                ts.append(t0 + round(s * 500_000 / (between + 1)))
                key.append(-1)
    n = len(ts)
    return _Sweeps(np.array([""] * n, object), np.array([""] * n, object), np.array(ts, np.int64),
                   np.zeros((n, 3)), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), np.array(key))


def test_without_a_step_the_history_is_the_previous_key_frames():
    sw = _timeline(5, 3)
    src = history_sources(sw, BEVConfig(history=2))
    kf = np.flatnonzero(sw.key >= 0)
    assert src.tolist() == [[-1, -1], [kf[0], -1], [kf[1], kf[0]], [kf[2], kf[1]], [kf[3], kf[2]]]


@settings(max_examples=60, deadline=None)
@given(n_key=st.integers(1, 6), between=st.integers(0, 9), step=st.floats(0.05, 1.2), history=st.integers(1, 3))
def test_each_history_plane_is_the_nearest_earlier_sweep_within_half_a_step(n_key, between, step, history):
    sw = _timeline(n_key, between)
    src = history_sources(sw, BEVConfig(history=history, history_step_s=step))
    kf = np.flatnonzero(sw.key >= 0)
    assert src.shape == (n_key, history)
    for i, s in enumerate(kf):
        for k in range(history):
            target = sw.ts[s] - (k + 1) * step * 1e6
            earlier = np.flatnonzero(sw.ts < sw.ts[s])
            ok = earlier[np.abs(sw.ts[earlier] - target) <= step * 1e6 / 2]
            if src[i, k] < 0:
                assert len(ok) == 0
            else:
                j = src[i, k]
                assert sw.ts[j] < sw.ts[s] and j in ok
                assert abs(sw.ts[j] - target) == np.abs(sw.ts[ok] - target).min()


def test_interpolation_takes_the_agents_seen_at_both_key_frames_and_the_short_way_round():
    frame = np.array([0, 0, 1, 1])
    agent = np.array([0, 1, 1, 2])
    obs = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, np.pi - 0.1], [12.0, 2.0, -np.pi + 0.1], [5.0, 5.0, 0.0]])
    ids, pose = interpolate_between(frame, agent, obs, 1, 0.5)
    assert ids.tolist() == [1]
    assert np.allclose(pose[0, :2], [11.0, 1.0])
    assert np.isclose(np.cos(pose[0, 2]), -1.0)          # through pi, not through 0


@pytest.fixture
def own(tmp_path):
    root = str(tmp_path / "ds")
    build_dataset(root)
    return root


def test_the_builders_sweeps_are_read_with_their_own_poses(own):
    sw = load_lidar_sweeps(own, VERSION)
    pool = load_nuscenes(own, VERSION)
    assert len(sw.token) == len(pool.frames) - len(pool.clips)      # one sweep after every key frame but the last
    fr = pool.frames.set_index("sample_token")
    assert (sw.timestamp_us - fr.loc[sw.sample_token, "timestamp_us"].to_numpy() == 250_000).all()
    assert all(p.startswith("sweeps/LIDAR_TOP/") for p in sw.lidar_path)
    assert np.isfinite(sw.pose).all() and sw.lidar2ego_rotation.shape == (len(sw.token), 4)


def _edit_sweep(root, fn):
    p = os.path.join(root, VERSION, "sample_data.json")
    recs = json.load(open(p))
    rec = next(r for r in recs if not r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
    fn(rec, recs)
    json.dump(recs, open(p, "w"), indent=0)
    return rec


def test_a_sweep_path_outside_the_dataroot_is_one_error(own):
    rec = _edit_sweep(own, lambda r, _: r.update(filename="../../etc/passwd"))
    with pytest.raises(PoolError, match="not a path inside the dataroot") as e:
        load_lidar_sweeps(own, VERSION)
    assert (e.value.token, e.value.field) == (rec["token"], "filename")


def test_a_sweep_without_its_ego_pose_is_one_error(own):
    rec = _edit_sweep(own, lambda r, _: r.update(ego_pose_token="nopose"))
    with pytest.raises(PoolError, match="nopose") as e:
        load_lidar_sweeps(own, VERSION)
    assert (e.value.token, e.value.field) == (rec["token"], "ego_pose_token")


def test_a_missing_sweep_file_names_it_and_a_written_one_is_stacked(own):
    pool = load_nuscenes(own, VERSION)
    clip = clip_of(pool, "scene-0005")
    cfg = BEVConfig(history_step_s=0.25)
    with pytest.raises(PoolError, match="sweeps/LIDAR_TOP/.* does not exist"):
        load_bev(pool, [clip], cfg, progress=False)
    sw = load_lidar_sweeps(own, VERSION)
    toks = set(pool.frames.loc[pool.frame_rows([clip]), "sample_token"])
    for rel, tok in zip(sw.lidar_path, sw.sample_token, strict=True):
        if tok in toks:   # every sweep of the clip: one return 1 m high, 8 m ahead of the LiDAR
            os.makedirs(os.path.dirname(os.path.join(own, rel)), exist_ok=True)
            np.array([[0.0, 8.0, 1.0, 50.0, 0.0]], np.float32).tofile(os.path.join(own, rel))
    keyed = load_bev(pool, [clip], BEVConfig(), progress=False)
    stepped = load_bev(pool, [clip], cfg, progress=False)
    assert np.array_equal(stepped & 0x3F, keyed & 0x3F)
    assert not (stepped[0] >> 6).any()                    # no sweep before the first key frame
    # frame 1's first history plane is the sweep 0.25 s before it; its second, frame 0 (0.5 s)
    assert ((stepped[1] >> 6) & 1).sum() == 1 and np.array_equal((stepped[1] >> 7) & 1, (keyed[1] >> 6) & 1)


@pytest.mark.parametrize("bad", [-0.1, 11.0, float("nan"), True, "0.2"])
def test_a_bad_history_step_is_one_line(bad):
    from curation.errors import ActiveADError
    from curation.planner import get_planner
    with pytest.raises(ActiveADError, match=r"^planner 'motion-bev': LidarBEVConfig: option 'history_step_s': .* (is outside \[0, 10\]|is not "
                                            r"a finite number)$"):
        get_planner("motion-bev", history_step_s=bad)
    assert get_planner("lidar-bev", history_step_s=0.25).config.bev.history_step_s == 0.25


def test_bench_planner_keys_its_rows_by_the_history_step():
    from tests.builder import bench_script
    P = bench_script("planner")
    row = {"planner": "motion-bev", "labels": True, "budget": 1.0, "seed": 0, "eval_split": "val"}
    assert P.row_key(row) == P.row_key({**row, "history_step_s": 0.0})          # rows from before the option
    assert P.row_key(row) != P.row_key({**row, "history_step_s": 0.1})


def test_of_two_equally_near_sweeps_the_older_is_taken():
    sw = _timeline(3, 4)                                  # sweeps every 0.1 s
    src = history_sources(sw, BEVConfig(history=2, history_step_s=0.25))
    s = np.flatnonzero(sw.key >= 0)[2]
    assert ((sw.ts[s] - sw.ts[src[2]]) / 1e6).round(3).tolist() == [0.3, 0.5]   # 0.2 and 0.3 tie for 0.25
