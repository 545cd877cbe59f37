"""The simulated clips as nuScenes tables, CAN bus files and sidecars.

A :class:`NuScenesWriter` whose ``sample_annotation`` table is streamed to disk clip by clip (the
default pool has about a million boxes): each clip's instances and their annotation chains are
linked as the clip is added, the other tables go through the base writer unchanged.
"""

from __future__ import annotations

import json
import os

import numpy as np

from curation.pool.writer import NuScenesWriter
from curation.sim.render import EGO_BACK_M, RenderedClip, category_of, ego_origin, heading_change
from curation.sim.windows import STEP_S

CAN_HZ = 50


def quat_yaw(yaw: np.ndarray) -> np.ndarray:
    """wxyz quaternions (N, 4) of rotations by ``yaw`` (N,) rad about z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.column_stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)])


def can_pose(t0_us: int, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> list[dict]:
    """CAN ``pose`` messages at 50 Hz over the key frames (0.5 s apart).

    Positions by cubic Hermite interpolation with the velocity vectors at the key frames, speed and
    acceleration linear, yaw linear (unwrapped), rotation rate the yaw's derivative. At each key
    frame the message equals the simulator's state exactly.
    """
    n = xy.shape[0]
    per = int(round(STEP_S * CAN_HZ))
    m = (n - 1) * per + 1
    k = np.minimum(np.arange(m) // per, n - 2) if n > 1 else np.zeros(m, np.int64)
    u = (np.arange(m) - k * per) / per if n > 1 else np.zeros(m)
    yaw_u = np.unwrap(yaw)
    if n == 1:
        x, yw, v, a, rr = xy[[0] * m], yaw_u[[0] * m], speed[[0] * m], accel[[0] * m], np.zeros(m)
    else:
        vel = speed[:, None] * np.column_stack([np.cos(yaw_u), np.sin(yaw_u)]) * STEP_S
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        x = (h00[:, None] * xy[k] + h10[:, None] * vel[k] + h01[:, None] * xy[k + 1] + h11[:, None] * vel[k + 1])
        yw = yaw_u[k] + u * (yaw_u[k + 1] - yaw_u[k])
        v = speed[k] + u * (speed[k + 1] - speed[k])
        a = accel[k] + u * (accel[k + 1] - accel[k])
        rate = np.diff(yaw_u) / STEP_S
        rr_key = np.r_[rate[0], (rate[:-1] + rate[1:]) / 2, rate[-1]]
        rr = rr_key[k] + u * (rr_key[k + 1] - rr_key[k])
    q = quat_yaw(yw)
    step_us = int(round(1e6 / CAN_HZ))
    return [{"utime": int(t0_us + i * step_us), "pos": [round(float(x[i, 0]), 4), round(float(x[i, 1]), 4), 0.0],
             "orientation": [round(float(c), 6) for c in q[i]],
             "vel": [round(float(v[i]), 4), 0.0, 0.0], "accel": [round(float(a[i]), 4), 0.0, 9.81],
             "rotation_rate": [0.0, 0.0, round(float(rr[i]), 5)]} for i in range(m)]


def describe(r: RenderedClip, commands: np.ndarray) -> str:
    """A nuScenes-style description: condition first, then the places and manoeuvres."""
    c = r.sim
    parts = {"DS": ["Day"], "DR": ["Rain"], "NS": ["Night"], "NR": ["Night", "rain"]}[c.condition][:]
    if c.junction.any():
        parts.append("intersection")
    turn = heading_change(c.ego[:, 2])
    if turn > np.deg2rad(50):
        parts.append("turn left")
    elif turn < -np.deg2rad(50):
        parts.append("turn right")
    lc = int(c.ego[:, 5].sum())
    n_left, n_right = int((commands == 1).sum()), int((commands == 0).sum())
    if lc:
        parts.append("lane change" if lc == 1 else f"{lc} lane changes")
        if n_left >= 4 and n_right >= 4:
            parts.append("overtake")
    if (c.ego[:, 3] < 0.3).sum() >= 8:
        parts.append("waiting at intersection" if c.junction.any() else "stopped in traffic")
    elif c.ego[:, 3].mean() > 11.0:
        parts.append("high speed")
    d = np.hypot(r.obs[:, 0] - c.ego[r.obs_frame, 0], r.obs[:, 1] - c.ego[r.obs_frame, 1])
    cls = r.agent_cls[r.obs_agent]
    if ((cls == 4) & (d < 8.0)).any():
        parts.append("peds close to ego")
    elif ((cls == 4) & (d < 20.0)).any():
        parts.append("peds nearby")
    for k, word in ((2, "bus"), (1, "truck"), (3, "cyclist")):
        if ((cls == k) & (d < 30.0)).any():
            parts.append(word)
    if r.agent_parked.any():
        parts.append("parked cars")
    return ", ".join(parts)


def commands_of(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """VAD's command per key frame (0 right, 1 left, 2 straight), by the reader's own rule
    (:func:`curation.pool.rules.command_from_future` on the pose 6 key frames ahead, padded)."""
    from curation.pool.rules import FUTURE_STEPS, command_from_future, to_ego_frame

    n = xy.shape[0]
    idx = np.minimum(np.arange(n) + FUTURE_STEPS, n - 1)
    ahead = to_ego_frame(xy[idx][:, None, :], xy, yaw)  # (n, 1, 2): only the last step decides
    return command_from_future(ahead).astype(np.int64)


class SimWriter(NuScenesWriter):
    """NuScenesWriter with a streamed, pre-linked ``sample_annotation`` table."""

    def __init__(self, dataroot: str, version: str, namespace: str = "activead-sim"):
        super().__init__(dataroot, version, namespace)
        self._ann_path = os.path.join(self.dataroot, version, "sample_annotation.json")
        os.makedirs(os.path.dirname(self._ann_path), exist_ok=True)
        self._ann_tmp = f"{self._ann_path}.stream-{os.getpid()}"
        self._ann = open(self._ann_tmp, "w", encoding="utf-8")
        self._ann.write("[")
        self._ann_n = 0
        self._lidar_cs = ""
        self._sweep_n = 0

    def add_clip(self, r: RenderedClip, name: str, log_token: str, lidar_cs: str, t0_us: int) -> dict:
        """Scene, samples, LIDAR_TOP sample_data, ego poses, instances, annotations and CAN of a clip."""
        c = r.sim
        n = c.ego.shape[0]
        ts = t0_us + np.arange(n, dtype=np.int64) * int(STEP_S * 1e6)
        xy, yaw = ego_origin(c)
        cmds = commands_of(xy, yaw)
        desc = describe(r, cmds)
        trans = np.column_stack([xy, np.zeros(n)])
        scene_tok, samples = self.add_scene(name, desc, log_token, ts, trans, quat_yaw(yaw), lidar_cs)
        if len(r.sweep_files):  # the sweeps between key frames, each tied to its nearest key frame;
            # their tokens come from a namespace of their own, so every other record is the same as without them
            sq = quat_yaw(r.sweep_pose[:, 2])
            n_main, ns = self._n, self.namespace
            self._n, self.namespace = self._sweep_n, f"{ns}:sweeps"
            try:
                for j, rel in enumerate(r.sweep_files):
                    self.add_sample_data(samples[int(r.sweep_frame[j])], lidar_cs, int(r.sweep_ts[j]),
                                         (r.sweep_pose[j, 0], r.sweep_pose[j, 1], 0.0), sq[j], rel, False)
            finally:
                self._sweep_n, self._n, self.namespace = self._n, n_main, ns
        # LiDAR files were written by the renderer; the base writer named them the same way
        # instances and their annotation chains
        inst_tok = [self.add_instance(category_of(k)) for k in r.agent_cls]
        inst_rec = self.tables["instance"][-len(inst_tok):] if inst_tok else []
        ann_tok = [self.token("sample_annotation") for _ in range(len(r.obs_frame))]
        by_agent = np.lexsort((r.obs_frame, r.obs_agent))
        prev = np.full(len(ann_tok), -1)
        nxt = np.full(len(ann_tok), -1)
        same = r.obs_agent[by_agent][1:] == r.obs_agent[by_agent][:-1]
        prev[by_agent[1:][same]] = by_agent[:-1][same]
        nxt[by_agent[:-1][same]] = by_agent[1:][same]
        counts = np.bincount(r.obs_agent, minlength=len(inst_tok))
        first = {}
        last = {}
        for i in by_agent:
            a = int(r.obs_agent[i])
            first.setdefault(a, i)
            last[a] = i
        for a, rec in enumerate(inst_rec):
            rec.update(nbr_annotations=int(counts[a]), first_annotation_token=ann_tok[first[a]],
                       last_annotation_token=ann_tok[last[a]])
        size = r.agent_size
        heights = size[:, 2]
        q = quat_yaw(r.obs[:, 2])
        lines = []
        attr = self.attribute_token
        for i in range(len(ann_tok)):
            a = int(r.obs_agent[i])
            k = int(r.agent_cls[a])
            if r.agent_parked[a]:
                at = attr["vehicle.parked"]
            elif k == 3:
                at = attr["cycle.with_rider"]
            elif k == 4:
                at = attr["pedestrian.moving" if r.obs[i, 3] > 0.2 else "pedestrian.standing"]
            else:
                at = attr["vehicle.moving" if r.obs[i, 3] > 0.2 else "vehicle.stopped"]
            pts = int(r.obs_pts[i])
            vis = "4" if pts >= 20 else "3" if pts >= 8 else "2" if pts >= 1 else "1"
            rec = {"token": ann_tok[i], "sample_token": samples[int(r.obs_frame[i])],
                   "instance_token": inst_tok[a], "visibility_token": vis, "attribute_tokens": [at],
                   "translation": [round(float(r.obs[i, 0]), 3), round(float(r.obs[i, 1]), 3),
                                   round(float(heights[a] / 2), 3)],
                   "size": [round(float(size[a, 0]), 3), round(float(size[a, 1]), 3), round(float(heights[a]), 3)],
                   "rotation": [round(float(v), 6) for v in q[i]],
                   "prev": ann_tok[prev[i]] if prev[i] >= 0 else "",
                   "next": ann_tok[nxt[i]] if nxt[i] >= 0 else "",
                   "num_lidar_pts": pts, "num_radar_pts": 0}
            lines.append(json.dumps(rec, ensure_ascii=False))
        if lines:
            self._ann.write(("\n" if self._ann_n == 0 else ",\n") + ",\n".join(lines))
            self._ann_n += len(lines)
        self.add_can_pose(name, can_pose(int(ts[0]), xy, yaw, c.ego[:, 3], c.ego[:, 4]))
        return {"scene_token": scene_tok, "description": desc, "commands": cmds, "annotations": len(lines)}

    def write_can(self) -> None:
        """Write the CAN files added so far and drop them from memory."""
        from curation.io import atomic_write_json

        for scene_name, msgs in self.can.items():
            atomic_write_json(os.path.join(self.dataroot, "can_bus", f"{scene_name}_pose.json"), msgs, indent=None,
                              bulk=True)  # sealed by the build's completion marker
        self.can = {}

    def write(self, extra_tables: dict[str, object] | None = None) -> str:
        self.write_can()
        self._ann.write("\n]\n" if self._ann_n else "]\n")
        self._ann.close()
        root = super().write(extra_tables)
        os.replace(self._ann_tmp, self._ann_path)  # the streamed table replaces the base's empty one
        return root


__all__ = ["CAN_HZ", "EGO_BACK_M", "SimWriter", "can_pose", "commands_of", "describe", "quat_yaw"]
