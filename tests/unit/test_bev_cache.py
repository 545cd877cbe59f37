"""The BEV cache re-reads a clip whose sweep files or ego poses changed, and reads only files inside the dataroot."""

import json
import os

import numpy as np
import pytest

from curation.errors import PoolError
from curation.pool import load_nuscenes
from model.bev import BEVConfig, load_bev
from tests.builder import VERSION, build_dataset, clip_of, npy_header


@pytest.fixture
def own_pool(tmp_path):
    root = str(tmp_path / "ds")
    build_dataset(root)
    return load_nuscenes(root, VERSION)


def test_changed_sweep_is_reread(own_pool):
    cfg = BEVConfig()
    clip = clip_of(own_pool, "scene-0005")
    first = load_bev(own_pool, [clip], cfg, progress=False)
    rel = own_pool.frames["lidar_path"].to_numpy()[own_pool.frame_rows([clip])][0]
    path = os.path.join(own_pool.source.dataroot, rel)
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    pts[:, :3] = [0.0, 8.0, 0.5]                # every return 8 m ahead of the LiDAR (lidar y forward)
    pts.tofile(path)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    second = load_bev(own_pool, [clip], cfg, progress=False)
    assert not np.array_equal(first[0], second[0])   # the stale cache entry was not served
    assert np.array_equal(first[3:], second[3:])     # frames 1 and 2 stack frame 0's sweep as history
    assert np.array_equal(second, load_bev(own_pool, [clip], cfg, progress=False))   # and is cached again


def test_changed_ego_pose_is_reread(own_pool):
    cfg = BEVConfig()
    clip = clip_of(own_pool, "scene-0005")
    first = load_bev(own_pool, [clip], cfg, progress=False)
    root = own_pool.source.dataroot
    token = own_pool.frames["sample_token"].to_numpy()[own_pool.frame_rows([clip])][0]
    with open(os.path.join(root, VERSION, "sample_data.json")) as f:
        pose_token = next(r["ego_pose_token"] for r in json.load(f)
                          if r["sample_token"] == token and r["is_key_frame"] and "LIDAR_TOP" in r["filename"])
    path = os.path.join(root, VERSION, "ego_pose.json")
    with open(path) as f:
        poses = json.load(f)
    next(r for r in poses if r["token"] == pose_token)["translation"][0] += 3.0   # frame 0 moved 3 m east
    with open(path, "w") as f:
        json.dump(poses, f)
    second = load_bev(load_nuscenes(root, VERSION), [clip], cfg, progress=False)
    assert np.array_equal(first[0], second[0])       # frame 0's own sweep is drawn in its own ego frame
    assert not np.array_equal(first[1], second[1])   # frame 1's history plane shows frame 0's sweep moved
    assert np.array_equal(first[3:], second[3:])     # frames 3.. never see frame 0


def test_sweep_outside_the_dataroot_is_refused(own_pool, tmp_path):
    clip = clip_of(own_pool, "scene-0005")
    rel = own_pool.frames["lidar_path"].to_numpy()[own_pool.frame_rows([clip])][0]
    path = os.path.join(own_pool.source.dataroot, rel)
    outside = tmp_path / "outside.pcd.bin"
    outside.write_bytes(open(path, "rb").read())
    os.remove(path)
    os.symlink(outside, path)
    with pytest.raises(PoolError, match="resolves outside the dataroot"):
        load_bev(own_pool, [clip], BEVConfig(), progress=False)


def test_a_planted_cache_entry_is_rebuilt_not_served(own_pool):
    """Whatever sits at a clip's cache entry (a shape whose size overflows, an array of another
    shape or dtype, garbage), load_bev rebuilds the raster: the same bytes as a fresh build."""
    from model.bev import cache_dir

    cfg = BEVConfig()
    clip = clip_of(own_pool, "scene-0005")
    ref = load_bev(own_pool, [clip], cfg, progress=False)
    entries = [f for f in os.listdir(cache_dir(own_pool, cfg)) if f.endswith(".npy")]
    assert len(entries) == 1
    f = os.path.join(cache_dir(own_pool, cfg), entries[0])
    for planted in (npy_header((3, 2**70), "|u1") + b"\0" * 64, b"garbage"):
        open(f, "wb").write(planted)
        assert np.array_equal(load_bev(own_pool, [clip], cfg, progress=False), ref)
    for arr in (ref[:, :-1].copy(), ref.astype(np.float32)):
        np.save(f, arr)
        assert np.array_equal(load_bev(own_pool, [clip], cfg, progress=False), ref)
    np.save(f, np.zeros_like(ref))
    open(f, "ab").write(b"\0")  # the right header, one byte more than it claims: not what load_bev wrote
    assert np.array_equal(load_bev(own_pool, [clip], cfg, progress=False), ref)
    assert np.array_equal(np.load(f), ref)  # rewritten


def test_a_fifo_at_a_cache_entry_is_refused_without_waiting(own_pool, no_hang):
    """np.load would block on a FIFO at the entry forever; the read refuses it and the write then
    names it in one line (the rename would replace it)."""
    from curation.io import WriteError
    from model.bev import cache_dir

    cfg = BEVConfig()
    clip = clip_of(own_pool, "scene-0005")
    load_bev(own_pool, [clip], cfg, progress=False)
    f = os.path.join(cache_dir(own_pool, cfg), next(x for x in os.listdir(cache_dir(own_pool, cfg)) if x.endswith(".npy")))
    os.remove(f)
    os.mkfifo(f)
    with pytest.raises(WriteError, match=r"exists and is not a regular file"):
        load_bev(own_pool, [clip], cfg, progress=False)
