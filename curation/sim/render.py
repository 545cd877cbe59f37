"""Per clip: add the parked cars it passes, cast its LiDAR sweeps, write them as ``.pcd.bin``.

Runs in worker processes (numpy only). Output: :class:`RenderedClip`, the clip's agents with the
number of LiDAR returns on every annotated box.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from curation.io import atomic_write_bytes
from curation.pool.rules import wrap_pi
from curation.sim.conditions import CONDITIONS
from curation.sim.lidar import DEFAULT_AZIMUTHS, LidarSpec, sensor_origin, sweep
from curation.sim.town import PARKED_SIZES, Town
from curation.sim.traffic import CLASSES, RADIUS_M, SimClip

PARKED_CLASS = 0
CLASS_INTENSITY = np.array([60.0, 70.0, 70.0, 40.0, 25.0])
BUILDING_INTENSITY = 35.0
EGO_BACK_M = 0.5  # the ego origin sits this far behind the ego box centre (VAD's ego box offset)


def lidar_spec(condition: str, azimuths: int = DEFAULT_AZIMUTHS) -> LidarSpec:
    c = CONDITIONS[condition]
    return LidarSpec(azimuths=azimuths, range_m=c.lidar_range, range_noise_m=c.range_noise,
                     dropout=c.dropout, spurious=c.spurious)


@dataclass
class RenderedClip:
    """A clip's annotated agents, the simulated ones then the parked ones.

    agent_cls (A,), agent_size (A, 3) w, l, h, agent_parked (A,) bool; obs_frame, obs_agent (M,),
    obs (M, 4) x, y, yaw, speed; obs_pts (M,) LiDAR returns on that box; points (40,) returns per
    sweep; lidar_files (40,) paths relative to the dataroot. The sweeps between key frames (``sweeps``
    per interval, none by default): sweep_files (S,) paths, sweep_ts (S,) int µs, sweep_pose (S, 3)
    ego origin x, y (global m), yaw (rad), sweep_frame (S,) the key frame nearest to each.
    """

    sim: SimClip
    agent_cls: np.ndarray
    agent_size: np.ndarray
    agent_parked: np.ndarray
    obs_frame: np.ndarray
    obs_agent: np.ndarray
    obs: np.ndarray
    obs_pts: np.ndarray
    points: np.ndarray
    lidar_files: list
    sweep_files: list = field(default_factory=list)
    sweep_ts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sweep_pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sweep_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def ego_origin(clip: SimClip) -> tuple[np.ndarray, np.ndarray]:
    """Ego pose origin (F, 2) and yaw (F,): EGO_BACK_M behind the ego box centre."""
    yaw = clip.ego[:, 2]
    xy = clip.ego[:, :2] - EGO_BACK_M * np.column_stack([np.cos(yaw), np.sin(yaw)])
    return xy, yaw


def add_parked(clip: SimClip, town: Town):
    """Agents and observations with the parked cars within RADIUS_M of the ego appended."""
    p = town.parked
    if len(p) == 0:
        return (clip.agent_cls, clip.agent_size, np.zeros(len(clip.agent_cls), bool), clip.obs_frame,
                clip.obs_agent, clip.obs)
    d = np.hypot(p[None, :, 0] - clip.ego[:, None, 0], p[None, :, 1] - clip.ego[:, None, 1])  # (F, P)
    near = d <= RADIUS_M
    used = np.flatnonzero(near.any(axis=0))
    a0 = len(clip.agent_cls)
    size = np.array([PARKED_SIZES[int(k)] for k in p[used, 3]]).reshape(-1, 3)
    f, j = np.nonzero(near[:, used])
    obs = np.column_stack([p[used[j], 0], p[used[j], 1], p[used[j], 2], np.zeros(len(j))])
    frame = np.concatenate([clip.obs_frame, f])
    agent = np.concatenate([clip.obs_agent, a0 + j])
    allobs = np.concatenate([clip.obs, obs])
    o = np.lexsort((agent, frame))
    return (np.concatenate([clip.agent_cls, np.full(len(used), PARKED_CLASS)]),
            np.concatenate([clip.agent_size, size]),
            np.r_[np.zeros(a0, bool), np.ones(len(used), bool)], frame[o], agent[o], allobs[o])


def lerp_pose(p0: np.ndarray, p1: np.ndarray, frac: float) -> np.ndarray:
    """Poses (N, 3) x, y, yaw at ``frac`` (0..1) of the way from ``p0`` to ``p1`` (N, >= 3): x, y
    linearly, yaw the short way round. SUMO moves its agents on straight segments within a step, so
    linear motion between two 0.5 s steps is the simulator's own."""
    xy = p0[:, :2] + frac * (p1[:, :2] - p0[:, :2])
    return np.column_stack([xy, p0[:, 2] + frac * wrap_pi(p1[:, 2] - p0[:, 2])])


def interpolate_between(frame: np.ndarray, agent: np.ndarray, obs: np.ndarray, k: int, frac: float):
    """The agents seen at both key frames k - 1 and k, at ``frac`` (0..1) of the way between them
    (:func:`lerp_pose`). frame, agent (M,) sorted by (frame, agent); obs (M, >= 3) x, y, yaw.
    Returns (agent ids (A,), (A, 3) x, y, yaw)."""
    a0, a1 = frame == k - 1, frame == k
    common, i0, i1 = np.intersect1d(agent[a0], agent[a1], assume_unique=True, return_indices=True)
    return common, lerp_pose(obs[a0][i0, :3], obs[a1][i1, :3], frac)


