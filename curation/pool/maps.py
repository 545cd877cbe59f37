"""The map's drivable area along the ego's path: what a planner can read from a pool's HD map.

A nuScenes dataset holds one semantic-prior mask per location: a record of the ``map`` table names
a PNG under the dataroot (``filename``) and the logs driven there (``log_tokens``); a pixel is
drivable where its value is above 127. The devkit's ``MapMask`` places it in the global frame at
``MAP_RESOLUTION`` m per pixel: column x / 0.1, row H - y / 0.1 (y up). The simulated pool writes
the same (:mod:`curation.sim.build`). DESIGN.md §5 ("the road ahead").

:func:`road_strip` samples it, for each key frame, on a grid in the ego frame (x forward, y left):
``STRIP_X`` 2 .. 48 m ahead by 2 m, ``STRIP_Y`` -12 .. 12 m by 2 m, and keeps per distance ahead the
drivable share of three lateral bands (right y <= -6 m, the ego's road |y| <= 4 m, left y >= 6 m):
a road that widens or crosses ahead, a junction at some distance, is what the bands show.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from dataclasses import dataclass

import numpy as np

from curation.errors import PoolError
from curation.io import open_regular
from curation.pool.jsontable import read_small
from curation.pool.paths import resolve_inside, unsafe_relpaths

MAP_RESOLUTION = 0.1          # m per pixel of a semantic-prior mask (the devkit's MapMask default)
COARSE = 5                    # pixels per side of the cell the mask is reduced to (0.5 m)
MAX_MAP_PIXELS = 1 << 31      # pixels one mask may claim, decoded at one byte each (nuScenes' largest
                              # location, 3.2 x 3.7 km, is about 1.2 G at 0.1 m; the default pool's 164 M)
STRIP_X = np.arange(2.0, 49.0, 2.0)       # (24,) m ahead
STRIP_Y = np.arange(-12.0, 13.0, 2.0)     # (13,) m to the left
BANDS = ((0, 4), (4, 9), (9, 13))         # STRIP_Y index ranges: right (y <= -6), own road (|y| <= 4), left (y >= 6)
STRIP_DIM = len(STRIP_X) * len(BANDS)     # 72 features per key frame
_PNG = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class CoarseMask:
    """A location's drivable mask reduced to ``COARSE`` × ``COARSE`` pixel cells: ``cells`` (h, w)
    bool, a cell drivable where most of its pixels are (of those it holds, at the right and bottom
    edges); ``top_m`` and ``width_m`` the mask's height and width in m (its first row's top edge is
    at global y = top_m, its first column's left edge at x = 0); ``cell_m`` m per cell."""

    cells: np.ndarray
    top_m: float
    width_m: float
    cell_m: float

    def __post_init__(self):
        if self.cells.ndim != 2 or self.cells.dtype != np.bool_:
            raise ValueError(f"cells must be a 2-D bool array, got {self.cells.dtype} {self.cells.shape}")

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Drivable (bool, the shape of ``x``) at global points (m); False off the mask."""
        c = np.floor(x / self.cell_m).astype(np.int64)
        r = np.floor((self.top_m - y) / self.cell_m).astype(np.int64)
        h, w = self.cells.shape
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < h) & (x < self.width_m) & (y > 0)
        out = np.zeros(x.shape, dtype=bool)
        out[ok] = self.cells[r[ok], c[ok]]
        return out


_memo: dict[tuple, CoarseMask] = {}
_lock = threading.Lock()


def _ihdr(head: bytes, path: str) -> tuple[int, int]:
    """(width, height) from a PNG's first 26 bytes, which must be an 8-bit or 1-bit grayscale image
    (what the devkit's masks and the simulated pool's are) of at most ``MAX_MAP_PIXELS``."""
    if len(head) < 26 or head[:8] != _PNG or head[12:16] != b"IHDR":
        raise PoolError("the map mask is not a PNG file", path=path)
    w, h = struct.unpack(">II", head[16:24])
    depth, colour = head[24], head[25]
    if colour != 0 or depth not in (1, 8):
        raise PoolError(f"the map mask must be an 8-bit or 1-bit grayscale PNG (colour type {colour}, "
                        f"bit depth {depth})", path=path)
    if not (0 < w and 0 < h and w * h <= MAX_MAP_PIXELS):
        raise PoolError(f"the map mask claims {w} x {h} pixels (at most {MAX_MAP_PIXELS} are read)", path=path)
    return w, h


def coarse_mask(path: str) -> CoarseMask:
    """The mask PNG at ``path`` (MapMask's placement), reduced to 0.5 m cells; memoised per file
    (path, size, mtime). The file is opened once (a regular file, never waited on), its header read
    and bounded before anything is decoded, and decoded from the same handle without touching PIL's
    process-wide limits. A file that is not such a PNG, claims more than ``MAX_MAP_PIXELS`` or does
    not decode is one PoolError naming it."""
    from PIL import PngImagePlugin

    with open_regular(path, "map mask", lambda m: PoolError(m, path=path)) as f:
        st = os.fstat(f.fileno())
        key = (path, st.st_size, st.st_mtime_ns)
        with _lock:
            if key in _memo:
                return _memo[key]
        w, h = _ihdr(f.read(26), path)
        f.seek(0)
        try:
            im = PngImagePlugin.PngImageFile(f)
            if im.size != (w, h):
                raise ValueError(f"decoded size {im.size} differs from the header's {(w, h)}")
            im = im.convert("L") if im.mode != "L" else im
            cells = np.asarray(im.reduce(COARSE)) > 127        # the mean of each cell's pixels
        except (OSError, ValueError, SyntaxError, EOFError, zlib.error) as e:
            raise PoolError(f"the map mask does not decode as a PNG image ({e})", path=path) from None
    m = CoarseMask(cells, top_m=h * MAP_RESOLUTION, width_m=w * MAP_RESOLUTION, cell_m=COARSE * MAP_RESOLUTION)
    with _lock:
        if len(_memo) >= 8:
            _memo.pop(next(iter(_memo)))
        _memo[key] = m
    return m


def location_masks(dataroot: str, version: str, locations) -> dict[str, str]:
    """The mask file (real path) of each of ``locations``, from the ``log`` and ``map`` tables; a
    location no map record covers, or a file outside the dataroot, is one PoolError."""
    tables = os.path.join(dataroot, version)
    logs = read_small(os.path.join(tables, "log.json"), ("token", "location"))
    maps_path = os.path.join(tables, "map.json")
    maps = read_small(maps_path, ("token", "log_tokens", "filename"))
    loc_of_log = {str(r["token"]): r["location"] for r in logs if isinstance(r["location"], str)}
    found: dict[str, str] = {}
    for r in maps:
        if not isinstance(r["log_tokens"], list) or not isinstance(r["filename"], str):
            raise PoolError("log_tokens must be a list and filename a string", path=maps_path,
                            token=str(r["token"]), field="log_tokens" if not isinstance(r["log_tokens"], list) else "filename")
        if unsafe_relpaths([r["filename"]])[0]:
            raise PoolError(f"{r['filename']!r} is not a path inside the dataroot", path=maps_path,
                            token=str(r["token"]), field="filename")
        for t in r["log_tokens"]:
            loc = loc_of_log.get(str(t))
            if loc in locations and loc not in found:
                found[loc] = resolve_inside(dataroot, r["filename"], token=str(r["token"]), field="filename")
    missing = sorted(str(loc) for loc in set(locations) - set(found))
    if missing:
        raise PoolError(f"no map record covers location '{missing[0]}' (the road ahead needs its mask)", path=maps_path)
    return found


def road_strip(pool, rows: np.ndarray) -> np.ndarray:
    """(F, STRIP_DIM) float32 in [0, 1] for the pool's frame ``rows``: per distance ahead
    (``STRIP_X``, m) the drivable share of the right, own and left bands (``BANDS``), in that order,
    distance-major. The ego pose is the frame's x, y (m) and yaw (rad) in the global frame."""
    rows = np.asarray(rows, dtype=np.int64)
    out = np.zeros((len(rows), len(STRIP_X), len(BANDS)), np.float32)
    if not len(rows):
        return out.reshape(0, STRIP_DIM)
    fr = pool.frames
    loc = pool.clips["location"].reindex(fr["clip_id"].to_numpy()[rows]).to_numpy(dtype=object)
    src = pool.source
    bad = [v for v in loc if not isinstance(v, str)]
    if bad:
        raise PoolError(f"a scene's log has location {bad[0]!r}, not a name (the road ahead needs its map)",
                        path=os.path.join(src.dataroot, src.version, "log.json"), field="location")
    files = location_masks(src.dataroot, src.version, set(loc))
    X, Y = np.meshgrid(STRIP_X, STRIP_Y, indexing="ij")                  # (24, 13)
    x, y, yaw = (fr[k].to_numpy(dtype=np.float64)[rows] for k in ("x", "y", "yaw"))
    for name, path in files.items():
        r = np.flatnonzero(loc == name)
        c, s = np.cos(yaw[r])[:, None, None], np.sin(yaw[r])[:, None, None]
        gx = x[r, None, None] + c * X - s * Y
        gy = y[r, None, None] + s * X + c * Y
        d = coarse_mask(path).at(gx, gy)                                 # (n, 24, 13)
        out[r] = np.stack([d[:, :, a:b].mean(2) for a, b in BANDS], -1)
    return out.reshape(len(rows), STRIP_DIM)
