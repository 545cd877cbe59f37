"""The road ahead from a pool's map (curation.pool.maps): the devkit's mask placement, the ego-frame
strip and its bands, hostile map files, and the plan head that reads it (map-bev)."""

import json
import os
import struct
import zlib
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from curation.errors import PoolError
from curation.pool import maps
from curation.pool.maps import BANDS, STRIP_DIM, STRIP_X, road_strip
from curation.sim.town import drivable_mask
from model.net import BEVNet, bev_input

EXTENT = (120.0, 100.0)                 # m: the mask is 1200 x 1000 pixels at 0.1 m
EAST_WEST = {"xy": [[0.0, 50.0], [120.0, 50.0]], "width": 10.0}     # a road over y = 45 .. 55 m
NORTH_SOUTH = {"xy": [[74.0, 0.0], [74.0, 100.0]], "width": 10.0}   # crossing it over x = 69 .. 79 m


def _world(root, lanes=(EAST_WEST, NORTH_SOUTH), version="v1.0-t", filename="maps/m.png", png: bytes | None = None):
    """A dataroot whose one location 'town' has the mask the simulated pool's writer draws."""
    from PIL import Image
    os.makedirs(os.path.join(root, version), exist_ok=True)
    os.makedirs(os.path.join(root, "maps"), exist_ok=True)
    with open(os.path.join(root, version, "log.json"), "w") as f:
        json.dump([{"token": "log-1", "location": "town"}], f)
    with open(os.path.join(root, version, "map.json"), "w") as f:
        json.dump([{"token": "map-1", "log_tokens": ["log-1"], "category": "semantic_prior", "filename": filename}], f)
    path = os.path.join(root, filename)
    if png:
        with open(path, "wb") as f:
            f.write(png)
    elif png is not None:                 # b"": no file at all
        pass
    elif os.path.dirname(os.path.realpath(path)).startswith(os.path.realpath(root)):
        Image.fromarray(drivable_mask(list(lanes), EXTENT, maps.MAP_RESOLUTION)).save(path)
    return str(root), version


def _pool(root, version, poses, location="town"):
    """What road_strip reads of a Pool: frames (clip_id, x, y, yaw), clips' location, the source."""
    frames = pd.DataFrame({"clip_id": ["c"] * len(poses), "x": [p[0] for p in poses],
                           "y": [p[1] for p in poses], "yaw": [p[2] for p in poses]})
    clips = pd.DataFrame({"location": [location]}, index=pd.Index(["c"], name="clip_id"))
    return SimpleNamespace(frames=frames, clips=clips, source=SimpleNamespace(dataroot=root, version=version))


def _bands(strip):
    """(F, 72) -> (F, 24, 3): right, own road, left per distance ahead."""
    return strip.reshape(len(strip), len(STRIP_X), len(BANDS))


def test_a_crossing_road_shows_in_the_side_bands_at_its_distance(tmp_path):
    root, version = _world(tmp_path)
    # heading east 30 m before the crossing, and heading north on it 26 m before the east-west road
    strip = road_strip(_pool(root, version, [(40.0, 50.0, 0.0), (74.0, 20.0, np.pi / 2)]), np.arange(2))
    assert strip.shape == (2, STRIP_DIM) and strip.dtype == np.float32
    b = _bands(strip)
    cross_east = (STRIP_X >= 30) & (STRIP_X <= 36)          # x = 70 .. 76 m, inside 69 .. 79 m
    np.testing.assert_array_equal(b[0, :, 1], 1.0)          # the ego's own road all the way
    assert (b[0, cross_east, 0] == 1).all() and (b[0, cross_east, 2] == 1).all()
    assert (b[0, ~cross_east & ((STRIP_X < 28) | (STRIP_X > 40)), ::2] == 0).all()
    cross_north = (STRIP_X >= 28) & (STRIP_X <= 32)         # y = 48 .. 52 m, inside 45 .. 55 m
    assert (b[1, cross_north, 0] == 1).all() and (b[1, cross_north, 2] == 1).all()
    assert (b[1, (STRIP_X < 24) | (STRIP_X > 36), ::2] == 0).all()
    np.testing.assert_array_equal(b[1, :, 1], 1.0)          # the north-south road all the way (y = 22 .. 68 m)


