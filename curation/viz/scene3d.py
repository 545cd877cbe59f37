"""A viser viewer of one clip: the ego box and its recorded trajectory, the planner's plan for each
command (the recorded command's plan highlighted), predicted agents by class with their modes
(opacity by probability), revealed label boxes, the frame's LiDAR points, road geometry where the
source has it (``<dataroot>/<version>/lanes.json`` of the simulated pool), a frame slider, play
button and a camera that follows the ego.

World frame of the scene: the global frame shifted so the clip's first key frame is the origin
(metres, z up). Ego-frame quantities (PlannerOutputs, labels) are x forward, y left.
"""

from __future__ import annotations

import html
import json
import math
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from curation.errors import ActiveADError, OutputsError, PoolError
from curation.outputs import AGENT_CLASSES, PlannerOutputs
from curation.pool import Pool
from curation.pool.rules import quat_matrix  # the one definition (re-exported here)

EGO_SIZE = (4.084, 1.85, 1.6)  # length, width, height (m)
CLASS_SIZE = {0: (4.5, 1.9, 1.6), 1: (0.7, 0.7, 1.75), 2: (1.8, 0.7, 1.5)}  # per agent class, l w h
CLASS_COLOR = {0: (40, 110, 220), 1: (220, 50, 50), 2: (30, 170, 80)}
COMMAND_NAMES = ("right", "left", "straight")
COMMAND_COLOR = {0: (245, 130, 20), 1: (150, 60, 200), 2: (20, 160, 220)}
RECORDED_COLOR = (20, 20, 20)
RECORDED_PATH_COLOR = (160, 160, 160)
EGO_COLOR = (235, 190, 30)
LANE_COLOR = (150, 150, 150)
HIGHLIGHT_COLOR = (230, 0, 160)  # the frame's agent that carries the clip's SC or AU
CAMERAS = ("chase", "top-down")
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
    from curation.pool.lidar import read_pool_sweep
    path = os.path.join(dataroot, rel_path)
    if not rel_path or not os.path.exists(path):
        raise ViewerError(f"{path}: LiDAR sweep not found")
    return read_pool_sweep(dataroot, rel_path)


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


# ------------------------------------------------------------------ explanation
@dataclass(frozen=True)
class ClipExplanation:
    """Why a clip ranks where it does: ``frames`` (one row per key frame of the clip that the outputs
    hold: frame (0-based in the clip), DE (m), SC, AU, as the criteria compute them) and the frame
    and agent (row in the outputs' agent arrays) that carry the clip's SC and AU: the frame with the
    largest per-frame value, and in it the confident agent closest to the plan (SC) or with the
    largest exp(δd − d)·H (AU). None where the clip has no confident agent."""

    clip_id: str
    frames: pd.DataFrame
    sc_frame: int | None
    sc_agent: int | None
    au_frame: int | None
    au_agent: int | None


