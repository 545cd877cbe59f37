"""The LiDAR ray caster: exact against a dense reference, occlusion, frames, ground."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.sim.lidar import GROUND, NOTHING, LidarSpec, cast, sensor_origin, sweep

SPEC = LidarSpec(azimuths=120, dropout=0.0, range_noise_m=0.0)


def dense_reference(origin, dirs, boxes, range_m):
    """Every ray against every box and the ground, no culling."""
    n = len(dirs)
    dist = np.full(n, np.inf)
    hit = np.full(n, NOTHING)
    down = dirs[:, 2] < -1e-9
    tg = np.full(n, np.inf)
    tg[down] = -origin[2] / dirs[down, 2]
    g = tg <= range_m
    dist[g], hit[g] = tg[g], GROUND
    for b, (cx, cy, cz, ln, wd, ht, yaw) in enumerate(boxes):
        c, s = math.cos(yaw), math.sin(yaw)
        o = origin - np.array([cx, cy, cz])
        po = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]])
        pd = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], 1)
        half = np.array([ln, wd, ht]) / 2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t1, t2 = (-half - po) / pd, (half - po) / pd
        t1 = np.where(np.isnan(t1), -np.inf, t1)
        t2 = np.where(np.isnan(t2), np.inf, t2)
        tmin, tmax = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        ok = (tmax >= tmin) & (tmin > 1e-6) & (tmin <= range_m) & (tmin < dist)
        dist[ok], hit[ok] = tmin[ok], b
    return dist, hit


box = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.5, 12), st.floats(0.5, 12),
                st.floats(0.5, 20), st.floats(-math.pi, math.pi))


@settings(max_examples=60, deadline=None)
@given(st.lists(box, min_size=1, max_size=12), st.floats(-math.pi, math.pi), st.floats(0, 0.05))
def test_culled_cast_equals_dense_reference(raw, heading, az_offset):
    boxes = np.array([(x, y, h / 2, ln, w, h, yaw) for x, y, ln, w, h, yaw in raw])
    origin = np.array([0.3, -0.2, 1.84])
    dist, hit, dirs, _ = cast(origin, heading, boxes, SPEC, az_offset)
    ref_d, ref_h = dense_reference(origin, dirs, boxes, SPEC.range_m)
    np.testing.assert_array_equal(np.isfinite(dist), np.isfinite(ref_d))
    f = np.isfinite(dist)
    np.testing.assert_allclose(dist[f], ref_d[f], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(hit, ref_h)  # ties go to the lowest box index in both


def test_agent_in_front_is_seen_and_one_behind_a_bus_is_not():
    ego_xy, yaw = np.array([100.0, 50.0]), 0.7
    o = sensor_origin(ego_xy, yaw)
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    car = (*(o[:2] + 15 * fwd), 0.8, 4.5, 1.8, 1.6, yaw)
    bus = (*(o[:2] + 25 * fwd + 8 * np.array([-fwd[1], fwd[0]])), 1.55, 12.0, 2.55, 3.1, yaw)
    hidden = (*(o[:2] + 35 * fwd + 8 * np.array([-fwd[1], fwd[0]]) * 35 / 25), 0.8, 4.5, 1.8, 1.6, yaw)
    boxes = np.array([car, bus, hidden])
    rng = np.random.default_rng(0)
    pts, counts = sweep(o, yaw, boxes, np.array([60.0, 60.0, 60.0]), LidarSpec(), rng)
    assert counts[0] > 20 and counts[1] > 20
    assert counts[2] == 0
    # without the bus the hidden car is seen
    _, counts2 = sweep(o, yaw, boxes[[0, 2]], np.array([60.0, 60.0]), LidarSpec(), rng)
    assert counts2[1] >= 3


def test_points_are_in_the_lidar_frame_x_right_y_forward():
    yaw = -2.1
    o = sensor_origin(np.array([10.0, 20.0]), yaw)
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    wall = np.array([(*(o[:2] + 10 * fwd), 5.0, 1.0, 30.0, 10.0, yaw)])  # a wall 10 m ahead
    pts, counts = sweep(o, yaw, wall, np.array([50.0]), SPEC, np.random.default_rng(1))
    on_wall = np.abs(pts[:, 1] - 9.5) < 1e-3
    assert on_wall.sum() == counts[0] > 0
    assert np.all(np.abs(pts[on_wall, 0]) <= 15.0 + 1e-6)
    # ground returns lie on z = -sensor height
    ground = pts[~on_wall]
    np.testing.assert_allclose(ground[:, 2], -1.84023, atol=1e-4)
    assert pts.dtype == np.float32 and pts.shape[1] == 5
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))


def test_ground_ring_distance():
    spec = LidarSpec(azimuths=8, dropout=0.0, range_noise_m=0.0)
    dist, hit, dirs, ring = cast(np.array([0.0, 0.0, 2.0]), 0.0, np.zeros((0, 7)), spec)
    e = spec.elevations[ring]
    exp = np.where(e < 0, 2.0 / np.sin(-np.minimum(e, -1e-12)), np.inf)  # slant range
    exp[exp > spec.range_m] = np.inf
    np.testing.assert_allclose(dist, exp)
    assert ((hit == GROUND) == np.isfinite(exp)).all()


def test_rain_adds_spurious_near_returns_and_night_shortens_range():
    o = np.array([0.0, 0.0, 1.84])
    rng = np.random.default_rng(3)
    dry, _ = sweep(o, 0.0, np.zeros((0, 7)), np.zeros(0), LidarSpec(), rng)
    wet, _ = sweep(o, 0.0, np.zeros((0, 7)), np.zeros(0), LidarSpec(spurious=0.02, dropout=0.1), rng)
    short, _ = sweep(o, 0.0, np.zeros((0, 7)), np.zeros(0), LidarSpec(range_m=20.0), rng)
    near = lambda p: int((np.hypot(p[:, 0], p[:, 1]) < 3.0).sum())  # noqa: E731
    assert near(wet) > near(dry)
    assert np.hypot(short[:, 0], short[:, 1]).max() <= 20.5 < np.hypot(dry[:, 0], dry[:, 1]).max()
