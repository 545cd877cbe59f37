"""The simulated towns: street grids written as SUMO plain XML and built by netconvert, and random
networks built by netgenerate.

Geometry in global metres, x east, y north, origin at the map's lower-left corner (so that the
devkit's map mask, 0.1 m per pixel with row 0 at the top, covers it).

- Grid towns: streets run along x and y; every third street is an arterial with 3 lanes per
  direction, the next one has 2, minor streets 1. Buildings fill the blocks between the streets.
- Random towns (``netgenerate --rand``): junctions of degree 1-5 joined by straight roads at any
  angle, 1-3 lanes per direction drawn per road, dead ends at the fringe. Buildings are axis-aligned
  boxes on a jittered lattice, kept only where they stand clear of every lane and sidewalk.

Both kinds get traffic lights, sidewalks and pedestrian crossings guessed by SUMO, buildings set back
behind the sidewalk, and parked cars in the setback of some single-lane streets; buildings and parked
cars are static and only the LiDAR and the annotations see them.

This module imports neither libsumo nor pyarrow (it runs in the SUMO worker and in the writer).
"""

from __future__ import annotations

import math
import os
import subprocess
from dataclasses import dataclass

import numpy as np

LANE_WIDTH = 3.2      # m
SIDEWALK_WIDTH = 2.0  # m
SETBACK = 4.0         # m between the sidewalk and the building line
MARGIN = 80.0         # m of empty map around the street grid; the fringe stubs end inside it
STUB = 60.0           # m, length of the dead-end stubs at the grid border (trips start there)
LOCATIONS = ("sim-grid-north", "sim-grid-south", "sim-random-east")
KINDS = ("grid", "grid", "random")  # the network kind of each location


def sumo_home() -> str:
    import sumo  # the eclipse-sumo wheel: binaries under sumo/bin, tools under sumo/tools

    return sumo.SUMO_HOME


def sumo_binary(name: str) -> str:
    return os.path.join(sumo_home(), "bin", name)


@dataclass(frozen=True)
class Street:
    """A straight street: ``axis`` 'x' (runs along x at y = ``pos``) or 'y'; lanes per direction."""

    axis: str
    pos: float
    lanes: int
    speed: float  # m/s

    @property
    def half_width(self) -> float:
        """Carriageway half-width plus the sidewalk, m."""
        return self.lanes * LANE_WIDTH + SIDEWALK_WIDTH


@dataclass
class Town:
    """A generated town. ``buildings`` (B, 5): cx, cy, length_x, width_y, height (axis-aligned, m);
    ``parked`` (P, 4): cx, cy, yaw rad, kind index into PARKED_SIZES; extent (x_max, y_max) m."""

    location: str
    streets: list[Street]
    buildings: np.ndarray
    parked: np.ndarray
    extent: tuple[float, float]
    net_file: str = ""

    def __post_init__(self):
        self.buildings = np.asarray(self.buildings, dtype=np.float64).reshape(-1, 5)
        self.parked = np.asarray(self.parked, dtype=np.float64).reshape(-1, 4)


PARKED_SIZES = ((1.85, 4.5, 1.55), (1.95, 4.9, 1.75), (2.1, 5.6, 2.3))  # w, l, h: car, SUV, van


