"""Hostile input through the real CLI: every case must exit non-zero with exactly one line on stderr
(no traceback), write nothing outside its output path, leave no ``.tmp-*`` behind and keep the
previous output file intact.

Each case corrupts a copy of a fixture pool from tests/builder.py (or writes a hostile pickle or
outputs file) and runs ``activead`` in a child process, so that a crash (exit 139) fails too. The
cases run concurrently in one module fixture; ``$ACTIVEAD_HOME/cache`` (the BEV and CAN bus
caches of valid clips) is the one place a failing command may still write.
"""

from __future__ import annotations

import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pytest

from tests.builder import VERSION, build_dataset

pytestmark = pytest.mark.integration

PREVIOUS = b"previous output\n"
CLI = os.path.join(os.path.dirname(sys.executable), "activead")
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclass
class Case:
    name: str
    argv: list            # "{ds}", "{out}", "{case}" are substituted
    expect: str | tuple   # a phrase of the one stderr line (a tuple: any one of them)
    setup: object = None  # setup(case_dir, ds) -> None: corrupt the copy, plant files
    lidar: bool = False   # the pool copy needs its LiDAR sweeps (commands that read them)
    out: str | None = "out.bin"   # the output path (pre-filled with PREVIOUS), relative to the case dir
    limits: dict = field(default_factory=dict)


# ------------------------------------------------------------------ corruptions
def _tpath(ds, table):
    return os.path.join(ds, VERSION, f"{table}.json")


def _edit(ds, table, fn, raw=None):
    """Rewrite a table through ``fn(records)``; ``raw`` (old, new) then edits its text."""
    with open(_tpath(ds, table)) as f:
        recs = json.load(f)
    recs = fn(recs) or recs
    text = json.dumps(recs, indent=0)
    if raw:
        assert raw[0] in text
        text = text.replace(raw[0], raw[1], 1)
    with open(_tpath(ds, table), "w") as f:
        f.write(text)


def _key_lidar(recs):
    return [r for r in recs if r["is_key_frame"] and r["filename"].startswith("samples/LIDAR_TOP")]


def _first_sweep(ds):
    with open(_tpath(ds, "sample_data")) as f:
        return os.path.join(ds, _key_lidar(json.load(f))[0]["filename"])


def _set_filename(name):
    def setup(case, ds):
        _edit(ds, "sample_data", lambda r: _key_lidar(r)[0].update(filename=name))
    return setup


def _sweep_symlink_outside(case, ds):
    p = _first_sweep(ds)
    shutil.copy(p, os.path.join(case, "outside.pcd.bin"))
    os.remove(p)
    os.symlink(os.path.join(case, "outside.pcd.bin"), p)


def _sweep_short(case, ds):
    p = _first_sweep(ds)
    with open(p, "r+b") as f:   # 2 bytes short: a whole number of float32 no more
        f.truncate(os.path.getsize(p) - 2)


def _can(ds, scene="scene-0001"):
    return os.path.join(ds, "can_bus", f"{scene}_pose.json")


def _can_symlink_outside(case, ds):
    shutil.move(_can(ds), os.path.join(case, "outside_pose.json"))
    os.symlink(os.path.join(case, "outside_pose.json"), _can(ds))


def _can_directory(case, ds):
    os.remove(_can(ds))
    os.makedirs(_can(ds))


def _can_speed(literal):
    def setup(case, ds):
        with open(_can(ds)) as f:
            msgs = json.load(f)
        msgs[5]["vel"][0] = 123456.5
        text = json.dumps(msgs).replace("123456.5", literal, 1)
        with open(_can(ds), "w") as f:
            f.write(text)
    return setup


def _scene_name(case, ds):
    os.makedirs(os.path.join(case, "escape"), exist_ok=True)
    shutil.copy(_can(ds), os.path.join(ds, "can_bus", "x_pose.json"))
    _edit(ds, "scene", lambda r: r[0].update(name="../../escape/scene-0001"))


def _ego_pose(literal, field_="translation"):
    def setup(case, ds):
        with open(_tpath(ds, "sample_data")) as f:
            ego = _key_lidar(json.load(f))[3]["ego_pose_token"]

        def fn(recs):
            rec = next(r for r in recs if r["token"] == ego)
            rec[field_][0] = 123456.5
        _edit(ds, "ego_pose", fn, raw=("123456.5", literal))
    return setup