def explain_clip(pool: Pool, outputs: PlannerOutputs, clip_id: str, eps_a: float | None = None,
                 delta_d: float | None = None) -> ClipExplanation:
    """The per-frame DE, SC, AU of ``clip_id`` and the frames and agents that carry its SC and AU
    (see :class:`ClipExplanation`); ``eps_a``/``delta_d`` default to the criteria's."""
    from curation.select.criteria import DELTA_D, EPS_A, frame_criteria, mode_entropy, plan_for_command

    eps_a = EPS_A if eps_a is None else float(eps_a)
    delta_d = DELTA_D if delta_d is None else float(delta_d)
    rows = pool.frame_rows([clip_id])
    tokens = pool.frames["sample_token"].to_numpy()[rows]
    index = {t: i for i, t in enumerate(outputs.sample_token)}
    orows = np.array([index.get(t, -1) for t in tokens], dtype=np.int64)
    have = np.flatnonzero(orows >= 0)
    if not len(have):
        raise OutputsError(f"outputs hold no key frame of clip {clip_id} (first sample token {tokens[0]})")
    sub = outputs.take(orows[have])
    fc = frame_criteria(pool, sub, eps_a, delta_d)
    frames = pd.DataFrame({"frame": have.astype(int), "DE": fc["DE"].to_numpy(), "SC": fc["SC"].to_numpy(),
                           "AU": fc["AU"].to_numpy()})
    plans = plan_for_command(sub.ego_plan, pool.command_index[rows[have]])

    def carrier(values: np.ndarray, per_agent) -> tuple[int | None, int | None]:
        if not len(values) or not np.isfinite(values).any() or float(np.nanmax(values)) <= 0:
            return None, None
        i = int(np.nanargmax(values))
        a, b = int(sub.agent_offsets[i]), int(sub.agent_offsets[i + 1])
        conf = np.arange(a, b)[sub.agent_score[a:b] >= eps_a]
        if not len(conf):
            return int(have[i]), None
        k = int(conf[int(np.argmax(per_agent(i, conf)))])
        return int(have[i]), int(outputs.agent_offsets[orows[have[i]]] + (k - a))

    def closeness(i, conf):  # −min over steps ‖plan − agent's most probable mode‖
        best = np.argmax(sub.agent_mode_prob[conf], axis=1)
        traj = sub.agent_traj[conf, best]                       # (n, 6, 2)
        return -np.linalg.norm(traj - plans[i][None], axis=-1).min(axis=1)

    def uncertainty(i, conf):  # exp(δd − ‖xy‖) · H
        return np.exp(delta_d - np.linalg.norm(sub.agent_xy[conf], axis=1)) * mode_entropy(sub.agent_mode_prob[conf])

    sc_f, sc_a = carrier(frames["SC"].to_numpy(), closeness)
    au_f, au_a = carrier(frames["AU"].to_numpy(), uncertainty)
    return ClipExplanation(clip_id=str(clip_id), frames=frames, sc_frame=sc_f, sc_agent=sc_a, au_frame=au_f,
                           au_agent=au_a)


def _hex(c) -> str:
    return "#" + "".join(f"{int(v):02x}" for v in c)


def legend_items() -> list[tuple[str, str, str]]:
    """(mark, colour hex, meaning) of every mark the viewer draws."""
    items = [("box", _hex(EGO_COLOR), "ego vehicle"),
             ("line", _hex(RECORDED_COLOR), "recorded trajectory (the next 3 s the ego really drove)"),
             ("line", _hex(RECORDED_PATH_COLOR), "recorded path of the whole clip"),
             ("thick", "#000000", "plan of the recorded command (thick, in the command's colour)")]
    items += [("line", _hex(COMMAND_COLOR[c]), f"plan colour of command '{COMMAND_NAMES[c]}'") for c in range(3)]
    items += [("thin", "#bbbbbb", "plans of the other two commands (thin, faded)")]
    items += [("box", _hex(CLASS_COLOR[c]), f"predicted agent: {AGENT_CLASSES[c]}") for c in range(3)]
    items += [("box", "#9bb7e6", "detection score: box opacity 0.35 (score 0) to 1 (score 1); agents below the "
               "score threshold are hidden"),
              ("line", "#9bb7e6", "predicted modes of an agent: line opacity by the mode's probability"),
              ("wire", "#555555", "labelled box (revealed by the Oracle), wireframe, colour by class"),
              ("wire", _hex(HIGHLIGHT_COLOR), "the agent carrying the clip's SC or AU, on its frame"),
              ("line", _hex(LANE_COLOR), "lane centre lines")]
    return items


def legend_html() -> str:
    """The legend as HTML (class ``activead-legend``; one ``li`` per mark, ``data-mark`` its kind)."""
    rows = []
    for mark, color, text in legend_items():
        if mark in ("box", "wire"):
            sw = (f'<span style="display:inline-block;width:12px;height:10px;margin-right:6px;'
                  f'{"border:2px solid " + color if mark == "wire" else "background:" + color}"></span>')
        else:
            h = {"thick": 4, "thin": 1}.get(mark, 2)
            sw = (f'<span style="display:inline-block;width:18px;height:{h}px;margin:0 6px 3px 0;'
                  f'background:{color};vertical-align:middle"></span>')
        rows.append(f'<li data-mark="{mark}">{sw}{html.escape(text)}</li>')
    return (f'<ul class="activead-legend" style="list-style:none;padding:0;margin:0;font-size:0.8em">'
            f"{''.join(rows)}</ul>")


