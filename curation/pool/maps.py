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
import warnings
from dataclasses import dataclass

import numpy as np

from curation.errors import PoolError
from curation.pool.jsontable import read_small
from curation.pool.paths import resolve_inside

MAP_RESOLUTION = 0.1          # m per pixel of a semantic-prior mask (the devkit's MapMask default)
COARSE = 5                    # pixels per side of the cell the mask is reduced to (0.5 m)
MAX_MAP_PIXELS = 1 << 30      # pixels one mask may claim (the default pool's largest holds 164 M)
STRIP_X = np.arange(2.0, 49.0, 2.0)       # (24,) m ahead
STRIP_Y = np.arange(-12.0, 13.0, 2.0)     # (13,) m to the left
BANDS = ((0, 4), (4, 9), (9, 13))         # STRIP_Y index ranges: right (y <= -6), own road (|y| <= 4), left (y >= 6)
STRIP_DIM = len(STRIP_X) * len(BANDS)     # 72 features per key frame
_PNG = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class CoarseMask:
    """A location's drivable mask reduced to ``COARSE`` × ``COARSE`` pixel cells: ``cells`` (h, w)
    bool, a cell drivable where most of its pixels are; ``top_m`` the mask's height in m (the global
    y of its first row's top edge); ``cell_m`` m per cell."""

    cells: np.ndarray
    top_m: float
    cell_m: float

    def __post_init__(self):
        if self.cells.ndim != 2 or self.cells.dtype != np.bool_:
            raise ValueError(f"cells must be a 2-D bool array, got {self.cells.dtype} {self.cells.shape}")

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Drivable (bool, the shape of ``x``) at global points (m); False off the mask."""
        c = np.floor(x / self.cell_m).astype(np.int64)
        r = np.floor((self.top_m - y) / self.cell_m).astype(np.int64)
        h, w = self.cells.shape
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        out = np.zeros(x.shape, dtype=bool)
        out[ok] = self.cells[r[ok], c[ok]]
        return out


_memo: dict[tuple, CoarseMask] = {}
_lock = threading.Lock()


def _png_size(path: str) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR, before anything is decoded."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise PoolError(f"cannot read the map mask ({e.strerror})", path=path) from None
    if len(head) < 24 or head[:8] != _PNG or head[12:16] != b"IHDR":
        raise PoolError("the map mask is not a PNG file", path=path)
    return struct.unpack(">II", head[16:24])


def coarse_mask(path: str) -> CoarseMask:
    """The mask PNG at ``path`` (MapMask's placement), reduced to 0.5 m cells; memoised per file
    (path, size, mtime). A file that is not a PNG, claims more than ``MAX_MAP_PIXELS`` or does not
    decode is one PoolError naming it."""
    from PIL import Image

    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    with _lock:
        if key in _memo:
            return _memo[key]
        w, h = _png_size(path)
        if not (0 < w and 0 < h and w * h <= MAX_MAP_PIXELS):
            raise PoolError(f"the map mask claims {w} x {h} pixels (at most {MAX_MAP_PIXELS} are read)", path=path)
        old = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None          # the size is bounded above, before PIL decodes anything
        try:
            with warnings.catch_warnings(), Image.open(path) as im:
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                a = np.asarray(im.convert("L") if im.mode != "L" else im)
        except (OSError, ValueError, SyntaxError) as e:
            raise PoolError(f"the map mask does not decode as a PNG image ({e})", path=path) from None
        finally:
            Image.MAX_IMAGE_PIXELS = old
        drivable = a > 127
        del a
        H, W = drivable.shape
        ph, pw = -H % COARSE, -W % COARSE
        if ph or pw:
            drivable = np.pad(drivable, ((0, ph), (0, pw)))
        votes = drivable.reshape(drivable.shape[0] // COARSE, COARSE, -1, COARSE).sum((1, 3), dtype=np.int32)
        m = CoarseMask(votes * 2 > COARSE * COARSE, top_m=H * MAP_RESOLUTION, cell_m=COARSE * MAP_RESOLUTION)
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
    loc_of_log = {str(r["token"]): r["location"] for r in logs}
    found: dict[str, str] = {}
    for r in maps:
        if not isinstance(r["log_tokens"], list) or not isinstance(r["filename"], str):
            raise PoolError("log_tokens must be a list and filename a string", path=maps_path,
                            token=str(r["token"]), field="log_tokens" if not isinstance(r["log_tokens"], list) else "filename")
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
