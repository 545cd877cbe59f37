"""Cutting clips out of a simulation record: the window rules (pure numpy, no SUMO).

A track is one agent's consecutive recorded steps (0.5 s apart). A window is ``length`` consecutive
steps of one car; a car's windows never overlap. A window is rejected when the car collides in it
(as collider or victim), teleports in it (SUMO's teleport or a jump no car can drive), or is
stopped the whole time.
"""

from __future__ import annotations

import numpy as np

STEP_S = 0.5            # simulation step = key-frame interval, s
CLIP_FRAMES = 40        # 20 s at 2 Hz
STOPPED_SPEED = 0.5     # m/s; a window whose speed never exceeds this is "stopped the whole time"
MAX_JUMP_M = 25.0       # m in one step (50 m/s): anything further is a teleport


def window_starts(n_steps: int, length: int = CLIP_FRAMES, phase: int = 0) -> np.ndarray:
    """Start offsets of the non-overlapping windows of a track of ``n_steps``: phase, phase+length, ..."""
    if n_steps < length + phase:
        return np.zeros(0, dtype=np.int64)
    return np.arange(phase, n_steps - length + 1, length, dtype=np.int64)


def reject_reasons(xy: np.ndarray, speed: np.ndarray, collided: np.ndarray, teleported: np.ndarray,
                   starts: np.ndarray, length: int = CLIP_FRAMES) -> np.ndarray:
    """Why each window of one track is rejected: a bit mask per window (0 = kept).

    xy (T, 2) m, speed (T,) m/s, collided (T,) bool, teleported (T,) bool are the track's steps;
    starts (W,) window offsets. Bits: 1 collision, 2 teleport (or a jump > MAX_JUMP_M), 4 stopped.
    """
    xy = np.asarray(xy, dtype=np.float64)
    t = xy.shape[0]
    jump = np.zeros(t, dtype=bool)
    if t > 1:
        jump[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > MAX_JUMP_M
    bad_tp = np.asarray(teleported, bool) | jump
    idx = np.asarray(starts, dtype=np.int64)[:, None] + np.arange(length)[None, :]
    if idx.size and idx.max() >= t:
        raise ValueError(f"window ends past the track ({idx.max()} >= {t})")
    reasons = np.zeros(len(starts), dtype=np.int64)
    if len(starts) == 0:
        return reasons
    reasons |= np.asarray(collided, bool)[idx].any(axis=1) * 1
    # a jump into the window's first step happened before it; only jumps inside count
    reasons |= bad_tp[idx][:, 1:].any(axis=1) * 2 | np.asarray(teleported, bool)[idx[:, 0]] * 2
    reasons |= (np.asarray(speed, dtype=np.float64)[idx].max(axis=1) <= STOPPED_SPEED) * 4
    return reasons
