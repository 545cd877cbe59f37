"""The CAN bus readings' cache (curation.pool.nuscenes._cached_can_pose_at): a second load reads the
cache and gives the same frames; an edited pose file, a damaged entry or an unwritable cache never
give a stale or wrong frame."""

import json
import os
import shutil

import numpy as np
import pytest

from curation.pool import load_pool
from curation.pool.nuscenes import can_cache_dir

KINEMATICS = ["speed", "accel", "yaw_rate"]


def _entries(root):
    d = can_cache_dir(root)
    return sorted(os.listdir(d)) if os.path.isdir(d) else []


def test_second_load_reads_the_cache_and_gives_the_same_frames(copy, monkeypatch):
    root, version = copy
    first = load_pool(root, version, progress=False)
    names = _entries(root)
    assert len(names) == len(os.listdir(os.path.join(root, "can_bus"))) > 0
    # the JSON is not read again: a parse of any pose file would fail now
    import curation.pool.nuscenes as nu
    monkeypatch.setattr(nu, "_can_pose_at", lambda *a: pytest.fail("parsed a cached pose file"))
    again = load_pool(root, version, progress=False)
    for c in KINEMATICS:
        assert first.frames[c].to_numpy().tobytes() == again.frames[c].to_numpy().tobytes()
    assert _entries(root) == names


def test_an_edited_pose_file_is_read_again(copy):
    root, version = copy
    before = load_pool(root, version, progress=False)
    p = os.path.join(root, "can_bus", "scene-0001_pose.json")
    msgs = json.load(open(p))
    for m in msgs:
        m["vel"][0] += 1.25
    json.dump(msgs, open(p, "w"))
    after = load_pool(root, version, progress=False)
    clip = before.frames.clip_id.iloc[0]
    rows = (before.frames.clip_id == clip).to_numpy()
    assert before.clips.loc[clip, "scene_name"] == "scene-0001"
    np.testing.assert_allclose(after.frames.speed[rows], before.frames.speed[rows] + 1.25, atol=1e-12)
    assert after.frames.speed[~rows].equals(before.frames.speed[~rows])


def test_damaged_entries_are_ignored_and_rewritten(copy):
    root, version = copy
    ref = load_pool(root, version, progress=False).frames[KINEMATICS]
    d = can_cache_dir(root)
    names = _entries(root)
    garbage = [b"", b"not an npy file", b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f8', 'fortran_order': False, "
               b"'shape': (1000000000000,), }" + b" " * 60 + b"\n"]
    for name, junk in zip(names, garbage * len(names), strict=False):
        with open(os.path.join(d, name), "wb") as f:
            f.write(junk)
    wrong = np.zeros((2, 3))
    np.save(os.path.join(d, names[-1]), wrong)  # an array of another shape (the name ends in .npy)
    got = load_pool(root, version, progress=False).frames[KINEMATICS]
    assert got.equals(ref)
    assert all(np.load(os.path.join(d, n)).shape[0] == 3 for n in names)  # rewritten


def test_a_fifo_entry_and_an_unwritable_cache_still_load(copy):
    root, version = copy
    ref = load_pool(root, version, progress=False).frames[KINEMATICS]
    d = can_cache_dir(root)
    names = _entries(root)
    os.remove(os.path.join(d, names[0]))
    os.mkfifo(os.path.join(d, names[0]))     # would block a read
    assert load_pool(root, version, progress=False).frames[KINEMATICS].equals(ref)
    shutil.rmtree(d)
    open(d, "w").close()                     # the cache folder cannot be made
    assert load_pool(root, version, progress=False).frames[KINEMATICS].equals(ref)