def render_clip(clip: SimClip, town: Town, dataroot: str, name: str, timestamps_us: np.ndarray,
                seed: int, azimuths: int = DEFAULT_AZIMUTHS, sweeps: int = 0) -> RenderedClip:
    """Cast and write the clip's key-frame sweeps, and ``sweeps`` more evenly between each pair of
    key frames (``sweeps/LIDAR_TOP/``, their own random stream: the key frames' bytes do not
    depend on them); count the returns on each annotated box (key frames)."""
    cls, size, parked, frame, agent, obs = add_parked(clip, town)
    spec = lidar_spec(clip.condition, azimuths)
    rng = np.random.default_rng([seed, clip.run, clip.start_step, len(clip.ego_key), 11])
    heights = size[:, 2]
    xy, yaw = ego_origin(clip)
    b = town.buildings
    bounds = np.searchsorted(frame, np.arange(clip.ego.shape[0] + 1))
    obs_pts = np.zeros(len(frame), dtype=np.int64)
    n_points = np.zeros(clip.ego.shape[0], dtype=np.int64)
    files = []
    folder = os.path.join(dataroot, "samples", "LIDAR_TOP")
    os.makedirs(folder, exist_ok=True)

    def cast_at(a, o, ex, ey, eyaw, r):
        """One sweep from the ego origin (ex, ey, eyaw) with agents ``a`` at poses ``o`` (x, y, yaw)."""
        agent_boxes = np.column_stack([o[:, 0], o[:, 1], heights[a] / 2, size[a, 1], size[a, 0], heights[a], o[:, 2]])
        origin = sensor_origin(np.array([ex, ey]), eyaw)
        near_b = np.hypot(b[:, 0] - origin[0], b[:, 1] - origin[1]) <= spec.range_m + 0.5 * np.hypot(b[:, 2], b[:, 3])
        bb = b[near_b]
        bld = np.column_stack([bb[:, 0], bb[:, 1], bb[:, 4] / 2, bb[:, 2], bb[:, 3], bb[:, 4], np.zeros(len(bb))])
        boxes = np.concatenate([agent_boxes, bld])
        inten = np.concatenate([CLASS_INTENSITY[cls[a]], np.full(len(bb), BUILDING_INTENSITY)])
        return sweep(origin, eyaw, boxes, inten, spec, r)

    for k in range(clip.ego.shape[0]):
        rows = slice(bounds[k], bounds[k + 1])
        a = agent[rows]
        pts, counts = cast_at(a, obs[rows], xy[k, 0], xy[k, 1], float(yaw[k]), rng)
        obs_pts[rows] = counts[:len(a)]
        n_points[k] = len(pts)
        rel = f"samples/LIDAR_TOP/{name}__LIDAR_TOP__{int(timestamps_us[k])}.pcd.bin"
        atomic_write_bytes(os.path.join(dataroot, rel), pts.tobytes(), bulk=True)  # sealed by the build marker
        files.append(rel)
    out = RenderedClip(clip, cls, size, parked, frame, agent, obs, obs_pts, n_points, files)
    if sweeps:
        srng = np.random.default_rng([seed, clip.run, clip.start_step, len(clip.ego_key), 13])
        sfolder = os.path.join(dataroot, "sweeps", "LIDAR_TOP")
        os.makedirs(sfolder, exist_ok=True)
        s_ts, s_pose, s_frame = [], [], []
        ego = np.column_stack([xy, yaw])
        for k in range(1, clip.ego.shape[0]):
            for s in range(1, sweeps + 1):
                frac = s / (sweeps + 1)
                a, o = interpolate_between(frame, agent, obs, k, frac)
                ex, ey, eyaw = lerp_pose(ego[k - 1:k], ego[k:k + 1], frac)[0]
                pts, _ = cast_at(a, o, ex, ey, float(eyaw), srng)
                t = int(timestamps_us[k - 1]) + int(round(frac * (int(timestamps_us[k]) - int(timestamps_us[k - 1]))))
                rel = f"sweeps/LIDAR_TOP/{name}__LIDAR_TOP__{t}.pcd.bin"
                atomic_write_bytes(os.path.join(dataroot, rel), pts.tobytes(), bulk=True)
                out.sweep_files.append(rel)
                s_ts.append(t)
                s_pose.append((ex, ey, eyaw))
                s_frame.append(k if frac >= 0.5 else k - 1)  # nuScenes ties a sweep to its nearest key frame
        out.sweep_ts = np.asarray(s_ts, np.int64)
        out.sweep_pose = np.asarray(s_pose, np.float64).reshape(-1, 3)
        out.sweep_frame = np.asarray(s_frame, np.int64)
    return out


def category_of(cls_index: int) -> str:
    return CLASSES[int(cls_index)][0]


def heading_change(yaw: np.ndarray) -> float:
    """Total signed heading change along a clip, rad (counter-clockwise positive)."""
    d = np.diff(np.unwrap(yaw))
    return float(d.sum()) if len(d) else 0.0

