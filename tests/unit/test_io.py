"""curation.io: atomic writes that never follow a planted symlink, never leave a temporary file,
keep the previous file on any error; strict JSON."""

import json
import math
import os
import time

import numpy as np
import pytest

from curation.io import (
    TMP_TAG,
    WriteError,
    atomic_dir,
    atomic_file,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_many,
    dumps,
    first_nonfinite,
    json_safe,
)
from curation.outputs import OutputsError, load_outputs


def _tmps(d):
    return [n for n in os.listdir(d) if TMP_TAG in n]


def test_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write_bytes(str(p), b"one")
    atomic_write_bytes(str(p), b"two")
    assert p.read_bytes() == b"two" and _tmps(tmp_path) == []


def test_symlink_at_target_is_replaced_not_followed(tmp_path):
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    (tmp_path / "out").symlink_to(victim)
    atomic_write_bytes(str(tmp_path / "out"), b"new")
    assert victim.read_bytes() == b"precious"
    assert not (tmp_path / "out").is_symlink() and (tmp_path / "out").read_bytes() == b"new"


def test_temp_names_are_unpredictable_and_exclusive(tmp_path, monkeypatch):
    """The old predictable name (<out>.tmp-<pid>) planted as a symlink is never touched, and two
    writes use different temporary names."""
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    out = tmp_path / "out.json"
    for name in (f"{out}.tmp-{os.getpid()}", f"{tmp_path}/.out.json.tmp-{os.getpid()}"):
        os.symlink(victim, name)
    seen = []
    import tempfile
    real = tempfile.mkstemp

    def spy(*a, **kw):
        fd, name = real(*a, **kw)
        seen.append(name)
        return fd, name
    monkeypatch.setattr(tempfile, "mkstemp", spy)
    atomic_write_bytes(str(out), b"1")
    atomic_write_bytes(str(out), b"2")
    assert victim.read_bytes() == b"precious" and out.read_bytes() == b"2"
    assert len(set(seen)) == 2 and all(os.path.dirname(n) == str(tmp_path) for n in seen)


def test_error_while_writing_keeps_previous_and_removes_temp(tmp_path):
    p = tmp_path / "a.npz"
    p.write_bytes(b"previous")
    with pytest.raises(RuntimeError):
        with atomic_file(str(p)) as f:
            f.write(b"half")
            raise RuntimeError("killed serialiser")
    assert p.read_bytes() == b"previous" and _tmps(tmp_path) == []


def test_disk_full_is_one_write_error(tmp_path):
    p = tmp_path / "a.bin"
    p.write_bytes(b"previous")
    with pytest.raises(WriteError, match="cannot write"):
        with atomic_file(str(p)) as f:
            f.write(b"x")
            raise OSError(28, "No space left on device")
    assert p.read_bytes() == b"previous" and _tmps(tmp_path) == []


def test_atomic_path_renames_what_a_path_writer_wrote_and_nothing_else(tmp_path):
    p = tmp_path / "ck.pt"
    p.write_bytes(b"previous")
    with atomic_path(str(p)) as tmp:  # a writer that takes a path (a planner's save) and replaces the file
        assert os.path.dirname(tmp) == str(tmp_path) and TMP_TAG in tmp
        with open(tmp + ".own", "wb") as f:
            f.write(b"new")
        os.replace(tmp + ".own", tmp)
    assert p.read_bytes() == b"new" and _tmps(tmp_path) == []
    for fail, kind, match in ((OSError(28, "No space left on device"), WriteError, "ck.pt: cannot write"),
                              (RuntimeError("a bug in save"), RuntimeError, "a bug in save"),
                              (None, WriteError, "ck.pt: the writer left nothing to rename into place")):
        with pytest.raises(kind, match=match):
            with atomic_path(str(p)) as tmp:
                if fail is not None:
                    with open(tmp, "wb") as f:
                        f.write(b"ha")
                    raise fail
        assert p.read_bytes() == b"new" and sorted(os.listdir(tmp_path)) == ["ck.pt"]


