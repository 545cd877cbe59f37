"""A viser viewer of one clip: the ego box and its recorded trajectory, the planner's plan for each
command (the recorded command's plan highlighted), predicted agents by class with their modes
(opacity by probability), revealed label boxes, the frame's LiDAR points, road geometry where the
source has it (``<dataroot>/<version>/lanes.json`` of the simulated pool), a frame slider, play
button and a camera that follows the ego.

World frame of the scene: the global frame shifted so the clip's first key frame is the origin
(metres, z up). Ego-frame quantities (PlannerOutputs, labels) are x forward, y left.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from curation.errors import ActiveADError, OutputsError, PoolError
from curation.outputs import AGENT_CLASSES, PlannerOutputs
from curation.pool import Pool

EGO_SIZE = (4.084, 1.85, 1.6)  # length, width, height (m)
CLASS_SIZE = {0: (4.5, 1.9, 1.6), 1: (0.7, 0.7, 1.75), 2: (1.8, 0.7, 1.5)}  # per agent class, l w h
CLASS_COLOR = {0: (40, 110, 220), 1: (220, 50, 50), 2: (30, 170, 80)}
COMMAND_NAMES = ("right", "left", "straight")
COMMAND_COLOR = {0: (245, 130, 20), 1: (150, 60, 200), 2: (20, 160, 220)}
RECORDED_COLOR = (20, 20, 20)
BACKGROUND = np.array([255, 255, 255], dtype=float)
MAX_POINTS = 60000


class ViewerError(ActiveADError):
    """A clip, outputs or file the viewer was asked to show that it cannot."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------ geometry
