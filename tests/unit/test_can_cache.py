"""The CAN bus readings' cache (curation.pool.nuscenes._cached_can_pose_at): a second load reads the
cache and gives the same frames; an edited pose file, a damaged entry or an unwritable cache never
give a stale or wrong frame."""

import json
import os
import shutil

import numpy as np
import pytest

import curation.pool.nuscenes as nu
from curation.errors import PoolError
from curation.pool import load_pool
from curation.pool.nuscenes import can_cache_dir
from tests.builder import npy_header

KINEMATICS = ["speed", "accel", "yaw_rate"]


def _entries(root):
    d = can_cache_dir(root)
    return sorted(os.listdir(d)) if os.path.isdir(d) else []


def test_second_load_reads_the_cache_and_gives_the_same_frames(copy, monkeypatch):
    root, version = copy
    first = load_pool(root, version, progress=False)
    names = _entries(root)
    assert len(names) == len(os.listdir(os.path.join(root, "can_bus"))) > 0
    # the JSON is not parsed again: a parse of any pose file would fail now
    monkeypatch.setattr(nu, "_can_pose_at", lambda *a: pytest.fail("parsed a cached pose file"))
    again = load_pool(root, version, progress=False)
    for c in KINEMATICS:
        assert first.frames[c].to_numpy().tobytes() == again.frames[c].to_numpy().tobytes()
    assert _entries(root) == names


def _padded(msgs, length):
    text = json.dumps(msgs)
    assert len(text) <= length
    return text + " " * (length - len(text))  # JSON allows trailing whitespace


def test_an_edited_pose_file_is_read_again_even_with_its_size_and_mtime(copy):
    """The key is the file's bytes: a same-size edit with the old mtime put back (rsync -a, cp -p,
    an archive's extraction) is parsed again, never served from the cache."""
    root, version = copy
    p = os.path.join(root, "can_bus", "scene-0001_pose.json")
    msgs = json.load(open(p))
    edited = json.loads(json.dumps(msgs))
    for m in edited:
        m["vel"][0] += 1.25
    length = max(len(json.dumps(msgs)), len(json.dumps(edited)))
    open(p, "w").write(_padded(msgs, length))
    before = load_pool(root, version, progress=False)
    st = os.stat(p)
    open(p, "w").write(_padded(edited, length))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert (os.stat(p).st_size, os.stat(p).st_mtime_ns) == (st.st_size, st.st_mtime_ns)
    after = load_pool(root, version, progress=False)
    clip = before.frames.clip_id.iloc[0]
    rows = (before.frames.clip_id == clip).to_numpy()
    assert before.clips.loc[clip, "scene_name"] == "scene-0001"
    np.testing.assert_allclose(after.frames.speed[rows], before.frames.speed[rows] + 1.25, atol=1e-12)
    assert after.frames.speed[~rows].equals(before.frames.speed[~rows])


def test_other_key_frames_get_their_own_entry(copy, tmp_path):
    root, _ = copy
    p = os.path.join(root, "can_bus", "scene-0001_pose.json")
    utime = np.array([m["utime"] for m in json.load(open(p))], dtype=np.int64)
    cache = str(tmp_path / "cache")
    for ts in (utime[::7], utime[3::5] + 20_000, utime[::7]):
        got = nu._cached_can_pose_at(p, ts, cache)
        want = nu._can_pose_at(p, ts)
        for g, w in zip(got, want, strict=True):
            assert g.tobytes() == w.tobytes()
    assert len(os.listdir(cache)) == 2


def test_damaged_or_planted_entries_are_never_served(copy):
    """Whatever sits at an entry's name, the frames are the parsed ones and the entry is rewritten:
    empty, not .npy, a shape whose element count overflows, a header claiming 2.4 GB in a few bytes,
    an object array (a pickle), the wrong shape, and arrays of the right shape holding NaN or values
    beyond MAX_CAN_VALUE (which the parser refuses)."""
    root, version = copy
    ref = load_pool(root, version, progress=False).frames[KINEMATICS]
    d = can_cache_dir(root)
    names = _entries(root)
    n = len(np.load(os.path.join(d, names[0])).T)
    planted = [b"", b"not an npy file", npy_header((3, 2**70)), npy_header((3, 10**8)) + b"\0" * 64,
               npy_header((3, n), "|O") + b"\0" * 64]
    arrays = [np.zeros((2, 3)), np.full((3, n), np.nan), np.full((3, n), 1e308), np.full((3, n), 2e3)]
    for i in range(0, len(planted) + len(arrays), len(names)):  # as many at a time as there are entries
        for name, junk in zip(names, (planted + arrays)[i:i + len(names)], strict=False):
            if isinstance(junk, bytes):
                open(os.path.join(d, name), "wb").write(junk)
            else:
                np.save(os.path.join(d, name), junk)
        got = load_pool(root, version, progress=False).frames[KINEMATICS]
        assert got.equals(ref)
        assert all(np.load(os.path.join(d, x)).shape[0] == 3 for x in names)  # rewritten
        assert all(np.isfinite(np.load(os.path.join(d, x))).all() for x in names)


def test_a_fifo_pose_file_is_refused_without_waiting(copy, no_hang):
    """resolve_inside refuses it first; the reader itself, given one (a FIFO put there after that
    check), refuses it too instead of waiting for a writer."""
    root, version = copy
    p = os.path.join(root, "can_bus", "scene-0001_pose.json")
    os.remove(p)
    os.mkfifo(p)
    with pytest.raises(PoolError, match=r"'can_bus/scene-0001_pose\.json' is not a regular file") as e:
        load_pool(root, version, progress=False)
    with pytest.raises(PoolError, match=r"scene-0001_pose\.json: is a FIFO, device or socket, not a JSON CAN"):
        nu._read_can_file(p)
    assert "\n" not in str(e.value)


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
