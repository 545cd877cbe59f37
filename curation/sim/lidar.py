"""A simulated spinning LiDAR (LIDAR_TOP): rays against boxes and the ground, vectorised numpy.

Boxes are (B, 7): cx, cy, cz, l, w, h, yaw (global metres, rad; l along the box's heading). The
ground is the plane z = 0. A ray is only tested against the boxes whose footprint falls in its
azimuth sector and whose elevation band it can reach before the ground (candidate pairs, never a
dense rays x boxes matrix), and takes the nearest hit. Returns are in the LIDAR_TOP frame of
nuScenes: x right, y forward, z up, the sensor at ``SENSOR_T`` in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from curation.pool.rules import wrap_pi

SENSOR_T = (0.943713, 0.0, 1.84023)                             # m, in the ego frame (nuScenes)
SENSOR_Q = (math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4))  # wxyz: x right, y forward
GROUND, NOTHING = -1, -2


DEFAULT_AZIMUTHS = 180  # columns per ring (2°) of the default pool; an HDL-32E has about 1,080


@dataclass(frozen=True)
class LidarSpec:
    """Beam pattern and sensor model: a 32-ring sensor (HDL-32E elevations) at ``azimuths`` columns.

    range_m: maximum range; range_noise_m: std of the range noise; dropout: probability that a
    return is lost; spurious: probability that a ray returns a spurious near point (rain).
    """

    rings: int = 32
    elev_min_deg: float = -30.67
    elev_max_deg: float = 10.67
    azimuths: int = DEFAULT_AZIMUTHS
    range_m: float = 70.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.02
    dropout: float = 0.01
    spurious: float = 0.0

    def __post_init__(self):
        if self.rings < 1 or self.azimuths < 4 or self.range_m <= self.min_range_m:
            raise ValueError(f"bad LidarSpec {self}")

    @property
    def elevations(self) -> np.ndarray:
        """(rings,) rad, ascending."""
        return np.deg2rad(np.linspace(self.elev_min_deg, self.elev_max_deg, self.rings))


def cast(origin: np.ndarray, heading: float, boxes: np.ndarray, spec: LidarSpec,
         az_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast one sweep from ``origin`` (3,) global with the sensor's forward at ``heading`` (rad).

    Returns (dist (R,), hit (R,) int box index or GROUND or NOTHING, direction (R, 3) global unit
    vectors, ring (R,) int) for R = rings * azimuths rays in ring-major order; dist is inf where
    nothing is hit within range.
    """
    o = np.asarray(origin, dtype=np.float64)
    elev = spec.elevations
    n_r, n_a = spec.rings, spec.azimuths
    daz = 2 * np.pi / n_a
    az = heading + az_offset + daz * np.arange(n_a)            # global azimuths of the columns
    ce, se = np.cos(elev), np.sin(elev)
    dirs = np.empty((n_r, n_a, 3))
    dirs[..., 0] = ce[:, None] * np.cos(az)[None, :]
    dirs[..., 1] = ce[:, None] * np.sin(az)[None, :]
    dirs[..., 2] = se[:, None]
    dirs = dirs.reshape(-1, 3)
    ring = np.repeat(np.arange(n_r), n_a)
    dist = np.full(n_r * n_a, np.inf)
    hit = np.full(n_r * n_a, NOTHING, dtype=np.int64)
    # ground
    down = dirs[:, 2] < -1e-9
    tg = np.where(down, -o[2] / np.where(down, dirs[:, 2], -1.0), np.inf)
    g = tg <= spec.range_m
    dist[g], hit[g] = tg[g], GROUND

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(boxes):
        _cast_boxes(o, heading + az_offset, boxes, spec, elev, dirs, dist, hit)
    return dist, hit, dirs, ring


