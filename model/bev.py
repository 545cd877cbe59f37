"""LiDAR to a bird's-eye-view raster, cached once per dataset as uint8 bit planes.

The current LIDAR_TOP key-frame sweep and the two previous key frames of the clip, moved into the
current ego frame (x forward, y left), on a square grid (default 64 m × 64 m at 0.5 m: 128 × 128,
cell [i, j] covers x = -32 + 0.5 i .., y = -32 + 0.5 j ..). Eight bit planes per cell (one byte):
bits 0-3 the current sweep in height bins z < 0.3, 0.3-1, 1-2, >= 2 m (ego frame); bit 4 density
(>= 3 returns); bit 5 intensity (a return above the sweep's 75th percentile); bits 6, 7 the
previous and the one-before sweeps above 0.3 m. The cache lives in
``activead_home()/cache/bev-<hash of dataroot, version, grid>/<clip id>.npy``, (n_frames, H, W), beside
``<clip id>.sig``, a digest of the clip's sweep files (path, size, mtime): a changed sweep is re-read.
A clip id outside the nuScenes alphabet is hashed into the file name.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass

import numpy as np
from tqdm.auto import tqdm

from curation.errors import PoolError
from curation.io import atomic_write_bytes
from curation.pool import Pool
from curation.pool.default import activead_home
from curation.pool.lidar import SWEEP_RECORD_BYTES, read_sweep
from curation.pool.paths import is_plain_token, resolve_inside
from curation.pool.rules import quat_matrix  # the one definition (re-exported here)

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
        pts = read_sweep(resolve_inside(root, rel, token=fr["sample_token"].iat[r], field="lidar_path"))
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


def _cache_name(clip_id: str) -> str:
    """A clip's cache file stem: its token when it fits the nuScenes alphabet, else a hash of it (a
    token is data: it never names a path)."""
    return clip_id if is_plain_token(clip_id) else "h-" + hashlib.sha256(str(clip_id).encode()).hexdigest()[:32]


def _sweeps_signature(pool: Pool, clip_id: str) -> str:
    """A digest of the clip's sweep files (relative path, size, mtime ns), so that a changed sweep
    re-reads the clip. Checks each file first: inside the dataroot (symlinks resolved), a regular
    file, a whole number of 20-byte records."""
    root = pool.source.dataroot
    rows = pool.frame_rows([clip_id])
    h = hashlib.sha256()
    for rel, tok in zip(pool.frames["lidar_path"].to_numpy()[rows], pool.frames["sample_token"].to_numpy()[rows],
                        strict=True):
        size = mtime = -1
        if rel:  # a key frame without a file fails when the clip is rasterised
            full = resolve_inside(root, rel, token=str(tok), field="lidar_path")
            st = os.stat(full)
            if st.st_size % SWEEP_RECORD_BYTES:
                raise PoolError(f"LiDAR sweep has {st.st_size} bytes, not a multiple of {SWEEP_RECORD_BYTES} "
                                f"(5 float32: x, y, z, intensity, ring)", path=full)
            size, mtime = st.st_size, st.st_mtime_ns
        h.update(f"{rel}\0{size}\0{mtime}\n".encode())
    return h.hexdigest()


#: a read of at least this many clips shows a progress bar even when every clip is cached (about 10 ms
#: a clip on 2 cores: the sweeps' signatures and the array); smaller ones (predict's chunks) stay quiet
READ_BAR_MIN_CLIPS = 128


def load_bev(pool: Pool, clip_ids, cfg: BEVConfig, progress: bool = True) -> np.ndarray:
    """(F, H, W) uint8 for every key frame of ``clip_ids`` (pool order of frames within a clip), built
    into the cache on first use and read back after. With ``progress``, a bar on stderr: over the
    clips to build (frames/s), and over every clip when a long read (READ_BAR_MIN_CLIPS) is all cached."""
    d = cache_dir(pool, cfg)
    os.makedirs(d, exist_ok=True)
    clip_ids = list(clip_ids)
    n = int(pool.clips.loc[clip_ids, "n_frames"].sum()) if clip_ids else 0
    out = np.zeros((n, cfg.size, cfg.size), dtype=np.uint8)
    long_read = progress and len(clip_ids) >= READ_BAR_MIN_CLIPS
    check = tqdm(clip_ids, desc="BEV cache (check)", unit="clip", disable=not long_read, leave=False)
    sigs = {c: _sweeps_signature(pool, c) for c in check}

    def fresh(c):
        stem = os.path.join(d, _cache_name(c))
        try:
            with open(stem + ".sig", encoding="ascii") as fh:
                return fh.read().strip() == sigs[c] and os.path.exists(stem + ".npy")
        except (OSError, UnicodeDecodeError):
            return False

    missing = [c for c in clip_ids if not fresh(c)]
    if missing:
        bar = tqdm(total=len(missing), desc="BEV cache", unit="clip", disable=not progress)
    else:
        bar = tqdm(total=len(clip_ids), desc="BEV cache (read)", unit="clip", disable=not long_read)
    pos = 0
    stale = set(missing)
    for c in clip_ids:
        f = os.path.join(d, f"{_cache_name(c)}.npy")
        nf = int(pool.clips.at[c, "n_frames"])
        arr = None
        if c not in stale:
            try:
                arr = np.load(f, allow_pickle=False)
            except (OSError, ValueError, MemoryError):
                arr = None
            if arr is not None and (arr.shape != (nf, cfg.size, cfg.size) or arr.dtype != np.uint8):
                arr = None
        if arr is None:
            arr = clip_bev(pool, c, cfg)
            buf = io.BytesIO()
            np.save(buf, arr)
            atomic_write_bytes(f, buf.getvalue())
            atomic_write_bytes(f.removesuffix(".npy") + ".sig", sigs[c].encode())  # after the array: a kill
            # between the two leaves an old or no signature, so the clip is rebuilt next time
            bar.update(1)
            bar.set_postfix(frames_per_s=f"{bar.n * nf / max(bar.format_dict['elapsed'], 1e-9):.0f}")
        elif not missing:
            bar.update(1)
        out[pos:pos + nf] = arr
        pos += nf
    bar.close()
    return out