def test_directory_target_is_refused_before_writing(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(WriteError, match="is a directory"):
        atomic_write_bytes(str(tmp_path / "d"), b"x")
    with pytest.raises(WriteError, match="is a directory"):   # a manifest and its twin: nothing written
        atomic_write_many([(str(tmp_path / "d.csv"), b"csv"), (str(tmp_path / "d"), b"json")])
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_orphan_of_a_killed_writer_is_swept(tmp_path):
    p = tmp_path / "a.bin"
    orphan = tmp_path / f".a.bin{TMP_TAG}dead1234"
    orphan.write_bytes(b"half")
    old = time.time() - 60
    os.utime(orphan, (old, old))
    fresh = tmp_path / f".a.bin{TMP_TAG}live5678"    # too young: maybe a live writer's
    fresh.write_bytes(b"x")
    atomic_write_bytes(str(p), b"ok")
    assert not orphan.exists() and fresh.exists() and p.read_bytes() == b"ok"


def test_the_folder_of_a_killed_atomic_dir_is_swept_a_live_ones_is_not(tmp_path):
    """A process killed (SIGKILL) inside atomic_dir leaves its temporary folder; the next atomic_dir of
    the same path removes it once it is older than ORPHAN_MIN_AGE_S. A live writer's (it holds the
    folder's lock) and a folder of another name are left alone."""
    import signal
    import subprocess
    import sys

    target = tmp_path / "export"
    code = ("import os, sys, time; from curation.io import atomic_dir\n"
            f"with atomic_dir({str(target)!r}) as t:\n"
            "    open(os.path.join(t, 'part'), 'w').write('half'); print(t, flush=True); time.sleep(600)")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    killed, live = (p.stdout.readline().strip() for p in procs)
    procs[0].send_signal(signal.SIGKILL)
    procs[0].wait()
    mine = tmp_path / f"export{TMP_TAG}keep-me-please"  # not a mkdtemp name: someone's own folder
    mine.mkdir()
    old = time.time() - 60
    for d in (killed, live, mine):
        os.utime(d, (old, old))
    try:
        with atomic_dir(str(target)) as tmp:
            (open(os.path.join(tmp, "done"), "w")).close()
        assert not os.path.exists(killed) and os.path.isdir(live) and mine.is_dir()
        assert os.listdir(target) == ["done"]
    finally:
        procs[1].kill()
        procs[1].wait()


def test_atomic_dir_replaces_a_folder(tmp_path):
    d = tmp_path / "round-000"
    d.mkdir()
    (d / "old").write_text("x")
    with atomic_dir(str(d)) as tmp:
        assert TMP_TAG in os.path.basename(tmp)
        with open(os.path.join(tmp, "state.json"), "w") as f:
            f.write("{}")
    assert sorted(os.listdir(d)) == ["state.json"] and _tmps(tmp_path) == []
    with pytest.raises(ValueError):
        with atomic_dir(str(d)):
            raise ValueError("boom")
    assert sorted(os.listdir(d)) == ["state.json"] and _tmps(tmp_path) == []


def test_atomic_dir_keep_lets_the_first_publisher_of_a_key_win(tmp_path):
    """Two benchmark workers that train the same round publish the same content-addressed cache key;
    the second one to finish keeps the first's folder instead of failing with 'Directory not empty'
    (the CI failure of stop 19)."""
    d = tmp_path / "d66b33e734b4fe4df565"
    with atomic_dir(str(d), exists="keep") as tmp:
        (tmp_path / "other").mkdir()                       # the other worker finishes first ...
        (tmp_path / "other" / "metrics.json").write_text("first")
        os.replace(tmp_path / "other", d)
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            f.write("second")
    assert (d / "metrics.json").read_text() == "first" and _tmps(tmp_path) == []
    with atomic_dir(str(d), exists="replace") as tmp:    # the default still replaces
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            f.write("third")
    assert (d / "metrics.json").read_text() == "third" and _tmps(tmp_path) == []
    with pytest.raises(ValueError, match="exists"):
        with atomic_dir(str(d), exists="merge"):
            pass


def test_json_never_carries_nan(tmp_path):
    obj = {"a": [1.0, {"b": math.nan}], "c": 2}
    assert first_nonfinite(obj) == "a[1].b"
    with pytest.raises(WriteError, match="a\\[1\\].b"):
        atomic_write_json(str(tmp_path / "x.json"), obj)
    assert not (tmp_path / "x.json").exists() and _tmps(tmp_path) == []
    assert json.loads(dumps({"x": math.inf, "y": [math.nan, 1.5]})) == {"x": None, "y": [None, 1.5]}
    assert json_safe((1.0, -math.inf)) == [1.0, None]


# ------------------------------------------------------------------ bounded outputs
def _valid(n=3):
    return {"schema": np.array("activead.outputs/v1"), "sample_token": np.array([f"t{i}" for i in range(n)]),
            "ego_plan": np.zeros((n, 3, 6, 2), np.float32), "agent_offsets": np.zeros(n + 1, np.int64),
            "agent_xy": np.zeros((0, 2), np.float32), "agent_score": np.zeros(0, np.float32),
            "agent_class": np.zeros(0, np.int8), "agent_traj": np.zeros((0, 6, 6, 2), np.float32),
            "agent_mode_prob": np.zeros((0, 6), np.float32)}


def test_outputs_bounds(tmp_path, monkeypatch):
    p = str(tmp_path / "o.npz")
    np.savez(p, **_valid())
    assert load_outputs(p).n_frames == 3
    monkeypatch.setenv("ACTIVEAD_MAX_OUTPUTS_BYTES", "100")
    with pytest.raises(OutputsError, match="over the cap of 100 bytes"):
        load_outputs(p)
    monkeypatch.delenv("ACTIVEAD_MAX_OUTPUTS_BYTES")
    np.save(str(tmp_path / "o.npy"), np.zeros(3))
    with pytest.raises(OutputsError, match="single .npy array"):
        load_outputs(str(tmp_path / "o.npy"))
    bad = _valid()
    bad["ego_plan"] = bad["ego_plan"].astype(object)
    np.savez(p, **bad)
    with pytest.raises(OutputsError, match="not a plain numeric"):
        load_outputs(p)


def test_outputs_agent_velocity_is_optional_checked_and_kept(tmp_path):
    """agent_velocity (A, 2) m/s: absent as before; present, it survives save/load, take and concat;
    a wrong shape, a NaN or a str member is one OutputsError naming the key."""
    from curation.outputs import PlannerOutputs, save_outputs
    v = _valid(2)
    v.update(agent_offsets=np.array([0, 2, 3], np.int64), agent_xy=np.zeros((3, 2), np.float32),
             agent_score=np.full(3, 0.5, np.float32), agent_class=np.zeros(3, np.int8),
             agent_traj=np.zeros((3, 6, 6, 2), np.float32), agent_mode_prob=np.full((3, 6), 1 / 6, np.float32))
    p = str(tmp_path / "o.npz")
    np.savez(p, **v)
    assert load_outputs(p).agent_velocity is None
    vel = np.array([[1.0, 0.0], [2.0, -1.0], [0.5, 0.5]], np.float32)
    o = PlannerOutputs(**{k: x for k, x in v.items() if k != "schema"}, agent_velocity=vel)
    save_outputs(p, o)
    back = load_outputs(p)
    np.testing.assert_array_equal(back.agent_velocity, vel)
    np.testing.assert_array_equal(back.take(np.array([1])).agent_velocity, vel[2:])
    both = PlannerOutputs.concat([back.take(np.array([1])), back.take(np.array([0]))])
    np.testing.assert_array_equal(both.agent_velocity, vel[[2, 0, 1]])
    plain = PlannerOutputs(**{k: x for k, x in v.items() if k != "schema"})
    assert PlannerOutputs.concat([plain, back]).agent_velocity is None  # kept only where every part has it
    for bad, needle in ((vel[:2], r"key 'agent_velocity': shape \(2, 2\), expected \(3, 2\)"),
                        (np.array([[1.0, np.nan], [0, 0], [0, 0]]), "key 'agent_velocity': non-finite value at index 0"),
                        (np.array([["a", "b"]] * 3), "key 'agent_velocity' has dtype <U1")):
        np.savez(p, **v, agent_velocity=bad)
        with pytest.raises(OutputsError, match=needle):
            load_outputs(p)
    np.savez(p, **v, embedding=np.array([["x"]] * 2))  # a str embedding: refused, not a ValueError
    with pytest.raises(OutputsError, match="key 'embedding' has dtype"):
        load_outputs(p)


@pytest.mark.parametrize("key", ["ego_plan", "agent_xy", "agent_traj"])
def test_outputs_positions_beyond_ten_km_are_refused(tmp_path, key):
    """A finite but absurd position (3e38 m would overflow the criteria's float32 squares) is one
    OutputsError naming the key, the value and the index; 10 km itself is accepted."""
    v = _valid(2)
    v.update(agent_offsets=np.array([0, 2, 3], np.int64), agent_xy=np.zeros((3, 2), np.float32),
             agent_score=np.full(3, 0.5, np.float32), agent_class=np.zeros(3, np.int8),
             agent_traj=np.zeros((3, 6, 6, 2), np.float32), agent_mode_prob=np.full((3, 6), 1 / 6, np.float32))
    p = str(tmp_path / "o.npz")
    v[key] = v[key].copy()
    v[key].reshape(len(v[key]), -1)[1, 0] = 1e4
    np.savez(p, **v)
    load_outputs(p)
    v[key].reshape(len(v[key]), -1)[1, 0] = -3e38
    np.savez(p, **v)
    with pytest.raises(OutputsError, match=rf"key '{key}': 3e\+38 m at index 1, beyond the 10000 m"):
        load_outputs(p)


def test_an_empty_path_is_refused_and_the_current_folder_kept(tmp_path, monkeypatch):
    """``atomic_dir('')`` used to publish over (and first remove) the current folder."""
    (tmp_path / "keep").write_text("x")
    monkeypatch.chdir(tmp_path)
    for write in (lambda: atomic_write_bytes("", b"x"), lambda: atomic_dir("").__enter__(),
                  lambda: atomic_dir(" ").__enter__()):
        with pytest.raises(WriteError, match="an empty path"):
            write()
    assert sorted(os.listdir(tmp_path)) == ["keep"]


def test_atomic_dir_never_replaces_the_folder_it_runs_in(tmp_path, monkeypatch):
    (tmp_path / "run" / "sub").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "run" / "sub")
    for target in (tmp_path / "run", tmp_path / "run" / "sub", "."):
        with pytest.raises(WriteError, match="is the current folder or holds it"):
            with atomic_dir(str(target)):
                pass
    assert os.path.isdir(tmp_path / "run" / "sub")