def _ego_zero_rotation(case, ds):
    with open(_tpath(ds, "sample_data")) as f:
        ego = _key_lidar(json.load(f))[3]["ego_pose_token"]
    _edit(ds, "ego_pose", lambda recs: next(r for r in recs if r["token"] == ego).update(rotation=[0.0, 0.0, 0.0, 0.0]))


def _zero_calibration(case, ds):
    with open(_tpath(ds, "sensor")) as f:
        lidar = next(s["token"] for s in json.load(f) if s["channel"] == "LIDAR_TOP")
    _edit(ds, "calibrated_sensor",
          lambda recs: next(r for r in recs if r["sensor_token"] == lidar).update(rotation=[0.0, 0.0, 0.0, 0.0]))


def _duplicate(table, pick=lambda recs, ds: recs[0]):
    def setup(case, ds):
        _edit(ds, table, lambda recs: recs.append(dict(pick(recs, ds))))
    return setup


def _used_ego_pose(recs, ds):
    with open(_tpath(ds, "sample_data")) as f:
        ego = _key_lidar(json.load(f))[0]["ego_pose_token"]
    return next(r for r in recs if r["token"] == ego)


def _empty_samples(case, ds):
    with open(_tpath(ds, "sample"), "w") as f:
        f.write("[]")


def _deep(path_of):
    def setup(case, ds):
        with open(path_of(ds), "w") as f:
            f.write("[" * 100_000 + "]" * 100_000)
    return setup


def _killed_build(case, ds):
    with open(os.path.join(ds, ".activead-build"), "w") as f:
        f.write("activead pool build-sim v1.0-test: complete once .complete exists\n")


def _scene_token(case, ds):
    with open(_tpath(ds, "scene")) as f:
        tok = json.load(f)[0]["token"]
    bad = "../../../../etc/x"
    _edit(ds, "scene", lambda recs: recs[0].update(token=bad))

    def retarget(recs):
        for r in recs:
            if r["scene_token"] == tok:
                r["scene_token"] = bad
    _edit(ds, "sample", retarget)


# ------------------------------------------------------------------ hostile outputs files
def _outputs_arrays(ds, F=None):
    """The arrays of a valid outputs file (no agents) for the pool's first ``F`` key frames."""
    with open(_tpath(ds, "sample")) as f:
        toks = [s["token"] for s in json.load(f)][:F]
    n = len(toks)
    return {"schema": np.array("activead.outputs/v1"), "sample_token": np.array(toks),
            "ego_plan": np.zeros((n, 3, 6, 2), np.float32), "agent_offsets": np.zeros(n + 1, np.int64),
            "agent_xy": np.zeros((0, 2), np.float32), "agent_score": np.zeros(0, np.float32),
            "agent_class": np.zeros(0, np.int8), "agent_traj": np.zeros((0, 6, 6, 2), np.float32),
            "agent_mode_prob": np.zeros((0, 6), np.float32)}


def _outputs_npy(case, ds):
    np.save(os.path.join(case, "o.npy"), np.zeros((4, 3, 6, 2), np.float32))


def _outputs_huge_header(case, ds):
    arrays = _outputs_arrays(ds)
    path = os.path.join(case, "o.npz")
    np.savez(path, **arrays)
    # rewrite ego_plan's header to claim 2^40 frames (8 TiB of float32) over the same few bytes
    hdr = {"descr": "<f4", "fortran_order": False, "shape": (1 << 40, 3, 6, 2)}
    body = np.lib.format.magic(1, 0) + _npy_header(hdr)
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["ego_plan.npy"] = body + members["ego_plan.npy"][128:]
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)


def _npy_header(d):
    s = repr(d).encode("latin1")
    pad = 64 - (10 + len(s) + 1) % 64
    s = s + b" " * pad + b"\n"
    return len(s).to_bytes(2, "little") + s


def _outputs_bomb(case, ds):
    arrays = _outputs_arrays(ds)
    arrays["embedding"] = np.zeros((len(arrays["sample_token"]), 60_000), np.float32)   # 50 MB of zeros
    np.savez_compressed(os.path.join(case, "o.npz"), **arrays)


def _outputs_object(case, ds):
    arrays = _outputs_arrays(ds)
    arrays["sample_token"] = arrays["sample_token"].astype(object)      # a pickled member
    np.savez(os.path.join(case, "o.npz"), **arrays)