def town_layout(location_index: int, seed: int = 0) -> tuple[list[Street], np.ndarray, np.ndarray, tuple]:
    """Streets, buildings, parked cars and extent of a town (pure, deterministic by arguments)."""
    rng = np.random.default_rng([seed, location_index, 7])
    n = 6 + location_index  # streets per axis
    streets = []
    for axis in ("x", "y"):
        gaps = rng.uniform(85.0, 125.0, size=n - 1)
        pos = MARGIN + STUB + np.concatenate([[0.0], np.cumsum(gaps)])
        for i, p in enumerate(pos):
            k = (i + location_index + (axis == "y")) % 3
            lanes, speed = ((3, 13.89), (2, 13.89), (1, 11.11))[k]
            streets.append(Street(axis, float(round(p, 1)), lanes, speed))
    xs = [s for s in streets if s.axis == "y"]  # streets along y sit at x = pos
    ys = [s for s in streets if s.axis == "x"]
    extent = (xs[-1].pos + STUB + MARGIN, ys[-1].pos + STUB + MARGIN)
    buildings, parked = [], []
    for a, b in zip(xs, xs[1:], strict=False):
        for c, d in zip(ys, ys[1:], strict=False):
            x0, x1 = a.pos + a.half_width + SETBACK, b.pos - b.half_width - SETBACK
            y0, y1 = c.pos + c.half_width + SETBACK, d.pos - d.half_width - SETBACK
            nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))
            ex = np.linspace(x0, x1, nx + 1)
            ey = np.linspace(y0, y1, ny + 1)
            for i in range(nx):
                for j in range(ny):
                    if rng.random() < 0.15:
                        continue  # an open lot
                    gx, gy = rng.uniform(2.0, 6.0, size=2)
                    lx, ly = ex[i + 1] - ex[i] - gx, ey[j + 1] - ey[j] - gy
                    buildings.append(((ex[i] + ex[i + 1]) / 2, (ey[j] + ey[j + 1]) / 2, lx, ly,
                                      rng.uniform(6.0, 24.0)))
    # parked cars in the setback along the minor streets, both sides, with gaps
    for s in streets:
        if s.lanes != 1:
            continue
        cross = xs if s.axis == "x" else ys
        for a, b in zip(cross, cross[1:], strict=False):
            lo, hi = a.pos + a.half_width + 8.0, b.pos - b.half_width - 8.0
            for side in (-1.0, 1.0):
                off = s.pos + side * (s.half_width + 1.2)
                t = lo + rng.uniform(0.0, 6.0)
                while t < hi - 5.0:
                    if rng.random() < 0.55:
                        kind = int(rng.choice(3, p=(0.7, 0.2, 0.1)))
                        yaw = 0.0 if s.axis == "x" else math.pi / 2
                        yaw += math.pi if side > 0 else 0.0
                        cx, cy = (t, off) if s.axis == "x" else (off, t)
                        parked.append((cx, cy, yaw, kind))
                    t += rng.uniform(6.0, 9.0)
    return streets, np.array(buildings), np.array(parked), extent


def _node_id(i: int, j: int) -> str:
    return f"n{i}_{j}"


