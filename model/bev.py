"""LiDAR to a bird's-eye-view raster, cached once per dataset as uint8 bit planes.

The current LIDAR_TOP key-frame sweep and the two previous key frames of the clip, moved into the
current ego frame (x forward, y left), on a square grid (default 64 m × 64 m at 0.5 m: 128 × 128,
cell [i, j] covers x = -32 + 0.5 i .., y = -32 + 0.5 j ..). Eight bit planes per cell (one byte):
bits 0-3 the current sweep in height bins z < 0.3, 0.3-1, 1-2, >= 2 m (ego frame); bit 4 density
(>= 3 returns); bit 5 intensity (a return above the sweep's 75th percentile); bits 6, 7 the
previous and the one-before sweeps above 0.3 m. The cache lives in
``activead_home()/cache/bev-<hash of dataroot, version, grid>/<clip id>.npy``, (n_frames, H, W).
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass

import numpy as np
from tqdm.auto import tqdm

from curation.errors import PoolError
from curation.pool import Pool
from curation.pool.default import activead_home
from curation.pool.writer import atomic_write_bytes

N_BITS = 8
HEIGHT_EDGES = (0.3, 1.0, 2.0)


@dataclass(frozen=True)
class BEVConfig:
    half_range: float = 32.0   # m, the grid spans [-half_range, half_range) in x and y
    resolution: float = 0.5    # m per cell
    history: int = 2           # previous key frames stacked

    @property
    def size(self) -> int:
        return int(round(2 * self.half_range / self.resolution))


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """wxyz (4,) -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def read_sweep(path: str) -> np.ndarray:
    """A nuScenes ``.pcd.bin``: float32 (N, 5) x, y, z, intensity, ring in the sensor frame."""
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as e:
        raise PoolError(f"cannot read LiDAR sweep ({e.strerror})", path=path) from None
    if raw.size % 5:
        raise PoolError(f"LiDAR sweep has {raw.size} floats, not a multiple of 5 (x, y, z, intensity, ring)",
                        path=path)
    return raw.reshape(-1, 5)


def rasterize(points: list[np.ndarray], cfg: BEVConfig) -> np.ndarray:
    """Bit planes of one frame: points[0] the current sweep (N, 4: x, y, z, intensity, ego frame),
    points[1..] the previous sweeps moved into it. Returns (H, W) uint8."""
    S = cfg.size
    out = np.zeros(S * S, dtype=np.uint8)

    def cells(p):
        ij = np.floor((p[:, :2] + cfg.half_range) / cfg.resolution).astype(np.int64)
        ok = (ij >= 0).all(1) & (ij < S).all(1)
        return ij[ok, 0] * S + ij[ok, 1], ok

    cur = points[0]
    if len(cur):
        flat, ok = cells(cur)
        z = cur[ok, 2]
        hb = np.searchsorted(np.asarray(HEIGHT_EDGES), z, side="right")
        for b in range(4):
            out[flat[hb == b]] |= np.uint8(1 << b)
        dens = np.bincount(flat, minlength=S * S)
        out[dens >= 3] |= np.uint8(1 << 4)
        inten = cur[ok, 3]
        if len(inten):
            thr = np.percentile(cur[:, 3], 75)
            out[flat[inten > thr]] |= np.uint8(1 << 5)
    for k, prev in enumerate(points[1:3]):
        if len(prev):
            flat, ok = cells(prev)
            out[flat[prev[ok, 2] >= HEIGHT_EDGES[0]]] |= np.uint8(1 << (6 + k))
    return out.reshape(S, S)


def unpack(bev: np.ndarray) -> np.ndarray:
    """(..., H, W) uint8 -> (..., 8, H, W) float32 {0, 1}."""
    bits = (bev[..., None, :, :] >> np.arange(N_BITS, dtype=np.uint8)[:, None, None]) & 1
    return bits.astype(np.float32)


def clip_bev(pool: Pool, clip_id: str, cfg: BEVConfig) -> np.ndarray:
    """(n_frames, H, W) uint8 of one clip, computed from its sweeps."""
    rows = pool.frame_rows([clip_id])
    fr = pool.frames
    root = pool.source.dataroot
    ego = []
    for r in rows:
        rel = fr["lidar_path"].iat[r]
        if not rel:
            raise PoolError("key frame has no LIDAR_TOP file", path=root, token=fr["sample_token"].iat[r],
                            field="lidar_path")
        pts = read_sweep(os.path.join(root, rel))
        R = quat_matrix(pool.lidar2ego_rotation[r])
        xyz = pts[:, :3].astype(np.float64) @ R.T + pool.lidar2ego_translation[r]
        ego.append(np.c_[xyz, pts[:, 3]])
    gx, gy, gyaw = (fr[c].to_numpy(np.float64)[rows] for c in ("x", "y", "yaw"))
    out = np.zeros((len(rows), cfg.size, cfg.size), dtype=np.uint8)
    for i in range(len(rows)):
        sweeps = [ego[i]]
        for k in range(1, cfg.history + 1):
            j = i - k
            if j < 0:
                sweeps.append(np.zeros((0, 4)))
                continue
            p = ego[j]
            c, s = np.cos(gyaw[j]), np.sin(gyaw[j])
            wx, wy = gx[j] + c * p[:, 0] - s * p[:, 1] - gx[i], gy[j] + s * p[:, 0] + c * p[:, 1] - gy[i]
            c2, s2 = np.cos(gyaw[i]), np.sin(gyaw[i])
            sweeps.append(np.c_[c2 * wx + s2 * wy, -s2 * wx + c2 * wy, p[:, 2], p[:, 3]])
        out[i] = rasterize(sweeps, cfg)
    return out


def cache_dir(pool: Pool, cfg: BEVConfig) -> str:
    key = hashlib.sha256(repr((os.path.abspath(pool.source.dataroot), pool.source.version,
                               sorted(asdict(cfg).items()))).encode()).hexdigest()[:16]
    return str(activead_home() / "cache" / f"bev-{key}")


def load_bev(pool: Pool, clip_ids, cfg: BEVConfig, progress: bool = True) -> np.ndarray:
    """(F, H, W) uint8 for every key frame of ``clip_ids`` (pool order of frames within a clip), built
    into the cache on first use and read back after."""
    d = cache_dir(pool, cfg)
    os.makedirs(d, exist_ok=True)
    clip_ids = list(clip_ids)
    n = int(pool.clips.loc[clip_ids, "n_frames"].sum()) if clip_ids else 0
    out = np.zeros((n, cfg.size, cfg.size), dtype=np.uint8)
    missing = [c for c in clip_ids if not os.path.exists(os.path.join(d, f"{c}.npy"))]
    bar = tqdm(total=len(missing), desc="BEV cache", unit="clip", disable=not progress or not missing)
    pos = 0
    for c in clip_ids:
        f = os.path.join(d, f"{c}.npy")
        nf = int(pool.clips.at[c, "n_frames"])
        arr = None
        if os.path.exists(f):
            try:
                arr = np.load(f, allow_pickle=False)
            except (OSError, ValueError):
                arr = None
            if arr is not None and arr.shape != (nf, cfg.size, cfg.size):
                arr = None
        if arr is None:
            arr = clip_bev(pool, c, cfg)
            buf = io.BytesIO()
            np.save(buf, arr)
            atomic_write_bytes(f, buf.getvalue())
            bar.update(1)
            bar.set_postfix(frames_per_s=f"{bar.n * nf / max(bar.format_dict['elapsed'], 1e-9):.0f}")
        out[pos:pos + nf] = arr
        pos += nf
    bar.close()
    return out