def _outputs_dir(case, ds):
    os.makedirs(os.path.join(case, "o.npz"))


# ------------------------------------------------------------------ hostile pickles
class _Reduce:
    def __init__(self, *rv):
        self.rv = rv

    def __reduce__(self):
        return self.rv


def _flag_reset_array():
    """numpy's dtype __setstate__ with the object/refcount flags set on int64: raw bytes read as pointers."""
    dt = _Reduce(np.dtype, ("i8", False, True), (3, "|", None, None, None, -1, -1, 0x3F))
    return _Reduce(np._core.multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, (2,), dt, False, b"\x41" * 16))


class _System:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def _write_pickle(name, obj=None, raw=None):
    def setup(case, ds):
        with open(os.path.join(case, name), "wb") as f:
            f.write(raw if raw is not None else pickle.dumps(obj, protocol=2))
    return setup


def _self_box(case, ds):
    import types
    names = ["mmdet3d", "mmdet3d.core", "mmdet3d.core.bbox", "mmdet3d.core.bbox.structures",
             "mmdet3d.core.bbox.structures.lidar_box3d"]
    cls = type("LiDARInstance3DBoxes", (), {"__module__": names[-1]})
    mods = {n: types.ModuleType(n) for n in names}
    mods[names[-1]].LiDARInstance3DBoxes = cls
    sys.modules.update(mods)
    try:
        b = cls()
        b.tensor = b
        blob = pickle.dumps([{"pts_bbox": {"boxes_3d": b}}], protocol=2)
    finally:
        for n in names:
            sys.modules.pop(n, None)
    _write_pickle("r.pkl", raw=blob)(case, ds)
    _write_pickle("i.pkl", {"infos": []})(case, ds)


def _both(results=None, infos=None):
    def setup(case, ds):
        _write_pickle("r.pkl", results if results is not None else [])(case, ds)
        _write_pickle("i.pkl", infos if infos is not None else {"infos": []})(case, ds)
    return setup


def _manifest_and_infos(infos_obj):
    def setup(case, ds):
        sys.path.insert(0, REPO)
        from curation.manifest import manifest_from_selection, write_manifest
        from curation.pool import load_nuscenes
        from curation.select import random_selection
        pool = load_nuscenes(ds, VERSION).split("train")
        write_manifest(os.path.join(case, "m.json"), manifest_from_selection(pool, random_selection(pool, 2, seed=0)))
        _write_pickle("i.pkl", infos_obj)(case, ds)
    return setup


def _dir_results(case, ds):
    os.makedirs(os.path.join(case, "r.pkl"))
    _write_pickle("i.pkl", {"infos": []})(case, ds)


POOL = ["pool", "info", "--dataroot", "{ds}", "--version", VERSION]
TRAIN = ["train", "--dataroot", "{ds}", "--version", VERSION, "--all", "--epochs", "1", "--out", "{out}"]
EVAL = ["evaluate", "--dataroot", "{ds}", "--version", VERSION, "--split", "train", "--outputs"]
SELECT = ["select", "random", "--dataroot", "{ds}", "--version", VERSION, "--split", "train", "--n", "2", "--out"]
IMPORT = ["import-vad", "--results", "{case}/r.pkl", "--infos", "{case}/i.pkl", "--out", "{out}"]
TO_INFOS = ["manifest", "to-vad-infos", "--manifest", "{case}/m.json", "--infos", "{case}/i.pkl", "--out", "{out}"]