def write_plain_xml(streets: list[Street], extent, folder: str) -> tuple[str, str]:
    """SUMO plain nodes/edges files of the street grid with dead-end stubs at the border."""
    xs = [s for s in streets if s.axis == "y"]
    ys = [s for s in streets if s.axis == "x"]
    nodes, edges = [], []
    for i, sx in enumerate(xs):
        for j, sy in enumerate(ys):
            big = sx.lanes >= 2 and sy.lanes >= 2
            nodes.append(f'  <node id="{_node_id(i, j)}" x="{sx.pos:.2f}" y="{sy.pos:.2f}" '
                         f'type="{"traffic_light" if big else "priority"}"/>')
    for i, sx in enumerate(xs):  # stubs south and north
        nodes.append(f'  <node id="s{i}_s" x="{sx.pos:.2f}" y="{ys[0].pos - STUB:.2f}" type="priority"/>')
        nodes.append(f'  <node id="s{i}_n" x="{sx.pos:.2f}" y="{ys[-1].pos + STUB:.2f}" type="priority"/>')
    for j, sy in enumerate(ys):
        nodes.append(f'  <node id="s{j}_w" x="{xs[0].pos - STUB:.2f}" y="{sy.pos:.2f}" type="priority"/>')
        nodes.append(f'  <node id="s{j}_e" x="{xs[-1].pos + STUB:.2f}" y="{sy.pos:.2f}" type="priority"/>')

    def pair(a: str, b: str, st: Street):
        for u, v in ((a, b), (b, a)):
            edges.append(f'  <edge id="{u}-{v}" from="{u}" to="{v}" numLanes="{st.lanes}" '
                         f'speed="{st.speed:.2f}" priority="{st.lanes}" width="{LANE_WIDTH}"/>')

    for i, sx in enumerate(xs):
        chain = [f"s{i}_s"] + [_node_id(i, j) for j in range(len(ys))] + [f"s{i}_n"]
        for a, b in zip(chain, chain[1:], strict=False):
            pair(a, b, sx)
    for j, sy in enumerate(ys):
        chain = [f"s{j}_w"] + [_node_id(i, j) for i in range(len(xs))] + [f"s{j}_e"]
        for a, b in zip(chain, chain[1:], strict=False):
            pair(a, b, sy)
    nod = os.path.join(folder, "town.nod.xml")
    edg = os.path.join(folder, "town.edg.xml")
    with open(nod, "w") as f:
        f.write("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    with open(edg, "w") as f:
        f.write("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    return nod, edg


_NET_OPTS = ("--tls.guess", "--sidewalks.guess", "--crossings.guess", "--sidewalks.guess.min-speed", "5",
             "--sidewalks.guess.max-speed", "14", "--no-turnarounds.tls", "--junctions.corner-detail", "5",
             "--default.sidewalk-width", str(SIDEWALK_WIDTH), "--tls.default-type", "static",
             "--no-warnings")


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{what} failed: {res.stderr.strip()[-800:]}")


def location_kind(location_index: int) -> str:
    return KINDS[location_index % len(KINDS)]


def build_town(location_index: int, folder: str, seed: int = 0) -> Town:
    """Lay out a town and build its SUMO network ``folder/town.net.xml`` (deterministic by arguments)."""
    os.makedirs(folder, exist_ok=True)
    net = os.path.join(folder, "town.net.xml")
    location = LOCATIONS[location_index % len(LOCATIONS)]
    if location_kind(location_index) == "random":
        extent = build_random_net(net, location_index, seed)
        buildings, parked = random_town_layout(lane_geometry(net), extent, location_index, seed)
        return Town(location, [], buildings, parked, extent, net)
    streets, buildings, parked, extent = town_layout(location_index, seed)
    nod, edg = write_plain_xml(streets, extent, folder)
    _run([sumo_binary("netconvert"), "-n", nod, "-e", edg, "-o", net, "--offset.disable-normalization",
          *_NET_OPTS, "--seed", str(seed)], "netconvert")
    return Town(location, streets, buildings, parked, extent, net)


# ------------------------------------------------------------------------------ random towns
def _net_seed(location_index: int, seed: int) -> int:
    return int(np.random.default_rng([seed, location_index, 11]).integers(1, 2**31 - 1))


def build_random_net(net: str, location_index: int, seed: int) -> tuple[float, float]:
    """A random network by netgenerate, shifted so that its boundary sits MARGIN inside the map.

    Returns the map extent (x_max, y_max), m. Two passes: the first finds the raw boundary."""
    import xml.etree.ElementTree as ET

    base = [sumo_binary("netgenerate"), "--rand", "--rand.iterations", "80", "--rand.min-distance", "85",
            "--rand.max-distance", "140", "--rand.min-angle", "50", "--rand.connectivity", "0.9",
            "--rand.neighbor-dist1", "0", "--rand.neighbor-dist2", "1", "--rand.neighbor-dist3", "4",
            "--rand.neighbor-dist4", "6", "--rand.neighbor-dist5", "1", "--rand.neighbor-dist6", "0",
            "--random-lanenumber", "--default.lanenumber", "3", "--default.speed", "13.89",
            "--default.lanewidth", str(LANE_WIDTH), "--offset.disable-normalization", *_NET_OPTS,
            "--seed", str(_net_seed(location_index, seed))]

    def boundary() -> list[float]:
        loc = next(ET.parse(net).getroot().iter("location"))
        return [float(v) for v in loc.get("convBoundary").split(",")]

    _run([*base, "-o", net], "netgenerate")
    x0, y0, _, _ = boundary()
    _run([*base, "--offset.x", f"{MARGIN - x0:.2f}", "--offset.y", f"{MARGIN - y0:.2f}", "-o", net],
         "netgenerate")
    _, _, x1, y1 = boundary()
    return (float(math.ceil(x1 + MARGIN)), float(math.ceil(y1 + MARGIN)))


@dataclass
class LaneGeometry:
    """Lane centre lines of a network, resampled every ``step`` m.

    points (N, 2) m; half_width (N,) m; vehicle (N,) bool (False: sidewalk); lane (N,) lane number;
    single (N,) bool: the point lies on the only vehicle lane of a normal (not internal) edge;
    heading (N,) rad along the lane; s (N,) m from the lane's start; length (N,) m of the lane."""

    points: np.ndarray
    half_width: np.ndarray
    vehicle: np.ndarray
    lane: np.ndarray
    single: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    length: np.ndarray
    outer: np.ndarray  # (N,) m: offset from this lane's centre to the outer edge of the edge's sidewalk


def lane_geometry(net_file: str, step: float = 2.0) -> LaneGeometry:
    """Every lane of ``net_file`` (internal ones included) resampled along its shape."""
    import xml.etree.ElementTree as ET

    cols: dict[str, list] = {k: [] for k in ("p", "hw", "veh", "lane", "single", "hd", "s", "len", "outer")}
    n_lane = 0
    for edge in ET.parse(net_file).getroot().iter("edge"):
        if edge.get("function") in ("walkingarea", "crossing"):
            continue
        lanes = list(edge.iter("lane"))
        veh = [ln.get("allow", "") != "pedestrian" for ln in lanes]
        widths = [float(ln.get("width", LANE_WIDTH)) for ln in lanes]
        single = edge.get("function") is None and sum(veh) == 1
        for idx, (ln, is_veh, w) in enumerate(zip(lanes, veh, widths, strict=True)):
            xy = np.array([[float(v) for v in p.split(",")[:2]] for p in ln.get("shape", "").split()])
            if len(xy) < 2:
                continue
            seg = np.diff(xy, axis=0)
            seg_len = np.hypot(seg[:, 0], seg[:, 1])
            cum = np.concatenate([[0.0], np.cumsum(seg_len)])
            total = float(cum[-1])
            if total <= 0:
                continue
            s = np.linspace(0.0, total, max(2, int(math.ceil(total / step)) + 1))
            k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
            t = ((s - cum[k]) / np.maximum(seg_len[k], 1e-9))[:, None]
            pts = xy[k] + t * seg[k]
            outer = w / 2 + sum(widths[:idx])  # lane 0 is the rightmost (the sidewalk when there is one)
            cols["p"].append(pts)
            for key, val in (("hw", w / 2), ("veh", is_veh), ("lane", n_lane), ("single", single and is_veh),
                             ("len", total), ("outer", outer)):
                cols[key].append(np.full(len(s), val))
            cols["hd"].append(np.arctan2(seg[k, 1], seg[k, 0]))
            cols["s"].append(s)
            n_lane += 1
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return LaneGeometry(cat["p"], cat["hw"], cat["veh"].astype(bool), cat["lane"].astype(np.int64),
                        cat["single"].astype(bool), cat["hd"], cat["s"], cat["len"], cat["outer"])


def _box_clearance(boxes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(B, N) distance, m, from each axis-aligned box (cx, cy, lx, ly, ...) to each point (0 inside)."""
    dx = np.maximum(np.abs(points[None, :, 0] - boxes[:, None, 0]) - boxes[:, None, 2] / 2, 0.0)
    dy = np.maximum(np.abs(points[None, :, 1] - boxes[:, None, 1]) - boxes[:, None, 3] / 2, 0.0)
    return np.hypot(dx, dy)


def random_town_layout(geo: LaneGeometry, extent, location_index: int, seed: int):
    """Buildings (B, 5) and parked cars (P, 4) of a random town, clear of every lane (pure)."""
    rng = np.random.default_rng([seed, location_index, 13])
    lo = geo.points.min(axis=0) - 30.0
    hi = geo.points.max(axis=0) + 30.0
    cell = 34.0
    gx = np.arange(lo[0] + cell / 2, hi[0], cell)
    gy = np.arange(lo[1] + cell / 2, hi[1], cell)
    cx, cy = (a.ravel() for a in np.meshgrid(gx, gy, indexing="ij"))
    m = len(cx)
    cand = np.stack([cx + rng.uniform(-4, 4, m), cy + rng.uniform(-4, 4, m), rng.uniform(14, 30, m),
                     rng.uniform(14, 30, m), rng.uniform(6.0, 24.0, m)], axis=1)
    need = geo.half_width + SETBACK
    keep = np.ones(m, dtype=bool)
    near = np.zeros(m, dtype=bool)
    for i in range(0, m, 128):  # (128, N) at a time
        d = _box_clearance(cand[i:i + 128], geo.points)
        keep[i:i + 128] = (d > need[None, :]).all(axis=1)
        near[i:i + 128] = (d < 40.0).any(axis=1)  # no buildings far out in the fields
    keep &= near & (rng.random(m) >= 0.15)  # some open lots
    buildings = cand[keep]
    # parked cars: beside the single-lane streets, beyond the sidewalk, away from the junctions
    parked = []
    veh = geo.points[geo.vehicle]
    veh_hw = geo.half_width[geo.vehicle]
    lane_ids = np.unique(geo.lane[geo.single])
    for ln in lane_ids:
        sel = np.flatnonzero(geo.lane == ln)
        length = geo.length[sel[0]]
        if length < 40.0:
            continue
        t = 12.0 + rng.uniform(0.0, 6.0)
        while t < length - 12.0:
            if rng.random() < 0.55:
                j = sel[min(int(np.searchsorted(geo.s[sel], t)), len(sel) - 1)]
                h = geo.heading[j]
                off = geo.outer[j] + 1.2  # beyond the sidewalk's outer edge
                p = geo.points[j] + off * np.array([math.sin(h), -math.cos(h)])  # to the right
                clear = np.hypot(*(veh - p).T) - veh_hw
                if clear.min() > 2.2:  # off every carriageway (its own lane's edge is ~3.2 m away)
                    kind = int(rng.choice(3, p=(0.7, 0.2, 0.1)))
                    parked.append((p[0], p[1], h, kind))  # facing the traffic's direction
            t += rng.uniform(6.0, 9.0)
    if parked:
        pk = np.array(parked)
        # and never inside a building
        ok = (_box_clearance(buildings, pk[:, :2]) > 1.5).all(axis=0) if len(buildings) else np.ones(len(pk), bool)
        parked = pk[ok]
    return buildings, np.asarray(parked, dtype=np.float64).reshape(-1, 4)


def lane_shapes(net_file: str) -> list[dict]:
    """Vehicle lanes' centre lines of a SUMO network: [{"id", "xy": [[x, y], ...]}] (m), in file order.

    Sidewalks, crossings and walking areas are left out; junction-internal lanes are kept."""
    import xml.etree.ElementTree as ET

    out = []
    for edge in ET.parse(net_file).getroot().iter("edge"):
        if edge.get("function") in ("walkingarea", "crossing"):
            continue
        for lane in edge.iter("lane"):
            allow = lane.get("allow", "")
            if allow in ("pedestrian",) or lane.get("disallow", "") == "all":
                continue
            pts = [[round(float(a), 2), round(float(b), 2)] for a, b in
                   (p.split(",")[:2] for p in lane.get("shape", "").split())]
            if len(pts) >= 2:
                out.append({"id": lane.get("id"), "width": float(lane.get("width", LANE_WIDTH)), "xy": pts})
    return out


def drivable_mask(lanes: list[dict], extent, resolution: float = 0.1) -> np.ndarray:
    """uint8 mask (H, W), 255 = drivable, row 0 at y = extent[1] (the devkit's MapMask convention)."""
    from PIL import Image, ImageDraw

    w, h = int(math.ceil(extent[0] / resolution)), int(math.ceil(extent[1] / resolution))
    img = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(img)
    for lane in lanes:
        pts = [(x / resolution, h - y / resolution) for x, y in lane["xy"]]
        width = max(1, int(round(lane["width"] / resolution)))
        draw.line(pts, fill=255, width=width, joint="curve")
        r = width / 2
        for x, y in (pts[0], pts[-1]):
            draw.ellipse((x - r, y - r, x + r, y + r), fill=255)
    return np.asarray(img, dtype=np.uint8)
