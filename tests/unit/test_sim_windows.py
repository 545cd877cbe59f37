"""Pure parts of the simulated pool: window rules, run planning, CAN interpolation, commands."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.pool import rules
from curation.sim.conditions import CONDITIONS, largest_remainder, plan_runs
from curation.sim.tables import can_pose, commands_of
from curation.sim.windows import CLIP_FRAMES, MAX_JUMP_M, reject_reasons, window_starts


def track(n=120, v=8.0):
    t = np.arange(n) * 0.5
    xy = np.column_stack([v * t, np.zeros(n)])
    return xy, np.full(n, v), np.zeros(n, bool), np.zeros(n, bool)


@given(st.integers(0, 400), st.integers(0, 39))
def test_windows_never_overlap_and_fit(n, phase):
    s = window_starts(n, CLIP_FRAMES, phase)
    assert np.all(np.diff(s) >= CLIP_FRAMES)
    assert np.all(s + CLIP_FRAMES <= n) and np.all(s >= phase)
    assert len(s) == max(0, (n - phase) // CLIP_FRAMES)


def test_clean_track_keeps_every_window():
    xy, v, col, tp = track()
    starts = window_starts(len(xy))
    assert list(starts) == [0, 40, 80]
    assert reject_reasons(xy, v, col, tp, starts).tolist() == [0, 0, 0]


def test_collision_rejects_only_its_window():
    xy, v, col, tp = track()
    col[55] = True
    assert reject_reasons(xy, v, col, tp, window_starts(len(xy))).tolist() == [0, 1, 0]


def test_teleport_and_jump_reject():
    xy, v, col, tp = track()
    tp[10] = True
    xy[90:, 0] += MAX_JUMP_M + 5  # a jump between steps 89 and 90
    assert reject_reasons(xy, v, col, tp, window_starts(len(xy))).tolist() == [2, 0, 2]
    # a jump into the first step of a window happened before it
    xy2, v2, col2, tp2 = track()
    xy2[40:, 0] += 100.0
    assert reject_reasons(xy2, v2, col2, tp2, window_starts(len(xy2))).tolist() == [0, 0, 0]


def test_stopped_the_whole_time_rejects_but_a_stop_inside_does_not():
    xy, v, col, tp = track()
    v[40:80] = 0.0
    v[85:100] = 0.0
    assert reject_reasons(xy, v, col, tp, window_starts(len(xy))).tolist() == [0, 4, 0]


def test_window_past_the_track_is_an_error():
    xy, v, col, tp = track(50)
    with pytest.raises(ValueError):
        reject_reasons(xy, v, col, tp, np.array([20]))


@given(st.integers(0, 5000), st.lists(st.floats(0.01, 10), min_size=1, max_size=6))
def test_largest_remainder_sums_exactly(total, shares):
    q = largest_remainder(total, shares)
    assert sum(q) == total and all(x >= 0 for x in q)
    raw = total * np.array(shares) / sum(shares)
    assert np.all(np.abs(np.array(q) - raw) < 1.0 + 1e-9)


def test_default_plan_has_the_nuscenes_mix_and_separate_runs_per_split():
    plans = plan_runs(1000, seed=0)
    assert sum(p.clips for p in plans) == 1000
    per = {}
    for p in plans:
        per[(p.split, p.condition)] = per.get((p.split, p.condition), 0) + p.clips
    assert per[("train", "DS")] == 490 and per[("train", "DR")] == 126
    assert per[("train", "NS")] == 70 and per[("train", "NR")] == 14
    assert sum(v for (s, _), v in per.items() if s == "val") == 150
    assert per[("val", "NR")] == 3 and per[("test", "NR")] == 3
    assert len({p.seed for p in plans}) == len(plans)  # no two runs share a seed (or agents)
    assert all(p.clips <= 90 for p in plans)
    assert plan_runs(1000, seed=0) == plans and plan_runs(1000, seed=1) != plans


def test_traffic_scales_the_demand_only():
    base, dense = plan_runs(1000, seed=0), plan_runs(1000, seed=0, traffic=2.0)
    assert all(p.traffic == 1.0 for p in base) and all(p.traffic == 2.0 for p in dense)
    assert [(p.split, p.condition, p.seed, p.clips) for p in dense] == [(p.split, p.condition, p.seed, p.clips) for p in base]
    for bad in (0.0, 0.1, 5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="traffic"):
            plan_runs(10, traffic=bad)


def test_rain_and_night_drive_slower_with_longer_headways():
    ds, dr, ns, nr = (CONDITIONS[k] for k in ("DS", "DR", "NS", "NR"))
    for c in (dr, ns, nr):
        assert c.speed_factor < ds.speed_factor and c.tau > ds.tau and c.sigma_add > ds.sigma_add
        assert c.lidar_range < ds.lidar_range and c.dropout > ds.dropout
    assert dr.spurious > 0 and nr.spurious > 0 and ds.spurious == 0


def test_can_pose_matches_the_key_frames_at_50_hz():
    rng = np.random.default_rng(0)
    n = 40
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    speed = np.abs(rng.normal(8, 1, n))
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * speed[:, None] * 0.5, axis=0)
    acc = rng.normal(0, 1, n)
    msgs = can_pose(1_000_000, xy, yaw, speed, acc)
    assert len(msgs) == (n - 1) * 25 + 1
    ut = np.array([m["utime"] for m in msgs])
    assert np.all(np.diff(ut) == 20_000)
    key = np.array([msgs[i * 25] for i in range(n)])
    np.testing.assert_allclose([m["vel"][0] for m in key], speed, atol=1e-4)
    np.testing.assert_allclose([m["pos"][:2] for m in key], xy, atol=1e-4)
    np.testing.assert_allclose(rules.yaw_from_quaternion(np.array([m["orientation"] for m in key])),
                               (yaw + np.pi) % (2 * np.pi) - np.pi, atol=1e-5)
    for m in msgs:
        assert set(m) == {"utime", "pos", "orientation", "vel", "accel", "rotation_rate"}


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 40), st.integers(0, 10_000))
def test_commands_agree_with_the_readers_kernel(n, seed):
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.2, n))
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * rng.uniform(0, 6, (n, 1)), axis=0)
    fut, _ = rules.future_indices(np.zeros(n, np.int64), np.full(n, n))
    expected = rules.command_from_future(rules.to_ego_frame(xy[fut], xy, yaw))
    np.testing.assert_array_equal(commands_of(xy, yaw), expected)