CASES = [
    # reads outside the dataroot
    Case("filename-climbs", POOL, "not a path inside the dataroot", _set_filename("../../../etc/passwd"), out=None),
    Case("filename-absolute", POOL, "not a path inside the dataroot", _set_filename("/etc/passwd"), out=None),
    Case("sweep-symlink-outside", TRAIN, "resolves outside the dataroot", _sweep_symlink_outside, lidar=True),
    Case("can-scene-name-climbs", POOL, "is not a plain name", _scene_name, out=None),
    Case("can-symlink-outside", POOL, "resolves outside the dataroot", _can_symlink_outside, out=None),
    # data that was silently wrong
    Case("sweep-byte-length", TRAIN, "not a multiple of 20", _sweep_short, lidar=True),
    # pyarrow <= 26 parses NaN / Infinity in a streamed table and the pool check names the record;
    # pyarrow 27 refuses them, and the whole-file re-read names the non-standard constant
    Case("ego-pose-nan", POOL, ("non-finite", "ego_pose.json: malformed JSON: non-standard JSON constant NaN"),
         _ego_pose("NaN"), out=None),
    Case("ego-pose-infinity", POOL, ("non-finite", "ego_pose.json: malformed JSON: non-standard JSON constant -Infinity"),
         _ego_pose("-Infinity"), out=None),
    Case("ego-pose-zero-rotation", POOL, "is not a rotation", _ego_zero_rotation, out=None),
    Case("can-speed-nan", POOL, "NaN", _can_speed("NaN"), out=None),
    Case("can-speed-overflow", POOL, "non-finite", _can_speed("1e999"), out=None),
    Case("calibration-zero-quaternion", POOL, "is not a rotation", _zero_calibration, out=None),
    Case("killed-build", POOL, "did not finish", _killed_build, out=None),
    Case("scene-token-path", POOL, "is not a token", _scene_token, out=None),
    # tracebacks and hangs
    Case("duplicate-sample", POOL, "appears 2 times", _duplicate("sample"), out=None),
    Case("duplicate-scene", POOL, "appears 2 times", _duplicate("scene"), out=None),
    Case("duplicate-ego-pose", POOL, "appears 2 times", _duplicate("ego_pose", _used_ego_pose), out=None),
    Case("sample-table-empty", POOL, "no samples", _empty_samples, out=None),
    Case("can-bus-directory", POOL, "is a directory", _can_directory, out=None),
    Case("deep-json-scene", POOL, "nested too deeply", _deep(lambda ds: _tpath(ds, "scene")), out=None),
    Case("deep-json-sample-data", POOL, "sample_data.json", _deep(lambda ds: _tpath(ds, "sample_data")), out=None),
    Case("deep-json-splits", POOL, "nested too deeply", _deep(lambda ds: _tpath(ds, "splits")), out=None),
    # outputs files
    Case("outputs-npy", [*EVAL, "{case}/o.npy"], "single .npy array", _outputs_npy, out=None),
    Case("outputs-header-claims-tib", [*EVAL, "{case}/o.npz"], "over the cap", _outputs_huge_header, out=None),
    Case("outputs-compression-bomb", [*EVAL, "{case}/o.npz"], "compression bomb", _outputs_bomb, out=None),
    Case("outputs-pickled-member", [*EVAL, "{case}/o.npz"], "not a plain numeric", _outputs_object, out=None),
    Case("outputs-directory", [*EVAL, "{case}/o.npz"], "is a directory", _outputs_dir, out=None),
    Case("outputs-fifo", [*EVAL, "{case}/o.npz"], "is a FIFO, device or socket, not a planner outputs file",
         lambda c, ds: os.mkfifo(os.path.join(c, "o.npz")), out=None),  # opening it blocked forever
    # writes
    Case("out-is-directory", [*SELECT, "{case}/outdir"], "is a directory", lambda c, ds: os.makedirs(f"{c}/outdir"),
         out=None),
    Case("disk-full", [*SELECT, "{out}"], "cannot write", out="m.json", limits={resource.RLIMIT_FSIZE: 0}),
    # pickles
    Case("pickle-dtype-flags-results", IMPORT, "flags", _both(results=[_flag_reset_array()]), out="o.npz"),
    Case("pickle-dtype-flags-infos", TO_INFOS, "flags", _manifest_and_infos({"infos": [_flag_reset_array()]}),
         out="o.pkl"),
    Case("pickle-self-referencing-box", IMPORT, "contains itself", _self_box, out="o.npz"),
    Case("pickle-object-array", IMPORT, "dtype", _both(infos={"infos": np.array([{}, 1], dtype=object)}),
         out="o.npz"),
    Case("pickle-os-system", IMPORT, "refused to load", _both(results=[_System()]), out="o.npz"),
    Case("pickle-deep", IMPORT, "deeper than", _write_pickle("r.pkl", raw=b"\x80\x02" + b"]" * 100_000 +
                                                               b"a" * 99_999 + b"."), out="o.npz"),
    Case("pickle-is-directory", IMPORT, "is a directory", _dir_results, out="o.npz"),
]


