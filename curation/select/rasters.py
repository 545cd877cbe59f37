"""Per-clip sensor rasters for the label-free baselines (VAAL, ActiveFT's encoder).

A ``sensor_inputs`` callable (pool, clip_ids) -> (F, C, H, W) array of every key frame of the clips,
in pool frame order, is what a planner exposes of its raw input (the built-in planner: its LiDAR
BEV). Here a clip is reduced to ``frames_per_clip`` evenly spaced key frames, average-pooled to
``size`` × ``size``, so the baselines train in seconds on a CPU.
"""

from __future__ import annotations

import numpy as np

FRAMES_PER_CLIP = 4
SIZE = 32


def clip_rasters(pool, sensor_inputs, clip_ids, frames_per_clip: int = FRAMES_PER_CLIP,
                 size: int = SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(x (M, C, size, size) float32 in [0, 1], owner (M,) int64 index into clip_ids)."""
    clip_ids = list(clip_ids)
    x = np.asarray(sensor_inputs(pool, clip_ids))
    if x.ndim == 3:
        x = x[:, None]
    if x.ndim != 4:
        raise ValueError(f"sensor_inputs must return (F, C, H, W), got shape {x.shape}")
    n = pool.clips.loc[clip_ids, "n_frames"].to_numpy(np.int64)
    if x.shape[0] != int(n.sum()):
        raise ValueError(f"sensor_inputs returned {x.shape[0]} frames for clips with {int(n.sum())}")
    starts = np.concatenate([[0], np.cumsum(n)[:-1]])
    k = np.minimum(n, frames_per_clip)
    owner = np.repeat(np.arange(len(clip_ids)), k)
    within = np.concatenate([np.floor((np.arange(m) + 0.5) * c / m).astype(np.int64) for m, c in zip(k, n)]) \
        if len(k) else np.zeros(0, np.int64)
    rows = starts[owner] + within
    sel = x[rows].astype(np.float32)
    if sel.max(initial=0) > 1:
        sel /= 255.0
    H, W = sel.shape[2:]
    fh, fw = max(H // size, 1), max(W // size, 1)
    sel = sel[:, :, : fh * (H // fh), : fw * (W // fw)]
    pooled = sel.reshape(sel.shape[0], sel.shape[1], H // fh, fh, W // fw, fw).mean(axis=(3, 5))
    return np.ascontiguousarray(pooled, dtype=np.float32), owner