def _cast_boxes(o, az0, boxes, spec, elev, dirs, dist, hit):
    n_a = spec.azimuths
    daz = 2 * np.pi / n_a
    cx, cy, cz, ln, wd, ht, yaw = boxes.T
    c, s = np.cos(yaw), np.sin(yaw)
    # footprint corners (B, 4, 2)
    sx = np.array([1, 1, -1, -1]) * 0.5
    sy = np.array([1, -1, -1, 1]) * 0.5
    kx = cx[:, None] + c[:, None] * (sx * ln[:, None]) - s[:, None] * (sy * wd[:, None])
    ky = cy[:, None] + s[:, None] * (sx * ln[:, None]) + c[:, None] * (sy * wd[:, None])
    rx, ry = kx - o[0], ky - o[1]
    corner_d = np.hypot(rx, ry)
    centre_a = np.arctan2(cy - o[1], cx - o[0])
    delta = wrap_pi(np.arctan2(ry, rx) - centre_a[:, None])
    # origin inside a footprint: every column
    lx = c * (o[0] - cx) + s * (o[1] - cy)
    ly = -s * (o[0] - cx) + c * (o[1] - cy)
    inside = (np.abs(lx) <= ln / 2) & (np.abs(ly) <= wd / 2)
    a_lo = wrap_pi(centre_a + delta.min(axis=1) - az0)
    span = delta.max(axis=1) - delta.min(axis=1)
    c_lo = np.floor(a_lo / daz).astype(np.int64)
    n_c = np.where(inside, n_a, np.minimum(np.ceil(span / daz).astype(np.int64) + 2, n_a))
    c_lo = np.where(inside, 0, c_lo)
    # elevation band: the lowest ray that hits the box meets its bottom at the nearest footprint
    # point (a lower ray meets the ground first); the highest meets its top
    near = np.hypot(np.maximum(np.abs(lx) - ln / 2, 0.0), np.maximum(np.abs(ly) - wd / 2, 0.0))
    near = np.maximum(near, 0.05)
    far = corner_d.max(axis=1)
    bottom, top = cz - ht / 2, cz + ht / 2
    e_lo = np.arctan2(np.maximum(bottom, 0.0) - o[2], near)
    e_hi = np.arctan2(top - o[2], np.where(top > o[2], near, far))
    reach = near <= spec.range_m
    r_lo = np.searchsorted(elev, e_lo, side="left")
    r_hi = np.searchsorted(elev, e_hi, side="right")
    n_rr = np.where(reach, np.maximum(r_hi - r_lo, 0), 0)
    count = n_rr * n_c
    total = int(count.sum())
    if total == 0:
        return
    b = np.repeat(np.arange(len(boxes)), count)
    start = np.cumsum(count) - count
    k = np.arange(total) - np.repeat(start, count)
    nc_b = n_c[b]
    rr = r_lo[b] + k // nc_b
    cc = (c_lo[b] + k % nc_b) % n_a
    ray = rr * n_a + cc
    d = dirs[ray]
    # slab test in the box frame
    ox, oy, oz = o[0] - cx[b], o[1] - cy[b], o[2] - cz[b]
    cb, sb = c[b], s[b]
    po = np.stack([cb * ox + sb * oy, -sb * ox + cb * oy, oz], axis=1)
    pd_ = np.stack([cb * d[:, 0] + sb * d[:, 1], -sb * d[:, 0] + cb * d[:, 1], d[:, 2]], axis=1)
    half = np.stack([ln[b], wd[b], ht[b]], axis=1) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / pd_
        t1 = (-half - po) * inv
        t2 = (half - po) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    ok = (tmax >= tmin) & (tmin > 1e-6) & (tmin <= spec.range_m)
    if not ok.any():
        return
    ray, tmin, b = ray[ok], tmin[ok], b[ok]
    best = np.full(dist.shape[0], np.inf)
    np.minimum.at(best, ray, tmin)
    win = tmin == best[ray]
    first = np.full(dist.shape[0], len(boxes), dtype=np.int64)  # ties go to the lowest box index
    np.minimum.at(first, ray[win], b[win])
    rw = np.flatnonzero((first < len(boxes)) & (best < dist))
    dist[rw] = best[rw]
    hit[rw] = first[rw]


def sweep(origin: np.ndarray, heading: float, boxes: np.ndarray, intensity_of_box: np.ndarray,
          spec: LidarSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One noisy sweep: points (N, 5) x, y, z, intensity, ring in the LIDAR_TOP frame, and the
    number of returns on each box (B,). ``intensity_of_box`` (B,) mean intensity (0..255)."""
    az_offset = float(rng.uniform(0.0, 2 * np.pi / spec.azimuths))
    dist, hit, dirs, ring = cast(origin, heading, boxes, spec, az_offset)
    n = dist.shape[0]
    keep = np.isfinite(dist) & (dist >= spec.min_range_m)
    keep &= rng.random(n) >= spec.dropout
    dist = dist + rng.normal(0.0, spec.range_noise_m, size=n)
    inten = np.where(hit == GROUND, 8.0, 0.0)
    box_hit = hit >= 0
    if len(intensity_of_box):
        inten[box_hit] = np.asarray(intensity_of_box, dtype=np.float64)[hit[box_hit]]
    inten = inten * rng.uniform(0.7, 1.3, size=n)
    if spec.spurious > 0:  # rain drops: near returns of low intensity
        sp = rng.random(n) < spec.spurious
        dist[sp] = rng.uniform(spec.min_range_m, 6.0, size=int(sp.sum()))
        inten[sp] = rng.uniform(0.0, 3.0, size=int(sp.sum()))
        keep |= sp
        hit = np.where(sp, NOTHING, hit)
    counts = np.bincount(hit[keep & (hit >= 0)], minlength=len(boxes))
    p = np.asarray(origin)[None, :] + dirs[keep] * dist[keep, None]
    # global -> LIDAR_TOP: rotate by -heading about z around the sensor, then x right, y forward
    d = p - np.asarray(origin)[None, :]
    ch, sh = math.cos(heading), math.sin(heading)
    fwd = ch * d[:, 0] + sh * d[:, 1]
    left = -sh * d[:, 0] + ch * d[:, 1]
    pts = np.column_stack([-left, fwd, d[:, 2], np.clip(inten[keep], 0, 255), ring[keep].astype(np.float64)])
    return pts.astype(np.float32), counts.astype(np.int64)


def sensor_origin(ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """Global sensor position (3,) for an ego pose (z = 0 at the ego origin)."""
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    return np.array([ego_xy[0] + c * SENSOR_T[0] - s * SENSOR_T[1],
                     ego_xy[1] + s * SENSOR_T[0] + c * SENSOR_T[1], SENSOR_T[2]])