# ------------------------------------------------------------------ viewer
_APP_VIEWERS: list = []  # the one viewer of the app's process (app_viewer)
_APP_LOCK = threading.Lock()


def app_viewer(pool: Pool, outputs: PlannerOutputs | None = None) -> ClipViewer:
    """The review notebook's viewer under ``activead app``: the app's sessions are threads of one
    process, and each opening (or rerun of the cell) would start a viser server that nothing stops;
    so the process keeps one, and a new one closes the one before it (an older tab's 3D view then
    disconnects)."""
    with _APP_LOCK:
        while _APP_VIEWERS:
            _APP_VIEWERS.pop().close()
        viewer = ClipViewer(pool, outputs=outputs)
        _APP_VIEWERS.append(viewer)
        return viewer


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
        self.explanation: ClipExplanation | None = None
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
            self.explanation = explain_clip(self.pool, self.outputs, clip_id) if self.outputs is not None else None
            for btn, f in ((self.sc_button, self._carrier("sc")[0]), (self.au_button, self._carrier("au")[0])):
                btn.disabled = f is None
            self._static_scene()
            n = len(self._rows)
            self.slider.max = max(n, 2)
            self.slider.disabled = n < 2
            if self.slider.value != 1:
                self.slider.value = 1  # triggers set_frame through the GUI callback
            self.set_frame(0)

    def set_frame(self, i: int) -> None:
        """Draw key frame ``i`` (0-based) of the current clip."""
        with self._lock:
            i = int(np.clip(int(i), 0, len(self._rows) - 1))
            self.frame = i
            self._draw_frame(i)
            if int(self.slider.value) != i + 1:  # the slider counts frames from 1, as the caption
                self.slider.value = i + 1
            for client in self.server.get_clients().values():
                self._follow(client)

    def set_camera(self, mode: str) -> None:
        """Camera preset: "chase" (behind and above the ego) or "top-down" (straight above it)."""
        if mode not in CAMERAS:
            raise ViewerError(f"camera '{mode}' is not one of {', '.join(CAMERAS)}")
        if self.camera_dd.value != mode:
            self.camera_dd.value = mode  # the GUI callback moves the cameras
        for client in self.server.get_clients().values():
            self._follow(client, force=True)

    def _carrier(self, which: str) -> tuple[int | None, int | None]:
        e = self.explanation
        if e is None:
            return None, None
        return (e.sc_frame, e.sc_agent) if which == "sc" else (e.au_frame, e.au_agent)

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
        self.info = gui.add_html("")  # scene text is data: escaped, never rendered as markdown
        self.slider = gui.add_slider("frame", min=1, max=2, step=1, initial_value=1)  # 1..n, as the caption
        self.play_button = gui.add_button("play")
        self.camera_dd = gui.add_dropdown("camera", CAMERAS, initial_value=CAMERAS[0])
        self.sc_button = gui.add_button("go to the SC frame")
        self.au_button = gui.add_button("go to the AU frame")
        self.lidar_box = gui.add_checkbox("LiDAR points", True)
        self.follow_box = gui.add_checkbox("follow ego", True)
        self.modes_box = gui.add_checkbox("agent modes", True)
        with gui.add_folder("legend"):
            self.legend = gui.add_html(legend_html())

        @self.camera_dd.on_update
        def _(_event):
            for client in self.server.get_clients().values():
                self._follow(client, force=True)

        @self.sc_button.on_click
        def _(_event):
            f = self._carrier("sc")[0]
            if f is not None:
                self.set_frame(f)

        @self.au_button.on_click
        def _(_event):
            f = self._carrier("au")[0]
            if f is not None:
                self.set_frame(f)

        @self.slider.on_update
        def _(_event):
            if int(self.slider.value) - 1 != self.frame:
                self.set_frame(int(self.slider.value) - 1)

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

    def _follow(self, client, force: bool = False) -> None:
        if not hasattr(self, "_poses") or not getattr(self, "follow_box", None):
            return
        if not (self.follow_box.value or force):
            return
        x, y, yaw = self._poses[self.frame]
        c, s = math.cos(yaw), math.sin(yaw)
        z = float(self._z[self.frame])
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            if self.camera_dd.value == "top-down":  # straight above, ego heading up the screen
                client.camera.position = (x - 0.5 * c, y - 0.5 * s, z + 70.0)
                client.camera.look_at = (x + 0.01 * c, y + 0.01 * s, z)
            else:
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
                sc.add_line_segments("/road/lanes", np.concatenate(near), LANE_COLOR, thickness=0.15)
        traj = np.c_[self._poses[:, :2], self._z + 0.05]
        if len(traj) > 1:
            sc.add_line_segments("/ego/recorded_path", polyline_segments(traj), RECORDED_PATH_COLOR, thickness=0.12)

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
        self._put("f/ego", sc.add_box("/frame/ego", color=EGO_COLOR, dimensions=EGO_SIZE,
                                      position=(pose[0], pose[1], z + EGO_SIZE[2] / 2), wxyz=yaw_wxyz(pose[2])))
        fut = self.pool.ego_fut[row][self.pool.ego_fut_mask[row]]
        if len(fut):
            pts = np.c_[ego_to_world(np.vstack([[0, 0], fut]), pose), np.full(len(fut) + 1, z + 0.1)]
            self._put("f/recorded", sc.add_line_segments("/frame/recorded_future", polyline_segments(pts),
                                                         RECORDED_COLOR, thickness=0.25))
        text = [f"clip {self.clip_id} {self.pool.clips.loc[self.clip_id, 'scene_name']}",
                f"frame {i + 1}/{len(self._rows)} · speed {float(fr['speed']):.1f} m/s · command {fr['command']}"]
        orow = None if self._out_rows is None else int(self._out_rows[i])
        if orow is not None and orow >= 0:
            text.append(self._draw_outputs(orow, pose, z, cmd, i))
        elif self.outputs is not None:
            text.append("no planner outputs for this frame")
        labels = frame_labels(self.labels, i)
        if labels is not None:
            self._draw_labels(labels, pose, z)
            text.append(f"{len(labels.xy)} labelled boxes")
        if self.lidar_box.value and fr["lidar_path"]:
            self._draw_lidar(row, fr, pose)
        self.info.content = self._info_html(i, text)

    def _info_html(self, i: int, lines: list[str]) -> str:
        """The info panel: ``lines`` (scene data, escaped) and the frame's DE, SC, AU."""
        out = [f"<div>{html.escape(t)}</div>" for t in lines]
        e = self.explanation
        if e is not None:
            hit = e.frames[e.frames["frame"] == i]
            if len(hit):
                r = hit.iloc[0]
                out.append(f"<div>this frame: DE {r['DE']:.2f} m · SC {r['SC']:.3f} · AU {r['AU']:.3f}</div>")
            for which, f in (("SC", e.sc_frame), ("AU", e.au_frame)):
                if f is not None:
                    mark = " (this frame, agent in magenta)" if f == i else ""
                    out.append(f"<div>{which} carried by frame {f + 1}{mark}</div>")
        return '<div class="activead-info" style="font-size:0.85em">' + "".join(out) + "</div>"

    def _draw_outputs(self, orow: int, pose, z: float, cmd: int, i: int = -1) -> str:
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
        carriers = {a for f, a in (self._carrier("sc"), self._carrier("au")) if f == i and a is not None}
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
            if k in carriers:
                self._put(f"f/carrier{j}", sc.add_box(
                    f"/frame/carrier/{j}", color=HIGHLIGHT_COLOR, wireframe=True,
                    dimensions=(size[0] + 1.0, size[1] + 1.0, size[2] + 1.0),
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
        return (f"plan for {COMMAND_NAMES[cmd]} highlighted · agents "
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
