"""LiDAR to a bird's-eye-view raster, cached once per dataset as uint8 bit planes.

The current LIDAR_TOP key-frame sweep and the two previous key frames of the clip, moved into the
current ego frame (x forward, y left), on a square grid (default 64 m × 64 m at 0.5 m: 128 × 128,
cell [i, j] covers x = -32 + 0.5 i .., y = -32 + 0.5 j ..). Eight bit planes per cell (one byte):
bits 0-3 the current sweep in height bins z < 0.3, 0.3-1, 1-2, >= 2 m (ego frame); bit 4 density
(>= 3 returns); bit 5 intensity (a return above the sweep's 75th percentile); bits 6, 7 the
previous and the one-before sweeps above 0.3 m: the two previous key frames, or with
``history_step_s`` > 0 the LiDAR sweeps (key frames or the sweeps between them, nuScenes'
``sweeps/``) nearest to t - step and t - 2 step, each within half a step of it (else the plane is
empty), moved by their own ego poses. The cache lives in
``activead_home()/cache/bev-<hash of dataroot, version, grid>/<clip id>.npy``, (n_frames, H, W), beside
``<clip id>.sig``, a digest of the clip's sweep files (path, size, mtime), their times, ego poses and
calibration: a changed sweep, pose or calibration is re-read.
A clip id outside the nuScenes alphabet is hashed into the file name.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass

import numpy as np
from tqdm.auto import tqdm

from curation.errors import ActiveADError, PoolError
from curation.io import atomic_write_bytes, read_npy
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
    history_step_s: float = 0.0  # > 0: the history planes hold the sweeps nearest to t - k × this (s)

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


@dataclass(frozen=True)
class _Sweeps:
    """A clip's LiDAR sweeps in time order: the key frames and, where asked, those between them.

    path (S,); token (S,) for messages (a key frame's sample token, a sweep's sample_data token);
    ts (S,) µs; pose (S, 3) ego x, y (global m), yaw (rad); cal_t (S, 3) m and cal_q (S, 4, wxyz)
    the LIDAR_TOP calibration; key (S,) the key frame's row in the clip, -1 between key frames."""
    path: np.ndarray
    token: np.ndarray
    ts: np.ndarray
    pose: np.ndarray
    cal_t: np.ndarray
    cal_q: np.ndarray
    key: np.ndarray


def _clip_sweeps(pool: Pool, clip_id: str, between: bool) -> _Sweeps:
    rows = pool.frame_rows([clip_id])
    fr = pool.frames
    path = fr["lidar_path"].to_numpy()[rows].astype(object)
    token = fr["sample_token"].to_numpy()[rows].astype(object)
    ts = fr["timestamp_us"].to_numpy(np.int64)[rows]
    pose = np.column_stack([fr[c].to_numpy(np.float64)[rows] for c in ("x", "y", "yaw")])
    cal_t, cal_q = pool.lidar2ego_translation[rows], pool.lidar2ego_rotation[rows]
    key = np.arange(len(rows))
    if between:
        from curation.pool.nuscenes import load_lidar_sweeps
        sw = load_lidar_sweeps(pool.source.dataroot, pool.source.version)
        m = sw.rows_of(token)
        path = np.concatenate([path, sw.lidar_path[m]])
        token = np.concatenate([token, sw.token[m]])
        ts = np.concatenate([ts, sw.timestamp_us[m]])
        pose = np.concatenate([pose, sw.pose[m]])
        cal_t = np.concatenate([cal_t, sw.lidar2ego_translation[m]])
        cal_q = np.concatenate([cal_q, sw.lidar2ego_rotation[m]])
        key = np.concatenate([key, np.full(len(m), -1)])
        o = np.lexsort((key < 0, ts))  # time order; a key frame before a sweep of the same time
        path, token, ts, pose, cal_t, cal_q, key = (a[o] for a in (path, token, ts, pose, cal_t, cal_q, key))
    return _Sweeps(path, token, ts, pose, cal_t, cal_q, key)


def history_sources(sw: _Sweeps, cfg: BEVConfig) -> np.ndarray:
    """(n_key, history) int: the sweep (index into ``sw``) each key frame's history plane k + 1
    shows, -1 for none. Without ``history_step_s``: the k + 1-th previous key frame; with it: the
    earlier sweep nearest to t - (k + 1) × step, if within step / 2 of it (of two equally near, the
    older)."""
    kf = np.flatnonzero(sw.key >= 0)
    out = np.full((len(kf), cfg.history), -1, dtype=np.int64)
    for i, s in enumerate(kf):
        for k in range(cfg.history):
            if cfg.history_step_s <= 0:
                if i - k - 1 >= 0:
                    out[i, k] = kf[i - k - 1]
                continue
            target = sw.ts[s] - (k + 1) * cfg.history_step_s * 1e6
            cand = np.flatnonzero(sw.ts[:s] < sw.ts[s])
            if len(cand):
                j = cand[np.argmin(np.abs(sw.ts[cand] - target))]
                if abs(sw.ts[j] - target) <= cfg.history_step_s * 1e6 / 2:
                    out[i, k] = j
    return out


