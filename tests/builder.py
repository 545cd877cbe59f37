"""A small nuScenes-format dataset with known answers, used by the whole suite.

Each scene is an ego path given as a function of time, sampled at 50 Hz for the CAN bus ``pose``
messages and at 2 Hz for the key frames. Agents (a lead car, a crossing pedestrian, a parked
truck, a cyclist) are tracked across frames as instances; LiDAR sweeps hold ground rings and
points on the agents' boxes.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from curation.pool.writer import NuScenesWriter, atomic_write_json

KEYFRAME_DT = 0.5
CAN_DT = 0.02
T0_US = 1_600_000_000_000_000
LIDAR_T = (0.943713, 0.0, 1.84023)
LIDAR_Q = (math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4))  # x right, y forward
VERSION = "v1.0-test"


def quat_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def path_straight(t, v=8.0):
    return np.stack([v * t, np.zeros_like(t)], -1)


def path_turn(t, sign, v=6.0, t_on=8.0, radius=12.0):
    """Straight, then a quarter circle of ``radius`` (sign +1 left, -1 right), then straight."""
    s = v * t
    s_on = v * t_on
    arc = radius * math.pi / 2
    x = np.where(s < s_on, s, 0.0)
    y = np.zeros_like(s)
    on = (s >= s_on) & (s < s_on + arc)
    th = (s[on] - s_on) / radius
    x[on] = s_on + radius * np.sin(th)
    y[on] = sign * radius * (1 - np.cos(th))
    after = s >= s_on + arc
    x[after] = s_on + radius
    y[after] = sign * (radius + (s[after] - s_on - arc))
    return np.stack([x, y], -1)


def path_lane_changes(t, v=10.0, width=3.5):
    """Left lane change at 4-7 s, back right at 13-16 s."""
    lat = width * _smoothstep((t - 4.0) / 3.0) - width * _smoothstep((t - 13.0) / 3.0)
    return np.stack([v * t, lat], -1)


def path_creep(t, v=0.4):
    return np.stack([v * t, np.zeros_like(t)], -1)


@dataclass
class SceneSpec:
    name: str
    description: str
    path: object
    n_keyframes: int = 40
    can: bool = True
    split: str | None = "train"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # global x, y, heading of the path start


SCENES = (
    SceneSpec("scene-0001", "Day, straight road, following a van, parked truck", path_straight,
              origin=(100.0, 200.0, 0.3)),
    SceneSpec("scene-0002", "Night, intersection, turn left, peds crossing",
              lambda t: path_turn(t, +1.0), can=False, origin=(300.0, 100.0, 1.2)),
    SceneSpec("scene-0003", "Rain, intersection, turn right, cyclist", lambda t: path_turn(t, -1.0),
              split="val", origin=(-50.0, 20.0, -2.0)),
    SceneSpec("scene-0004", "Night, after rain, lane change left, overtake, lane change right",
              path_lane_changes, origin=(0.0, -400.0, 0.0)),
    SceneSpec("scene-0005", "Night, rain, waiting at traffic light", path_creep, n_keyframes=5,
              split="val", origin=(500.0, 500.0, 2.5)),
    SceneSpec("scene-0006", "Construction zone, straight, high speed", lambda t: path_straight(t, 14.0),
              can=False, split=None, origin=(-300.0, -300.0, -0.7)),
)


@dataclass
class Truth:
    """What the reader must recover, per scene name."""

    xy: dict = field(default_factory=dict)        # (N, 2) global key-frame positions
    yaw: dict = field(default_factory=dict)       # (N,)
    speed: dict = field(default_factory=dict)     # (N,) true speed at the key frames
    split: dict = field(default_factory=dict)
    can: dict = field(default_factory=dict)
    sample_tokens: dict = field(default_factory=dict)
    agents: dict = field(default_factory=dict)    # scene -> list of (category, (N, 2) global xy)


def _pose(spec: SceneSpec, t: np.ndarray):
    """Global xy (T, 2), yaw (T,), speed (T,), accel (T,), yaw rate (T,) along the path."""
    eps = 1e-3
    local = spec.path(t)
    d = (spec.path(t + eps) - spec.path(t - eps)) / (2 * eps)
    dd = (spec.path(t + eps) - 2 * local + spec.path(t - eps)) / eps**2
    speed = np.linalg.norm(d, axis=1)
    heading_local = np.arctan2(d[:, 1], d[:, 0])
    yaw_rate = (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.maximum(speed**2, 1e-9)
    accel = (d * dd).sum(1) / np.maximum(speed, 1e-9)
    ox, oy, oh = spec.origin
    c, s = math.cos(oh), math.sin(oh)
    xy = np.stack([ox + c * local[:, 0] - s * local[:, 1], oy + s * local[:, 0] + c * local[:, 1]], -1)
    return xy, heading_local + oh, speed, accel, yaw_rate


def _box_points(center, yaw, size, rng, n=60):
    """Points on the faces of a box (global): center (3), yaw, size [w, l, h]."""
    w, length, h = size
    u = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.array([length, w, h])
    face = rng.integers(0, 2, size=n)
    u[face == 0, 0] = np.sign(u[face == 0, 0]) * length / 2
    u[face == 1, 1] = np.sign(u[face == 1, 1]) * w / 2
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([center[0] + c * u[:, 0] - s * u[:, 1], center[1] + s * u[:, 0] + c * u[:, 1],
                     center[2] + u[:, 2]], -1)


def _to_lidar(points_global, ego_xy, ego_yaw):
    """Global points (M, 3) into the LIDAR_TOP frame (x right, y forward) of an ego pose."""
    d = points_global[:, :2] - ego_xy
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    ex, ey = c * d[:, 0] + s * d[:, 1] - LIDAR_T[0], -s * d[:, 0] + c * d[:, 1] - LIDAR_T[1]
    return np.stack([-ey, ex, points_global[:, 2] - LIDAR_T[2]], -1)


def random_scenes(n: int, seed: int = 0, first: int = 100) -> list[SceneSpec]:
    """``n`` more scenes with random manoeuvres, speeds, conditions and splits (about 70/30 train/val)."""
    rng = np.random.default_rng(seed + 12345)
    conds = ["Day, clear", "Rain, wet road", "Night, dark street", "Night, rain, glare"]
    out = []
    for i in range(n):
        kind = rng.choice(["straight", "left", "right", "lanes", "creep"], p=[0.45, 0.17, 0.17, 0.13, 0.08])
        v = float(rng.uniform(3.0, 14.0))
        if kind == "straight":
            path = partial(path_straight, v=v)
        elif kind in ("left", "right"):
            t_on, r = float(rng.uniform(2.0, 12.0)), float(rng.uniform(8.0, 20.0))
            path = partial(path_turn, sign=1.0 if kind == "left" else -1.0, v=min(v, 8.0), t_on=t_on, radius=r)
        elif kind == "lanes":
            path = partial(path_lane_changes, v=v)
        else:
            path = partial(path_creep, v=float(rng.uniform(0.1, 1.0)))
        cond = conds[int(rng.choice(4, p=[0.6, 0.2, 0.15, 0.05]))]
        out.append(SceneSpec(f"scene-{first + i:04d}", f"{cond}, {kind}", path,
                             can=bool(rng.random() < 0.7), split="train" if rng.random() < 0.7 else "val",
                             origin=(float(rng.uniform(-2000, 2000)), float(rng.uniform(-2000, 2000)),
                                     float(rng.uniform(-3.1, 3.1)))))
    return out


def build_dataset(dataroot: str, version: str = VERSION, lidar: bool = True, seed: int = 0,
                  extra_scenes: int = 0) -> Truth:
    """Write the test dataset under ``dataroot`` and return the known answers.

    ``extra_scenes`` adds that many random scenes (see :func:`random_scenes`) after the six fixed ones.
    """
    rng = np.random.default_rng(seed)
    scenes = list(SCENES) + random_scenes(extra_scenes, seed)
    w = NuScenesWriter(dataroot, version, namespace=f"test-{seed}")
    lidar_sensor = w.add_sensor("LIDAR_TOP", "lidar")
    cam_sensor = w.add_sensor("CAM_FRONT", "camera")
    lidar_cs = w.add_calibrated_sensor(lidar_sensor, LIDAR_T, LIDAR_Q)
    cam_cs = w.add_calibrated_sensor(cam_sensor, (1.7, 0.0, 1.5), (0.5, -0.5, 0.5, -0.5),
                                     [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    logs = [w.add_log("boston-seaport", "log-a"), w.add_log("singapore-onenorth", "log-b")]
    w.add_map(logs, np.full((64, 64), 255, dtype=np.uint8))
    truth = Truth()
    t_start = T0_US
    for k, spec in enumerate(scenes):
        n = spec.n_keyframes
        t_key = np.arange(n) * KEYFRAME_DT
        xy, yaw, speed, accel, yaw_rate = _pose(spec, t_key)
        ts = t_start + np.round(t_key * 1e6).astype(np.int64)
        trans = np.c_[xy, np.zeros(n)]
        rots = [quat_yaw(a) for a in yaw]
        # agents: a lead car 15 m ahead on the path, a pedestrian crossing, a parked truck, a cyclist
        lead_t = t_key + 15.0 / max(float(speed.mean()), 1.0)
        lead_xy, lead_yaw, *_ = _pose(spec, lead_t)
        ped_xy = xy[n // 2] + np.array([[math.cos(yaw[n // 2] + 1.3), math.sin(yaw[n // 2] + 1.3)]]) * (
            8.0 - 1.2 * t_key[:, None] + 6.0)
        truck_xy = np.repeat(xy[:1] + 30.0 * np.array([[math.cos(yaw[0] + 0.2), math.sin(yaw[0] + 0.2)]]), n, 0)
        cyc_xy, cyc_yaw, *_ = _pose(spec, np.maximum(t_key - 2.0, 0.0))
        cyc_xy = cyc_xy + 2.5 * np.stack([np.cos(cyc_yaw + math.pi / 2), np.sin(cyc_yaw + math.pi / 2)], -1)
        agents = [("vehicle.car", lead_xy, lead_yaw, (1.9, 4.6, 1.6)),
                  ("human.pedestrian.adult", ped_xy, np.full(n, yaw[n // 2] + 1.3 + math.pi), (0.7, 0.7, 1.75)),
                  ("vehicle.truck", truck_xy, np.full(n, yaw[0] + 0.2), (2.5, 7.5, 3.2)),
                  ("vehicle.bicycle", cyc_xy, cyc_yaw, (0.6, 1.8, 1.5))]
        points = None
        if lidar:
            points = []
            for i in range(n):
                ring_r = rng.uniform(3, 40, size=400)
                ang = rng.uniform(-math.pi, math.pi, size=400)
                ground = np.stack([xy[i, 0] + ring_r * np.cos(ang), xy[i, 1] + ring_r * np.sin(ang),
                                   np.zeros(400)], -1)
                parts = [ground] + [_box_points((a_xy[i, 0], a_xy[i, 1], size[2] / 2), a_yaw[i], size, rng)
                                    for _, a_xy, a_yaw, size in agents]
                g = np.concatenate(parts)
                pl = _to_lidar(g, xy[i], yaw[i])
                inten = rng.uniform(0, 100, size=(len(pl), 1))
                ring = rng.integers(0, 32, size=(len(pl), 1)).astype(np.float64)
                points.append(np.hstack([pl, inten, ring]))
        scene_tok, s_toks = w.add_scene(spec.name, spec.description, logs[k % 2], ts, trans, rots, lidar_cs,
                                        lidar_points=points)
        # a non-key-frame lidar sweep and a camera frame per sample, as in real nuScenes
        for i, s_tok in enumerate(s_toks):
            w.add_sample_data(s_tok, cam_cs, int(ts[i]) + 10_000, trans[i], rots[i],
                              f"samples/CAM_FRONT/{spec.name}__{ts[i]}.jpg", True, fileformat="jpg")
            if i + 1 < n:
                mid = 0.5 * (trans[i] + trans[i + 1])
                w.add_sample_data(s_tok, lidar_cs, int(ts[i]) + 250_000, mid, rots[i],
                                  f"sweeps/LIDAR_TOP/{spec.name}__{ts[i] + 250_000}.pcd.bin", False)
        for cat, a_xy, a_yaw, size in agents:
            inst = w.add_instance(cat)
            for i, s_tok in enumerate(s_toks):
                w.add_annotation(s_tok, inst, (a_xy[i, 0], a_xy[i, 1], size[2] / 2), size, quat_yaw(a_yaw[i]),
                                 num_lidar_pts=60)
        if spec.can:
            t_can = np.arange(-0.5, (n - 1) * KEYFRAME_DT + 0.5 + 1e-9, CAN_DT)
            cxy, cyaw, cv, ca, cr = _pose(spec, t_can)
            msgs = [{"utime": int(t_start + round(tc * 1e6)), "pos": [float(p[0]), float(p[1]), 0.0],
                     "orientation": list(quat_yaw(float(h))), "vel": [float(v), 0.0, 0.0],
                     "accel": [float(a), 0.0, 9.81], "rotation_rate": [0.0, 0.0, float(r)]}
                    for tc, p, h, v, a, r in zip(t_can, cxy, cyaw, cv, ca, cr)]
            w.add_can_pose(spec.name, msgs)
        truth.xy[spec.name], truth.yaw[spec.name], truth.speed[spec.name] = xy, yaw, speed
        truth.split[spec.name], truth.can[spec.name] = spec.split, spec.can
        truth.sample_tokens[spec.name] = s_toks
        truth.agents[spec.name] = [(cat, a_xy) for cat, a_xy, _, _ in agents]
        t_start = int(ts[-1]) + 60_000_000
    w.write()
    splits: dict[str, list[str]] = {}
    for spec in scenes:
        if spec.split:
            splits.setdefault(spec.split, []).append(spec.name)
    atomic_write_json(os.path.join(dataroot, version, "splits.json"), splits, indent=None)
    return truth


def bench_script(name: str):
    """``bench/<name>.py`` loaded as a module (the bench scripts are not a package), for tests of
    their functions."""
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def clip_of(pool, scene_name: str) -> str:
    """The clip id (scene token) of a scene by name."""
    return pool.clips.index[pool.clips["scene_name"] == scene_name][0]


def random_outputs(pool, seed: int = 0, embedding: bool = True):
    """Seeded PlannerOutputs on every key frame of ``pool``: plans = recorded future + N(0, 1 m),
    two agents per frame with K = 4 modes, and a 6-d embedding (unless ``embedding`` is False)."""
    from curation.outputs import PlannerOutputs
    rng = np.random.default_rng(seed)
    F = len(pool.frames)
    A = 2 * F
    p = rng.random((A, 4)) + 0.05
    return PlannerOutputs(sample_token=pool.frames["sample_token"].to_numpy(),
                          ego_plan=np.repeat(pool.ego_fut[:, None], 3, 1) + rng.normal(0, 1, (F, 3, 6, 2)),
                          agent_offsets=np.arange(F + 1) * 2, agent_xy=rng.normal(0, 8, (A, 2)),
                          agent_score=rng.random(A), agent_class=rng.integers(0, 3, A),
                          agent_traj=rng.normal(0, 8, (A, 4, 6, 2)), agent_mode_prob=p / p.sum(1, keepdims=True),
                          embedding=rng.normal(size=(F, 6)) if embedding else None)


def npy_header(shape, descr="<f8", fortran_order: bool = False) -> bytes:
    """A version 1.0 ``.npy`` header that claims ``shape`` of ``descr`` (no data: a test adds what it plants)."""
    import io

    from numpy.lib import format as npformat

    buf = io.BytesIO()
    npformat.write_array_header_1_0(buf, {"descr": descr, "fortran_order": fortran_order, "shape": shape})
    return buf.getvalue()