def test_left_is_left_and_the_map_ends_undrivable(tmp_path):
    root, version = _world(tmp_path, lanes=(EAST_WEST, {"xy": [[74.0, 50.0], [74.0, 100.0]], "width": 10.0}))
    # a T junction: the side road leaves to the north only. Heading east it is on the left (y > 0),
    # heading west on the right; a frame far off the map sees nothing.
    strip = road_strip(_pool(root, version, [(40.0, 50.0, 0.0), (108.0, 50.0, np.pi), (-500.0, -500.0, 0.0)]),
                       np.arange(3))
    b = _bands(strip)
    at = (STRIP_X >= 30) & (STRIP_X <= 36)
    assert (b[0, at, 2] == 1).all() and (b[0, at, 0] == 0).all()
    assert (b[1, at, 0] == 1).all() and (b[1, at, 2] == 0).all()
    np.testing.assert_array_equal(strip[2], 0.0)
    assert road_strip(_pool(root, version, [(40.0, 50.0, 0.0)]), np.zeros(0, int)).shape == (0, STRIP_DIM)


def test_an_edited_mask_is_read_again(tmp_path):
    root, version = _world(tmp_path)
    pool = _pool(root, version, [(40.0, 50.0, 0.0)])
    before = road_strip(pool, np.arange(1))
    _world(tmp_path, lanes=(EAST_WEST,))                     # the crossing removed
    st = os.stat(os.path.join(root, "maps/m.png"))
    os.utime(os.path.join(root, "maps/m.png"), ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    after = _bands(road_strip(pool, np.arange(1)))
    assert _bands(before)[0, :, ::2].sum() > 0 and after[0, :, ::2].sum() == 0


def test_the_edge_cells_count_only_the_pixels_they_hold(tmp_path):
    """A 13 x 12 pixel mask (not a multiple of the 5-pixel cell): its bottom-right 3 x 2 pixels are
    drivable, which is all of the last cell holds; past the mask's right and bottom edges nothing is."""
    from PIL import Image
    a = np.zeros((12, 13), np.uint8)
    a[10:, 10:] = 255
    Image.fromarray(a).save(tmp_path / "m.png")
    m = maps.coarse_mask(str(tmp_path / "m.png"))
    assert m.cells.shape == (3, 3) and m.cells.sum() == 1 and m.cells[2, 2]
    x = np.array([1.15, 1.29, 1.31, 1.15, 0.5])             # m; the mask spans x 0 .. 1.3, y 0 .. 1.2
    y = np.array([0.15, 0.01, 0.15, -0.01, 0.15])
    np.testing.assert_array_equal(m.at(x, y), [True, True, False, False, False])


def test_a_one_bit_mask_reads_as_its_eight_bit_twin(tmp_path):
    from PIL import Image
    a = drivable_mask([EAST_WEST, NORTH_SOUTH], EXTENT, maps.MAP_RESOLUTION)
    Image.fromarray(a).save(tmp_path / "m8.png")
    Image.fromarray(a).convert("1").save(tmp_path / "m1.png")
    with open(tmp_path / "m1.png", "rb") as f:
        assert f.read(26)[24:26] == bytes([1, 0])           # bit depth 1, grayscale
    eight, one = maps.coarse_mask(str(tmp_path / "m8.png")), maps.coarse_mask(str(tmp_path / "m1.png"))
    assert eight.cells.any()
    np.testing.assert_array_equal(one.cells, eight.cells)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png(w: int, h: int, body: bytes = b"", colour: int = 0) -> bytes:
    ihdr = _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
    return b"\x89PNG\r\n\x1a\n" + ihdr + (_png_chunk(b"IDAT", body) if body else b"") + _png_chunk(b"IEND", b"")


@pytest.mark.parametrize("case, expect", [
    ("no-map-table", "map.json: table not found"),
    ("location-not-covered", "no map record covers location 'elsewhere'"),
    ("outside-dataroot", "'../outside.png' is not a path inside the dataroot"),
    ("not-a-png", "the map mask is not a PNG file"),
    ("claims-too-many-pixels", "claims 1048576 x 1048576 pixels"),
    ("does-not-decode", "does not decode as a PNG image"),
    ("log-tokens-not-a-list", "log_tokens must be a list"),
    ("filename-not-a-string", "log_tokens must be a list and filename a string"),
    ("nul-in-filename", "is not a path inside the dataroot"),
    ("symlink-outside", "resolves outside the dataroot"),
    ("directory-as-mask", "is a directory"),
    ("fifo-as-mask", "not a regular file"),
    ("colour-png", "must be an 8-bit or 1-bit grayscale PNG (colour type 6"),
    ("location-not-a-name", "has location ['town'], not a name"),
])
def test_a_hostile_map_is_one_line_naming_the_file(tmp_path, case, expect, no_hang):
    root, version = str(tmp_path / "root"), "v1.0-t"
    location = "town"
    if case == "outside-dataroot":
        _world(root, filename="../outside.png")
    elif case == "not-a-png":
        _world(root, png=b"GIF89a" + bytes(100))
    elif case == "claims-too-many-pixels":
        _world(root, png=_png(1 << 20, 1 << 20, zlib.compress(bytes(1000))))
    elif case == "does-not-decode":
        _world(root, png=_png(64, 64, b"not zlib data at all"))
    elif case == "nul-in-filename":
        _world(root, filename="maps/m\x00.png", png=b"")
    elif case == "colour-png":            # a 32768^2 RGBA claim: 4 GB decoded from a few bytes
        _world(root, png=_png(1 << 15, 1 << 15, zlib.compress(bytes(1000)), colour=6))
    else:
        _world(root)
    mask = os.path.join(root, "maps/m.png")
    if case == "symlink-outside":
        os.replace(mask, tmp_path / "elsewhere.png")
        os.symlink(tmp_path / "elsewhere.png", mask)
    elif case == "directory-as-mask":
        os.remove(mask)
        os.mkdir(mask)
    elif case == "fifo-as-mask":
        os.remove(mask)
        os.mkfifo(mask)
    if case == "no-map-table":
        os.remove(os.path.join(root, version, "map.json"))
    if case == "location-not-covered":
        location = "elsewhere"
    if case == "location-not-a-name":
        location = ["town"]
    if case in ("log-tokens-not-a-list", "filename-not-a-string"):
        record = {"token": "map-1", "log_tokens": ["log-1"], "filename": 5} if case == "filename-not-a-string" else \
            {"token": "map-1", "log_tokens": "log-1", "filename": "maps/m.png"}
        with open(os.path.join(root, version, "map.json"), "w") as f:
            json.dump([record], f)
    with pytest.raises(PoolError) as e:
        road_strip(_pool(root, version, [(40.0, 50.0, 0.0)], location), np.arange(1))
    msg = str(e.value)
    assert expect in msg and "\n" not in msg, msg
    assert root in msg or os.path.realpath(root) in msg, msg


def test_the_plan_head_reads_the_road_and_asks_for_it():
    torch.manual_seed(0)
    net = BEVNet(width=8, road_dim=STRIP_DIM).eval()
    bev = torch.zeros(2, 128, 128, dtype=torch.uint8)
    ego = torch.tensor([[0.8, 0, 0, 0, 0, 1]] * 2)
    with pytest.raises(ValueError, match=r"expected road \(2, 72\), got None"):
        net(bev_input(bev), ego)
    road = torch.zeros(2, STRIP_DIM)
    p0 = net(bev_input(bev), ego, road)["plan"]
    torch.testing.assert_close(p0[0, 0, :, 0], 8.0 * torch.arange(0.5, 3.01, 0.5))   # zero-initialised heads
    torch.nn.init.normal_(net.plan[-1].weight)
    p0 = net(bev_input(bev), ego, road)["plan"]
    assert not torch.allclose(net(bev_input(bev), ego, road + 1.0)["plan"], p0)
    assert BEVNet(width=8).plan[0].in_features + STRIP_DIM == net.plan[0].in_features


def _stop_at_the_junction(n: int, rng: np.random.Generator):
    """Frames at 8 m/s where a junction lies 4 .. 48 m ahead: the road's side bands are drivable at
    its distance. The recorded plan stops 2 m before it when it is within 24 m, else goes on at 8 m/s."""
    d = rng.choice(STRIP_X[1:-2], n)
    road = np.zeros((n, len(STRIP_X), len(BANDS)), np.float32)
    road[:, :, 1] = 1.0
    at = np.abs(STRIP_X[None] - d[:, None]) < 1.0
    road[at[..., None] & np.array([True, False, True])[None, None]] = 1.0
    t = np.arange(0.5, 3.01, 0.5)
    x = np.where(d[:, None] <= 24, np.minimum(8.0 * t[None], d[:, None] - 2.0), 8.0 * t[None])
    fut = np.stack([x, np.zeros_like(x)], -1).astype(np.float32)
    return torch.from_numpy(road.reshape(n, -1)), torch.from_numpy(fut)


def test_only_a_plan_head_that_reads_the_map_stops_at_the_junction():
    """The case the map is for: the same ego state and an empty LiDAR, and a plan that depends on
    where the junction ahead is. lidar-bev's plan head cannot know it; map-bev's learns it."""
    from model.common import command_l1
    rng = np.random.default_rng(0)
    n = 64
    ego = torch.tensor([[0.8, 0, 0, 0, 0, 1]]).expand(n, -1)
    cmd, mask = torch.full((n,), 2, dtype=torch.int64), torch.ones(n, 6)
    bev = bev_input(torch.zeros(n, 32, 32, dtype=torch.uint8))
    err = {}
    for road_dim in (0, STRIP_DIM):
        torch.manual_seed(0)
        net = BEVNet(width=8, road_dim=road_dim)
        opt = torch.optim.AdamW(net.parameters(), 3e-3)
        for _ in range(200):
            road, fut = _stop_at_the_junction(n, rng)
            loss = command_l1(net(bev, ego, road if road_dim else None)["plan"], cmd, fut, mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        road, fut = _stop_at_the_junction(n, np.random.default_rng(1))
        with torch.no_grad():
            err[road_dim] = float(command_l1(net(bev, ego, road if road_dim else None)["plan"], cmd, fut, mask))
    assert err[STRIP_DIM] < 0.3 * err[0], err


def test_map_bev_contract_seed_and_checkpoint(pool, tmp_path):
    from curation.oracle import Oracle
    from curation.planner import get_planner
    from model.lidar_bev import MapBEVPlanner
    from tests.builder import clip_of
    train = [clip_of(pool, "scene-0001"), clip_of(pool, "scene-0004")]
    a = MapBEVPlanner(epochs=1, width=8).fit(pool, train, Oracle(pool), seed=3)
    b = get_planner("map-bev", epochs=1, width=8).fit(pool, train, Oracle(pool), seed=3)
    assert a.config.map_plan and a.net.road_dim == STRIP_DIM
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    clips = [clip_of(pool, "scene-0003")]
    out = a.predict(pool, clips)
    assert out.ego_plan.shape[1:] == (3, 6, 2) and np.isfinite(out.ego_plan).all()
    a.save(str(tmp_path / "m.ckpt"))
    np.testing.assert_array_equal(get_planner("map-bev").load(str(tmp_path / "m.ckpt")).predict(pool, clips).ego_plan,
                                  out.ego_plan)
    # the option travels in the checkpoint: lidar-bev (off by default) trained with it loads with it
    c = get_planner("lidar-bev", epochs=1, width=8, map_plan=True).fit(pool, train, Oracle(pool), seed=3)
    c.save(str(tmp_path / "c.ckpt"))
    back = get_planner("lidar-bev").load(str(tmp_path / "c.ckpt"))
    assert back.config.map_plan and back.net.road_dim == STRIP_DIM
    np.testing.assert_array_equal(back.predict(pool, clips).ego_plan, c.predict(pool, clips).ego_plan)