def clip_bev(pool: Pool, clip_id: str, cfg: BEVConfig, sw: _Sweeps | None = None) -> np.ndarray:
    """(n_frames, H, W) uint8 of one clip, computed from its sweeps (``sw``: the clip's
    :func:`_clip_sweeps` for ``cfg``, when the caller has them)."""
    if sw is None:
        sw = _clip_sweeps(pool, clip_id, cfg.history_step_s > 0)
    src = history_sources(sw, cfg)
    root = pool.source.dataroot
    ego: dict[int, np.ndarray] = {}

    def points(j: int) -> np.ndarray:
        """Sweep j's returns (N, 4) x, y, z, intensity in its own ego frame, read once."""
        if j not in ego:
            rel = sw.path[j]
            if not rel:
                raise PoolError("key frame has no LIDAR_TOP file", path=root, token=sw.token[j], field="lidar_path")
            pts = read_sweep(resolve_inside(root, rel, token=sw.token[j], field="lidar_path"))
            xyz = pts[:, :3].astype(np.float64) @ quat_matrix(sw.cal_q[j]).T + sw.cal_t[j]
            ego[j] = np.c_[xyz, pts[:, 3]]
        return ego[j]

    kf = np.flatnonzero(sw.key >= 0)
    gx, gy, gyaw = sw.pose[:, 0], sw.pose[:, 1], sw.pose[:, 2]
    out = np.zeros((len(kf), cfg.size, cfg.size), dtype=np.uint8)
    for i, s in enumerate(kf):
        sweeps = [points(s)]
        for j in src[i]:
            if j < 0:
                sweeps.append(np.zeros((0, 4)))
                continue
            p = points(j)
            c, s_ = np.cos(gyaw[j]), np.sin(gyaw[j])
            wx, wy = gx[j] + c * p[:, 0] - s_ * p[:, 1] - gx[s], gy[j] + s_ * p[:, 0] + c * p[:, 1] - gy[s]
            c2, s2 = np.cos(gyaw[s]), np.sin(gyaw[s])
            sweeps.append(np.c_[c2 * wx + s2 * wy, -s2 * wx + c2 * wy, p[:, 2], p[:, 3]])
        out[i] = rasterize(sweeps, cfg)
    return out


def cache_dir(pool: Pool, cfg: BEVConfig) -> str:
    items = asdict(cfg)
    if not items["history_step_s"]:  # the key-frame history keeps the cache folder it had before the option
        del items["history_step_s"]
    key = hashlib.sha256(repr((os.path.abspath(pool.source.dataroot), pool.source.version,
                               sorted(items.items()))).encode()).hexdigest()[:16]
    return str(activead_home() / "cache" / f"bev-{key}")


def _cache_name(clip_id: str) -> str:
    """A clip's cache file stem: its token when it fits the nuScenes alphabet, else a hash of it (a
    token is data: it never names a path)."""
    return clip_id if is_plain_token(clip_id) else "h-" + hashlib.sha256(str(clip_id).encode()).hexdigest()[:32]


def _sweeps_signature(pool: Pool, sw: _Sweeps) -> str:
    """A digest of what a clip's raster is computed from: each sweep file (relative path, size, mtime
    ns), its time, ego pose and LiDAR calibration, so that a changed sweep, pose or calibration
    re-reads the clip. Checks each file first: inside the dataroot (symlinks resolved), a regular
    file, a whole number of 20-byte records."""
    root = pool.source.dataroot
    h = hashlib.sha256()
    for rel, tok in zip(sw.path, sw.token, strict=True):
        size = mtime = -1
        if rel:  # a key frame without a file fails when the clip is rasterised
            full = resolve_inside(root, rel, token=str(tok), field="lidar_path")
            st = os.stat(full)
            if st.st_size % SWEEP_RECORD_BYTES:
                raise PoolError(f"LiDAR sweep has {st.st_size} bytes, not a multiple of {SWEEP_RECORD_BYTES} "
                                f"(5 float32: x, y, z, intensity, ring)", path=full)
            size, mtime = st.st_size, st.st_mtime_ns
        h.update(f"{rel}\0{size}\0{mtime}\n".encode())
    for a, dtype in ((sw.ts, np.int64), (sw.pose, np.float64), (sw.cal_t, np.float64), (sw.cal_q, np.float64),
                     (sw.key, np.int64)):
        h.update(np.ascontiguousarray(a, dtype=dtype).tobytes())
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
    sws = {c: _clip_sweeps(pool, c, cfg.history_step_s > 0) for c in check}
    sigs = {c: _sweeps_signature(pool, sw) for c, sw in sws.items()}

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
            try:  # header first, exact size, no pickle: a damaged or planted entry is rebuilt
                arr = read_npy(f, ActiveADError, "BEV cache entry", dtype=np.uint8, shape=(nf, cfg.size, cfg.size))
            except ActiveADError:
                arr = None
        if arr is None:
            arr = clip_bev(pool, c, cfg, sws[c])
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
