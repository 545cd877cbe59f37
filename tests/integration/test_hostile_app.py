"""Hostile input to the app, the viewer, checkpoints and the loop (issue 16, helper C2's cases).

Each case runs the real `activead` command in a subprocess and must end with a non-zero exit, exactly
one line on stderr and no traceback, nothing written anywhere (the test folder, $ACTIVEAD_HOME and the
pool are compared file by file), no ``.tmp-*`` left and the previous output intact. The CAN bus cache
of the valid pool is filled before (a first load of the pool writes it, whatever the command does next).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time

import pytest

from curation.pool import load_pool
from curation.runlock import run_folder_lock
from tests.builder import VERSION, build_dataset

pytestmark = pytest.mark.integration

SENTINEL = b"previous output: must survive\n"


@pytest.fixture(scope="module")
def pool_root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("hostile-pool"))
    build_dataset(r)  # 6 clips: 3 train, 2 val
    return r


def cli(*args, home, timeout=120):
    env = {**os.environ, "ACTIVEAD_HOME": str(home), "ACTIVEAD_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args],
                          capture_output=True, text=True, env=env, timeout=timeout)


def snapshot(*roots) -> dict[str, tuple[int, int, str]]:
    """path -> (size, mtime_ns, sha256) of every file and link under ``roots``."""
    out = {}
    for root in roots:
        for d, dirs, files in os.walk(root):
            for name in dirs + files:
                p = os.path.join(d, name)
                st = os.lstat(p)
                digest = ""
                if os.path.isfile(p) and not os.path.islink(p):
                    with open(p, "rb") as f:
                        digest = hashlib.sha256(f.read()).hexdigest()
                out[p] = (st.st_size if digest else 0, st.st_mtime_ns if digest else 0, digest)
    return out


def checkpoint(path, config, planner="lidar-bev"):
    import torch

    torch.save({"format": "activead.checkpoint/v1", "planner": planner, "config": json.dumps(config),
                "state": {}}, str(path))
    return str(path)


# (name, args with {out}/{ck}/{pool}, config of the checkpoint {ck} or None, the output kind, expected message)
CASES = [
    ("view-host-999", ["view", "--clip", "scene-0001", "--host", "999.1.1.1"], None, None,
     "--host: '999.1.1.1' is not a valid IPv4 address"),
    ("view-host-garbage", ["view", "--clip", "scene-0001", "--host", "a b"], None, None,
     "is neither an IP address nor a host name"),
    ("view-port-70000", ["view", "--clip", "scene-0001", "--port", "70000"], None, None,
     "--port: 70000 is not a port number (1-65535)"),
    ("view-host-foreign", ["view", "--clip", "scene-0001", "--host", "192.0.2.1"], None, None,
     "cannot serve on 192.0.2.1"),
    ("app-port-70000", ["app", "--no-train", "--port", "70000"], None, None, "--port: 70000 is not a port number"),
    ("app-host-999", ["app", "--no-train", "--host", "999.1.1.1"], None, None, "is not a valid IPv4 address"),
    ("app-open-no-token", ["app", "--no-train", "--host", "0.0.0.0", "--no-token"], None, None,
     "is not a loopback address; serving beyond this machine needs the token"),
    ("ckpt-grid-64000", ["predict", "--checkpoint", "{ck}", "--out", "{out}"],
     {"half_range": 16000.0, "resolution": 0.5}, "out.npz", "config field 'half_range': 16000.0 is outside [1, 500]"),
    ("ckpt-grid-derived", ["predict", "--checkpoint", "{ck}", "--out", "{out}"],
     {"half_range": 100.0, "resolution": 0.05}, "out.npz", "BEV grid cells per side"),
    ("ckpt-resolution-0", ["predict", "--checkpoint", "{ck}", "--out", "{out}"],
     {"resolution": 0}, "out.npz", "config field 'resolution': 0 is outside"),
    ("ckpt-unknown-key", ["predict", "--checkpoint", "{ck}", "--out", "{out}"],
     {"width": 16, "evil": 1}, "out.npz", "config field 'evil' is unknown"),
    ("ckpt-weights-misfit", ["predict", "--checkpoint", "{ck}", "--out", "{out}"],
     {"width": 16}, "out.npz", "field 'state' does not fit the config"),
    ("curate-rounds-1000", ["curate", "--rounds", "1000", "--planner", "ego-mlp", "--out", "{out}"], None,
     "labels.json", "--rounds 1000: the budget 0.3 of 3 train clips is 1 clip(s), so at most 1 round(s)"),
    ("loop-tau-c-nan", ["loop", "--tau-c", "nan", "--planner", "ego-mlp", "--out", "{out}"], None, "run/",
     "tau_c must be a finite number, got nan"),
    ("loop-gamma-nan", ["loop", "--gamma", "nan", "--planner", "ego-mlp", "--out", "{out}"], None, "run/",
     "gamma must be a finite number, got nan"),
    ("curate-alpha-inf", ["curate", "--alpha", "inf", "--planner", "ego-mlp", "--out", "{out}"], None,
     "labels.json", "alpha must be a finite number, got inf"),
    ("loop-schedule-past-the-clips", ["loop", "--schedule", "0.2,0.4,0.6,0.8,0.9,1.0", "--planner", "ego-mlp",
                                      "--out", "{out}"], None, "run/", "would add no clip"),
    ("loop-locked", ["loop", "--resume", "--planner", "ego-mlp", "--out", "{out}"], None, "run/+lock",
     "another activead run holds this folder"),
    ("curate-locked", ["curate", "--resume", "--budget", "1", "--rounds", "2", "--planner", "ego-mlp", "--out", "{out}"], None, "labels.json+lock",
     "another activead run holds this folder"),
    ("bench-locked", ["bench", "--preset", "quick", "--eval-split", "val", "--planner", "ego-mlp", "--out", "{out}"], None, "bench/+lock",
     "another activead run holds this folder"),
]


@pytest.mark.parametrize("name,args,config,output,message", CASES, ids=[c[0] for c in CASES])
def test_hostile_input_is_one_line_and_writes_nothing(pool_root, tmp_path, monkeypatch, name, args, config,
                                                     output, message):
    home = tmp_path / "home"
    home.mkdir()
    with monkeypatch.context() as m:  # the CAN bus cache, as any earlier command on this pool leaves it
        m.setenv("ACTIVEAD_HOME", str(home))
        load_pool(pool_root, VERSION, progress=False)
    work = tmp_path / "work"
    work.mkdir()
    ck = checkpoint(work / "ck.pt", config) if config is not None else ""
    out, lock_dir, previous = "", None, None
    if output:
        kind, _, lock = output.partition("+")
        out = str(work / kind.rstrip("/"))
        if kind.endswith("/"):  # a run or bench folder that already holds something
            os.makedirs(out)
            previous = os.path.join(out, "notes.txt")
        else:
            previous = out
        with open(previous, "wb") as f:
            f.write(SENTINEL)
        if lock:
            lock_dir = out if kind.endswith("/") else os.path.splitext(out)[0] + ".run"
    argv = [a.format(out=out, ck=ck) for a in args] + ["--dataroot", pool_root, "--version", VERSION]

    def run():
        before = snapshot(tmp_path, pool_root)
        t0 = time.monotonic()
        r = cli(*argv, home=home, timeout=90)
        return r, time.monotonic() - t0, before

    if lock_dir:
        with run_folder_lock(lock_dir):  # another process (this test) runs in that folder
            r, dt, before = run()
    else:
        r, dt, before = run()
    after = snapshot(tmp_path, pool_root)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0, f"{name}: exit 0\n{r.stdout}\n{r.stderr}"
    assert len(lines) == 1 and "Traceback" not in r.stderr, f"{name}: stderr is not one line:\n{r.stderr}"
    assert message in lines[0], f"{name}: {lines[0]!r} does not say {message!r}"
    assert after == before, f"{name}: files changed: {sorted(set(after.items()) ^ set(before.items()))[:6]}"
    assert not [p for p in after if ".tmp-" in os.path.basename(p)]
    if previous:
        with open(previous, "rb") as f:
            assert f.read() == SENTINEL
    assert dt < 60, f"{name}: took {dt:.0f} s"


def test_a_second_loop_on_a_running_folder_stops_at_once(pool_root, tmp_path):
    """A real loop holds its run folder: a second `--resume` on it gets one line while the first runs,
    and the first ends as an uninterrupted run would."""
    home = tmp_path / "home"
    home.mkdir()
    out = str(tmp_path / "run")
    env = {**os.environ, "ACTIVEAD_HOME": str(home), "ACTIVEAD_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1"}
    common = ["--strategy", "random", "--planner", "ego-mlp", "--epochs", "3000", "--schedule", "0.3,0.6,1.0",
              "--dataroot", pool_root, "--version", VERSION, "--out", out]
    # the first loop's console goes to files: it prints training bars, which would fill an unread pipe
    log_out, log_err = open(tmp_path / "first.out", "w"), open(tmp_path / "first.err", "w")
    first = subprocess.Popen([sys.executable, "-c", "from curation.cli import main; main()", "loop", *common],
                             stdout=log_out, stderr=log_err, text=True, env=env)
    try:
        lock = os.path.join(out, ".activead.lock")
        deadline = time.monotonic() + 60
        while not (os.path.exists(lock) and open(lock).read().strip() == str(first.pid)):
            assert first.poll() is None and time.monotonic() < deadline, "the first loop never took the lock"
            time.sleep(0.1)
        second = cli("loop", *common, "--resume", home=home)
        assert first.poll() is None, "the first loop ended before the second was refused: make it slower"
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1 and "Traceback" not in second.stderr
        assert f"another activead run holds this folder by pid {first.pid}" in lines[0]
        assert first.wait(timeout=300) == 0, (tmp_path / "first.err").read_text()[-2000:]
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
        log_out.close()
        log_err.close()
    assert sorted(os.listdir(os.path.join(out, "rounds"))) == ["00", "01", "02"]
    assert not [n for n in os.listdir(os.path.join(out, "rounds")) if ".tmp" in n]