def test_a_fifo_or_device_at_the_target_is_refused_not_replaced(tmp_path):
    """(A FIFO stands for /dev/null, which the rename replaced when run as root: not tried here.)"""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(WriteError, match="exists and is not a regular file"):
        atomic_write_bytes(str(fifo), b"x")
    with pytest.raises(WriteError, match="exists and is not a regular file"):
        with atomic_path(str(fifo)):
            pass
    assert os.path.exists(fifo) and not os.path.isfile(fifo)


def test_outputs_negative_mode_probability_is_named_as_such(tmp_path):
    """A row [-0.5, 1.5, 0, ...] sums to 1: the message names the negative entry, not the sum."""
    v = _valid(1)
    prob = np.zeros((1, 6), np.float32)
    prob[0, :2] = (-0.5, 1.5)
    v.update(agent_offsets=np.array([0, 1], np.int64), agent_xy=np.zeros((1, 2), np.float32),
             agent_score=np.full(1, 0.5, np.float32), agent_class=np.zeros(1, np.int8),
             agent_traj=np.zeros((1, 6, 6, 2), np.float32), agent_mode_prob=prob)
    p = str(tmp_path / "o.npz")
    np.savez(p, **v)
    with pytest.raises(OutputsError, match=r"key 'agent_mode_prob': row 0 mode 0 is -0\.5, a probability below 0$"):
        load_outputs(p)


def test_a_fifo_to_read_is_refused_before_it_is_opened(tmp_path):
    """Opening a FIFO blocks until a writer comes (score --outputs FIFO hung forever)."""
    from curation.io import input_file
    from curation.manifest import ManifestError, read_manifest

    fifo = tmp_path / "o.npz"
    os.mkfifo(fifo)
    with pytest.raises(OutputsError, match=r"o\.npz: is a FIFO, device or socket, not a planner outputs file"):
        load_outputs(str(fifo))
    with pytest.raises(ManifestError, match=r"o\.npz: is a FIFO, device or socket, not a manifest file$"):
        read_manifest(str(fifo))
    with pytest.raises(OutputsError, match=r"nope: planner outputs file \(activead\.outputs/v1 \.npz\) not found$"):
        load_outputs(str(tmp_path / "nope"))
    with pytest.raises(WriteError, match=r"/dev/null: is a FIFO, device or socket, not a x$"):
        input_file("/dev/null", WriteError, "x")