# ------------------------------------------------------------------ running
def _snapshot(root):
    """path -> (kind, size, mtime_ns) of everything under root (symlinks not followed, folders by name)."""
    out = {}
    for d, dirs, files in os.walk(root):
        for n in dirs + files:
            p = os.path.join(d, n)
            st = os.lstat(p)
            if os.path.isdir(p) and not os.path.islink(p):
                out[p] = ("d", 0, 0)   # a folder's own times change with its entries, which are listed anyway
            else:
                out[p] = ("l" if os.path.islink(p) else "f", st.st_size, st.st_mtime_ns)
    return out


def _prepare(case: Case, base: str, base_lidar: str, work: str) -> dict:
    """The case's folder: a copy of the pool, a home, the previous output, the corruption; and its command."""
    cdir = os.path.join(work, case.name)
    os.makedirs(cdir)
    ds = os.path.join(cdir, "ds")
    shutil.copytree(base_lidar if case.lidar else base, ds, symlinks=True)
    home = os.path.join(cdir, "home")
    os.makedirs(home)
    out = os.path.join(cdir, case.out) if case.out else None
    if out:
        with open(out, "wb") as f:
            f.write(PREVIOUS)
    if case.setup:
        case.setup(cdir, ds)
    argv = [a.replace("{ds}", ds).replace("{out}", out or "").replace("{case}", cdir) for a in case.argv]
    cmd = [CLI, *argv] if os.path.exists(CLI) else [sys.executable, "-c", "from curation.cli import main; main()", *argv]
    return {"case": case, "dir": cdir, "home": home, "out": out, "cmd": cmd, "before": _snapshot(cdir)}


def _execute(prep: dict) -> dict:
    case, cdir, out = prep["case"], prep["dir"], prep["out"]
    env = {**os.environ, "ACTIVEAD_HOME": prep["home"], "ACTIVEAD_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": REPO}

    def limit():
        for k, v in case.limits.items():
            resource.setrlimit(k, (v, v))

    p = subprocess.run(prep["cmd"], capture_output=True, text=True, timeout=900, env=env, cwd=cdir,
                       preexec_fn=limit if case.limits else None)
    before, after = prep["before"], _snapshot(cdir)
    cache = os.path.join(prep["home"], "cache")
    changed = sorted(q for q in set(before) | set(after) if before.get(q) != after.get(q) and q != out
                     and q != cache and not q.startswith(cache + os.sep))
    prev = open(out, "rb").read() if out and os.path.isfile(out) else None
    return {"rc": p.returncode, "stderr": p.stderr, "changed": changed, "previous": prev,
            "tmp": sorted(q for q in after if ".tmp-" in os.path.basename(q))}


@pytest.fixture(scope="module")
def results(tmp_path_factory, request):
    """The selected cases (all, or those ``-k`` keeps) prepared in turn, then run concurrently."""
    chosen = {getattr(i, "callspec", None) and i.callspec.id for i in request.session.items}
    cases = [c for c in CASES if c.name in chosen]
    work = str(tmp_path_factory.mktemp("hostile"))
    base, base_lidar = os.path.join(work, "_base"), os.path.join(work, "_base_lidar")
    build_dataset(base, lidar=False)
    if any(c.lidar for c in cases):
        build_dataset(base_lidar, lidar=True)
    preps = [_prepare(c, base, base_lidar, work) for c in cases]
    with ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 1))) as ex:
        return dict(zip([c.name for c in cases], ex.map(_execute, preps), strict=True))


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hostile_input_is_refused_cleanly(results, case):
    r = results[case.name]
    lines = r["stderr"].splitlines()
    assert r["rc"] not in (0, -11, 139), f"exit {r['rc']}: {r['stderr'][-2000:]}"
    assert "Traceback" not in r["stderr"], r["stderr"][-3000:]
    assert len(lines) == 1, f"{len(lines)} lines on stderr: {r['stderr'][-2000:]}"
    phrases = case.expect if isinstance(case.expect, tuple) else (case.expect,)
    assert lines[0].startswith("activead: error: ") and any(p in lines[0] for p in phrases), lines[0]
    assert r["changed"] == [], f"written outside the output path: {r['changed'][:5]}"
    assert r["tmp"] == [], f"temporary files left: {r['tmp']}"
    if case.out:
        assert r["previous"] == PREVIOUS, "the previous output file was changed"