def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def quat_matrix(q) -> np.ndarray:
    """(3, 3) rotation matrix of a wxyz quaternion."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def ego_to_world(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """(..., 2) ego-frame points (x forward, y left) -> (..., 2) scene points for pose (x, y, yaw)."""
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([x0 + c * xy[..., 0] - s * xy[..., 1], y0 + s * xy[..., 0] + c * xy[..., 1]], -1)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """(P, 3) polyline -> (P-1, 2, 3) line segments."""
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def faded(color, alpha: float) -> tuple[int, int, int]:
    """``color`` blended with the white background: opacity ``alpha`` ∈ [0, 1] for line geometry."""
    a = float(np.clip(alpha, 0.0, 1.0))
    c = BACKGROUND + a * (np.asarray(color, dtype=float) - BACKGROUND)
    return tuple(int(round(v)) for v in c)


def load_lidar(dataroot: str, rel_path: str) -> np.ndarray:
    """(N, 5) float32 LIDAR_TOP points (x, y, z, intensity, ring) in the sensor frame."""
    path = os.path.join(dataroot, rel_path)
    if not rel_path or not os.path.exists(path):
        raise ViewerError(f"{path}: LiDAR sweep not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 5:
        raise ViewerError(f"{path}: {raw.size} float32 values is not a multiple of 5 (x, y, z, intensity, ring)")
    return raw.reshape(-1, 5)


def load_lanes(dataroot: str, version: str, location: str | None = None) -> list[np.ndarray]:
    """Lane centre lines of the source as (P, 2) global xy polylines (m); [] when it has none.

    Reads ``<dataroot>/<version>/lanes.json`` in the simulated pool's ``activead.lanes/v1`` format
    (``{"locations": {location: {"lanes": [{"id", "width", "xy": [[x, y], ...]}]}}}``, see
    :mod:`curation.sim`): the lanes of ``location`` (every location's when None). A flat
    ``{"lanes": [...]}`` or a plain list of lanes is read too.
    """
    path = os.path.join(dataroot, version, "lanes.json")
    if not os.path.exists(path):
        return []
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as e:
        raise ViewerError(f"{path}: not readable JSON ({e})") from None
    if isinstance(doc, dict) and isinstance(doc.get("locations"), dict):
        locs = doc["locations"]
        chosen = [locs[location]] if location is not None and location in locs else \
            ([] if location is not None else list(locs.values()))
        lanes = [ln for loc in chosen for ln in (loc.get("lanes", []) if isinstance(loc, dict) else [])]
    else:
        lanes = doc.get("lanes", []) if isinstance(doc, dict) else doc
    out = []
    for i, lane in enumerate(lanes):
        pts = lane
        if isinstance(lane, dict):
            pts = next((lane[k] for k in ("xy", "shape", "points", "centerline") if k in lane), None)
        try:
            arr = np.asarray(pts, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros((0,))
        if arr.ndim != 2 or arr.shape[1] < 2 or len(arr) < 2:
            lid = lane.get("id", i) if isinstance(lane, dict) else i
            raise ViewerError(f"{path}: lane {lid}: field 'xy' is not a list of at least two [x, y] points")
        out.append(arr[:, :2])
    return out


@dataclass(frozen=True)
class FrameLabels:
    """Revealed boxes of one key frame in its ego frame: xy (B, 2) m, size (B, 2) [l, w] m,
    yaw (B,) rad, cls (B,) int (0 vehicle, 1 pedestrian, 2 cyclist)."""

    xy: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    cls: np.ndarray


def frame_labels(labels, row: int) -> FrameLabels | None:
    """Boxes of frame ``row`` of an Oracle labels object (CSR: ``offsets`` (F+1,), ``xy``, ``size``,
    ``yaw``, ``cls``, any of them as attributes or keys); None when there are none."""
    if labels is None:
        return None

    def get(*names):
        for n in names:
            if isinstance(labels, dict) and n in labels:
                return np.asarray(labels[n])
            if hasattr(labels, n):
                return np.asarray(getattr(labels, n))
        return None

    off = get("offsets", "box_offsets", "agent_offsets")
    xy, size, yaw = get("xy", "box_xy"), get("size", "box_size"), get("yaw", "box_yaw")
    cls = get("cls", "box_class", "cls_index")
    if off is None or xy is None or row + 1 >= len(off):
        return None
    a, b = int(off[row]), int(off[row + 1])
    n = b - a
    return FrameLabels(xy=xy[a:b, :2].astype(float),
                       size=(size[a:b, :2] if size is not None else np.tile([4.5, 1.9], (n, 1))).astype(float),
                       yaw=(yaw[a:b] if yaw is not None else np.zeros(n)).astype(float),
                       cls=(cls[a:b] if cls is not None and np.issubdtype(np.asarray(cls).dtype, np.integer)
                            else np.zeros(n, dtype=int)).astype(int))


# ------------------------------------------------------------------ viewer
class ClipViewer:
    """A viser server showing one clip of ``pool`` at a time.

    outputs: PlannerOutputs holding (at least) the clip's key frames, matched by sample token;
    labels: the clip's revealed labels (see :func:`frame_labels`), rows aligned with the clip's frames.
    Serves on ``host`` (127.0.0.1 unless told) and ``port`` (a free one when None).
    """

    def __init__(self, pool: Pool, clip_id: str | None = None, outputs: PlannerOutputs | None = None,
                 labels=None, host: str = "127.0.0.1", port: int | None = None, fps: float = 2.0,
                 min_agent_score: float = 0.3, verbose: bool = False):
        import viser

        if len(pool) == 0:
            raise ViewerError("the pool has no clips to show")
        self.pool = pool
        self.outputs = outputs
        self.fps = float(fps)
        self.min_agent_score = float(min_agent_score)
        self._lanes_cache: dict = {}
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stop = threading.Event()
        self.server = viser.ViserServer(host=host, port=port or free_port(host), verbose=verbose)
        self.server.scene.set_up_direction("+z")
        self.host = host
        self.frame = 0
        self._build_gui()
        self.server.on_client_connect(lambda client: self._follow(client))
        self._player = threading.Thread(target=self._play_loop, name="clip-viewer-play", daemon=True)
        self._player.start()
        self.show_clip(clip_id or pool.clip_ids[0], outputs=outputs, labels=labels)

    # ---------------------------------------------------------------- public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def n_frames(self) -> int:
        return len(self._rows)

    def show_clip(self, clip_id: str, outputs: PlannerOutputs | None = None, labels=None) -> None:
        """Switch to ``clip_id`` (frame 0); new ``outputs``/``labels`` replace the old when given."""
        if clip_id not in self.pool.clips.index:
            raise PoolError(f"clip {clip_id} is not in this pool", path=self.pool.source.dataroot, field="clip_id")
        with self._lock:
            self._playing.clear()
            if outputs is not None:
                self.outputs = outputs
            self.clip_id = clip_id
            self._rows = self.pool.frame_rows([clip_id])
            fr = self.pool.frames.iloc[self._rows]
            if labels is not None and hasattr(labels, "rows_for_tokens") and hasattr(labels, "take"):
                lrows = np.asarray(labels.rows_for_tokens(fr["sample_token"].to_numpy()))
                labels = labels.take(lrows) if (lrows >= 0).all() else None
            self.labels = labels
            self._origin = np.array([fr["x"].iloc[0], fr["y"].iloc[0], fr["z"].iloc[0]], dtype=np.float64)
            self._poses = np.stack([fr["x"].to_numpy() - self._origin[0], fr["y"].to_numpy() - self._origin[1],
                                    fr["yaw"].to_numpy()], -1)
            self._z = fr["z"].to_numpy() - self._origin[2]
            self._out_rows = self._match_outputs(fr["sample_token"].to_numpy())
            self._static_scene()
            n = len(self._rows)
            self.slider.max = max(n - 1, 1)
            self.slider.disabled = n < 2
            if self.slider.value != 0:
                self.slider.value = 0  # triggers set_frame through the GUI callback
            self.set_frame(0)

    def set_frame(self, i: int) -> None:
        """Draw key frame ``i`` (0-based) of the current clip."""
        with self._lock:
            i = int(np.clip(int(i), 0, len(self._rows) - 1))
            self.frame = i
            self._draw_frame(i)
            if int(self.slider.value) != i:
                self.slider.value = i
            for client in self.server.get_clients().values():
                self._follow(client)

    def play(self, on: bool = True) -> None:
        if on:
            self._playing.set()
        else:
            self._playing.clear()
        self.play_button.label = "pause" if on else "play"

    def wait_for_client(self, timeout: float = 30.0):
        """The first connected client handle, waiting up to ``timeout`` s; raises ViewerError."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            clients = self.server.get_clients()
            if clients:
                return next(iter(clients.values()))
            time.sleep(0.1)
        raise ViewerError(f"no browser connected to {self.url} within {timeout:g} s")

    def close(self) -> None:
        self._stop.set()
        self._playing.clear()
        self.server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- internals
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.info = gui.add_markdown("")
        self.slider = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self.play_button = gui.add_button("play")
        self.lidar_box = gui.add_checkbox("LiDAR points", True)
        self.follow_box = gui.add_checkbox("follow ego", True)
        self.modes_box = gui.add_checkbox("agent modes", True)

        @self.slider.on_update
        def _(_event):
            if int(self.slider.value) != self.frame:
                self.set_frame(int(self.slider.value))

        @self.play_button.on_click
        def _(_event):
            self.play(not self._playing.is_set())

        @self.lidar_box.on_update
        def _(_event):
            if "lidar" in self._handles:
                self._handles["lidar"].visible = bool(self.lidar_box.value)
            else:
                self.set_frame(self.frame)

        @self.follow_box.on_update
        def _(_event):
            for client in self.server.get_clients().values():
                self._follow(client)

        @self.modes_box.on_update
        def _(_event):
            self.set_frame(self.frame)

        self._handles: dict = {}

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if self._playing.wait(0.2) and not self._stop.is_set():
                time.sleep(1.0 / max(self.fps, 0.1))
                if self._playing.is_set():
                    self.set_frame((self.frame + 1) % max(len(self._rows), 1))

    def _match_outputs(self, tokens: np.ndarray) -> np.ndarray | None:
        if self.outputs is None:
            return None
        index = {t: i for i, t in enumerate(self.outputs.sample_token)}
        rows = np.array([index.get(t, -1) for t in tokens], dtype=np.int64)
        if (rows < 0).all():
            raise OutputsError(f"outputs hold no key frame of clip {self.clip_id} (first sample token {tokens[0]})")
        return rows

    def _follow(self, client) -> None:
        if not getattr(self, "follow_box", None) or not self.follow_box.value or not hasattr(self, "_poses"):
            return
        x, y, yaw = self._poses[self.frame]
        c, s = math.cos(yaw), math.sin(yaw)
        z = float(self._z[self.frame])
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = (x - 18 * c, y - 18 * s, z + 14.0)
            client.camera.look_at = (x + 8 * c, y + 8 * s, z)

    def _static_scene(self) -> None:
        sc = self.server.scene
        for h in self._handles.values():
            h.remove()
        self._handles = {}
        sc.add_grid("/ground", width=400.0, height=400.0, cell_size=5.0, section_size=25.0,
                    position=(float(self._poses[0, 0]), float(self._poses[0, 1]), -0.02), plane_opacity=0.0)
        loc = self.pool.clips.loc[self.clip_id, "location"]
        loc = str(loc) if isinstance(loc, str) else None
        if loc not in self._lanes_cache:
            self._lanes_cache[loc] = load_lanes(self.pool.source.dataroot, self.pool.source.version, loc)
        lanes = self._lanes_cache[loc]
        if lanes:
            segs = [polyline_segments(np.c_[ln - self._origin[:2], np.zeros(len(ln))]) for ln in lanes]
            near = [s for s in segs if np.abs(s[..., :2]).min() < 400]
            if near:
                sc.add_line_segments("/road/lanes", np.concatenate(near), (150, 150, 150), thickness=0.15)
        traj = np.c_[self._poses[:, :2], self._z + 0.05]
        if len(traj) > 1:
            sc.add_line_segments("/ego/recorded_path", polyline_segments(traj), (160, 160, 160), thickness=0.12)

    def _put(self, name: str, handle) -> None:
        self._handles[name] = handle

    def _draw_frame(self, i: int) -> None:
        sc = self.server.scene
        for key in [k for k in self._handles if k.startswith("f/")] + (["lidar"] if "lidar" in self._handles else []):
            self._handles.pop(key).remove()
        row = int(self._rows[i])
        pose = tuple(self._poses[i])
        z = float(self._z[i])
        fr = self.pool.frames.iloc[row]
        cmd = int(self.pool.command_index[row])
        self._put("f/ego", sc.add_box("/frame/ego", color=(235, 190, 30), dimensions=EGO_SIZE,
                                      position=(pose[0], pose[1], z + EGO_SIZE[2] / 2), wxyz=yaw_wxyz(pose[2])))
        fut = self.pool.ego_fut[row][self.pool.ego_fut_mask[row]]
        if len(fut):
            pts = np.c_[ego_to_world(np.vstack([[0, 0], fut]), pose), np.full(len(fut) + 1, z + 0.1)]
            self._put("f/recorded", sc.add_line_segments("/frame/recorded_future", polyline_segments(pts),
                                                         RECORDED_COLOR, thickness=0.25))
        text = [f"**clip** `{self.clip_id}` {self.pool.clips.loc[self.clip_id, 'scene_name']}",
                f"frame {i + 1}/{len(self._rows)} · speed {float(fr['speed']):.1f} m/s · command **{fr['command']}**"]
        orow = None if self._out_rows is None else int(self._out_rows[i])
        if orow is not None and orow >= 0:
            text.append(self._draw_outputs(orow, pose, z, cmd))
        elif self.outputs is not None:
            text.append("no planner outputs for this frame")
        labels = frame_labels(self.labels, i)
        if labels is not None:
            self._draw_labels(labels, pose, z)
            text.append(f"{len(labels.xy)} labelled boxes")
        if self.lidar_box.value and fr["lidar_path"]:
            self._draw_lidar(row, fr, pose)
        self.info.content = "  \n".join(text)

    def _draw_outputs(self, orow: int, pose, z: float, cmd: int) -> str:
        sc = self.server.scene
        o = self.outputs
        for c in range(3):
            plan = np.vstack([[0, 0], o.ego_plan[orow, c]])
            pts = np.c_[ego_to_world(plan, pose), np.full(7, z + 0.15 + 0.01 * c)]
            hi = c == cmd
            self._put(f"f/plan{c}", sc.add_line_segments(
                f"/frame/plan/{COMMAND_NAMES[c]}", polyline_segments(pts),
                COMMAND_COLOR[c] if hi else faded(COMMAND_COLOR[c], 0.35), thickness=0.35 if hi else 0.12))
        a, b = int(o.agent_offsets[orow]), int(o.agent_offsets[orow + 1])
        keep = [k for k in range(a, b) if o.agent_score[k] >= self.min_agent_score]
        mode_segs, mode_cols = [], []
        for j, k in enumerate(keep):
            cls = int(o.agent_class[k])
            best = int(np.argmax(o.agent_mode_prob[k]))
            d = o.agent_traj[k, best, 0] - o.agent_xy[k]
            heading = math.atan2(float(d[1]), float(d[0])) if float(np.hypot(*d)) > 0.2 else 0.0
            centre = ego_to_world(o.agent_xy[k], pose)
            size = CLASS_SIZE.get(cls, CLASS_SIZE[0])
            self._put(f"f/agent{j}", sc.add_box(
                f"/frame/agents/{j}", color=CLASS_COLOR.get(cls, (120, 120, 120)), dimensions=size,
                opacity=float(0.35 + 0.65 * o.agent_score[k]),
                position=(float(centre[0]), float(centre[1]), z + size[2] / 2), wxyz=yaw_wxyz(pose[2] + heading)))
            if self.modes_box.value:
                for m in range(o.n_modes):
                    p = float(o.agent_mode_prob[k, m])
                    path = np.c_[ego_to_world(np.vstack([o.agent_xy[k], o.agent_traj[k, m]]), pose), np.full(7, z + 0.2)]
                    segs = polyline_segments(path)
                    mode_segs.append(segs)
                    mode_cols.append(np.tile(np.array(faded(CLASS_COLOR.get(cls, (120, 120, 120)), 0.1 + 0.9 * p),
                                                      dtype=np.uint8), (len(segs), 2, 1)))
        if mode_segs:
            self._put("f/modes", sc.add_line_segments("/frame/agents/modes", np.concatenate(mode_segs),
                                                      np.concatenate(mode_cols), thickness=0.1))
        counts = np.bincount(o.agent_class[keep].astype(int), minlength=3) if keep else np.zeros(3, int)
        return (f"plan for **{COMMAND_NAMES[cmd]}** highlighted · agents "
                + ", ".join(f"{AGENT_CLASSES[c]} {int(counts[c])}" for c in range(3)))

    def _draw_labels(self, lab: FrameLabels, pose, z: float) -> None:
        sc = self.server.scene
        for j in range(len(lab.xy)):
            cls = int(lab.cls[j])
            centre = ego_to_world(lab.xy[j], pose)
            h = CLASS_SIZE.get(cls, CLASS_SIZE[0])[2]
            self._put(f"f/label{j}", sc.add_box(
                f"/frame/labels/{j}", color=CLASS_COLOR.get(cls, (120, 120, 120)),
                dimensions=(float(lab.size[j, 0]), float(lab.size[j, 1]), h), wireframe=True,
                position=(float(centre[0]), float(centre[1]), z + h / 2), wxyz=yaw_wxyz(pose[2] + float(lab.yaw[j]))))

    def _draw_lidar(self, row: int, fr, pose) -> None:
        try:
            pts = load_lidar(self.pool.source.dataroot, fr["lidar_path"])
        except ViewerError:
            return
        if len(pts) > MAX_POINTS:
            pts = pts[:: int(math.ceil(len(pts) / MAX_POINTS))]
        r = quat_matrix(self.pool.lidar2ego_rotation[row])
        ego = pts[:, :3].astype(np.float64) @ r.T + self.pool.lidar2ego_translation[row]
        rg = quat_matrix(self.pool.ego_rotation[row])
        world = ego @ rg.T + np.array([fr["x"], fr["y"], fr["z"]]) - self._origin
        h = np.clip((ego[:, 2] + 1.0) / 4.0, 0, 1)
        colors = np.stack([60 + 180 * h, 80 + 60 * (1 - h), 200 - 150 * h], -1).astype(np.uint8)
        self._handles["lidar"] = self.server.scene.add_point_cloud(
            "/frame/lidar", world.astype(np.float32), colors, point_size=0.12, precision="float32")
