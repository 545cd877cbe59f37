"""Pure array kernels for the pool's derived metadata (DESIGN.md §3).

Commands follow VAD's converter: the ego position 6 key frames (3 s) ahead, padded with the last
pose at the end of a clip, in the current ego frame (x forward, y left): lateral y <= -2 m is a
right turn, y >= 2 m a left turn, anything else straight.
"""

from __future__ import annotations

import numpy as np

COMMANDS = ("right", "left", "straight")  # VAD's one-hot order, also PlannerOutputs.ego_plan's
COMMAND_INDEX = {c: i for i, c in enumerate(COMMANDS)}
SUBSETS = ("DS", "DR", "NS", "NR")
CATEGORIES = ("L", "R", "O", "S")
COMMAND_THRESHOLD_M = 2.0
DEFAULT_TAU_C = 4.0  # the category threshold τc (turn frames) every signature defaults to
FUTURE_STEPS = 6


def quat_matrix(q) -> np.ndarray:
    """wxyz quaternions (..., 4) -> rotation matrices (..., 3, 3), each normalised first (one (4,)
    quaternion by its norm, a stack by the norm along its last axis)."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q) if q.ndim == 1 else np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def wrap_pi(a):
    """Angles (rad) wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Yaw (rad, counter-clockwise about z) of wxyz quaternions, shape (..., 4) -> (...)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def to_ego_frame(xy: np.ndarray, origin_xy: np.ndarray, origin_yaw: np.ndarray) -> np.ndarray:
    """Global points into the ego frame at (origin_xy, origin_yaw).

    xy: (F, T, 2) global metres; origin_xy: (F, 2); origin_yaw: (F,) rad. Returns (F, T, 2)
    with x forward, y left.
    """
    d = xy - origin_xy[:, None, :]
    c, s = np.cos(origin_yaw)[:, None], np.sin(origin_yaw)[:, None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def future_indices(clip_start: np.ndarray, clip_len: np.ndarray, steps: int = FUTURE_STEPS):
    """Row indices of the next ``steps`` key frames of each frame, clamped to its clip's last frame.

    clip_start, clip_len: (F,) int, the first row and the length of each frame's clip; frames of a
    clip are contiguous and ordered. Returns (idx (F, steps) int64, mask (F, steps) bool).
    """
    rows = np.arange(clip_start.shape[0], dtype=np.int64)
    last = clip_start.astype(np.int64) + clip_len.astype(np.int64) - 1
    want = rows[:, None] + np.arange(1, steps + 1, dtype=np.int64)[None, :]
    mask = want <= last[:, None]
    return np.minimum(want, last[:, None]), mask


def command_from_future(ego_fut: np.ndarray, threshold: float = COMMAND_THRESHOLD_M) -> np.ndarray:
    """Command index (0 right, 1 left, 2 straight) from the padded future, (F, 6, 2) -> (F,) int8."""
    lateral = ego_fut[:, -1, 1]
    cmd = np.full(lateral.shape, COMMAND_INDEX["straight"], dtype=np.int8)
    cmd[lateral <= -threshold] = COMMAND_INDEX["right"]
    cmd[lateral >= threshold] = COMMAND_INDEX["left"]
    return cmd


def category(n_left: np.ndarray, n_right: np.ndarray, tau_c: float) -> np.ndarray:
    """Clip category for threshold tau_c: O if both >= tau_c, else L, else R, else S. Returns str array."""
    if tau_c < 0:
        raise ValueError(f"tau_c must be >= 0, got {tau_c}")
    n_left, n_right = np.asarray(n_left), np.asarray(n_right)
    left, right = n_left >= tau_c, n_right >= tau_c
    return np.where(left & right, "O", np.where(left, "L", np.where(right, "R", "S"))).astype(object)


def weather_lighting(descriptions) -> tuple[np.ndarray, np.ndarray]:
    """nuScenes maintainers' rule: 'rain' in description.lower() -> rainy, 'night' -> night."""
    low = np.char.lower(np.asarray(list(descriptions), dtype=str))
    rainy = np.char.find(low, "rain") >= 0
    night = np.char.find(low, "night") >= 0
    return (np.where(rainy, "rainy", "sunny").astype(object),
            np.where(night, "night", "day").astype(object))


def subset_of(weather: np.ndarray, lighting: np.ndarray) -> np.ndarray:
    """DS / DR / NS / NR from weather and lighting arrays."""
    first = np.where(np.asarray(lighting) == "night", "N", "D")
    second = np.where(np.asarray(weather) == "rainy", "R", "S")
    return np.char.add(first.astype(str), second.astype(str)).astype(object)


def finite_difference_speed(xy: np.ndarray, t_s: np.ndarray, clip_start: np.ndarray,
                            clip_len: np.ndarray) -> np.ndarray:
    """Speed (m/s) per key frame from positions (F, 2) and times (F,) s: central differences inside
    a clip, one-sided at its ends, 0 for a clip of one frame."""
    rows = np.arange(xy.shape[0])
    last = clip_start + clip_len - 1
    nxt = np.minimum(rows + 1, last)
    prv = np.maximum(rows - 1, clip_start)
    dt = t_s[nxt] - t_s[prv]
    dist = np.linalg.norm(xy[nxt] - xy[prv], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(dt > 0, dist / np.where(dt > 0, dt, 1.0), 0.0)
    return v


def finite_difference_rate(values: np.ndarray, t_s: np.ndarray, clip_start: np.ndarray,
                           clip_len: np.ndarray, angular: bool = False) -> np.ndarray:
    """d(values)/dt per key frame with the same stencil as :func:`finite_difference_speed`."""
    rows = np.arange(values.shape[0])
    last = clip_start + clip_len - 1
    nxt = np.minimum(rows + 1, last)
    prv = np.maximum(rows - 1, clip_start)
    dt = t_s[nxt] - t_s[prv]
    dv = values[nxt] - values[prv]
    if angular:
        dv = wrap_pi(dv)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, dv / np.where(dt > 0, dt, 1.0), 0.0)
