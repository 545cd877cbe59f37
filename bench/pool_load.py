"""Benchmark: curation.pool loading vs nuscenes-devkit's NuScenes(...) on a trainval-sized dataset.

Builds (once, cached under --dir) a dataset in the nuScenes schema with 850 scenes × 40 key frames,
12 sensors with sweeps (78 sample_data per key frame, about 2.65 M rows like the real trainval),
one ego_pose per sample_data, and about 1.19 M sample_annotation rows. Then times both loaders,
each in a fresh subprocess, median of --repeat runs, and reports wall time and peak RSS.

With ``--can-cache`` it times instead the built default pool's load with its CAN bus cache
(curation.pool.nuscenes._cached_can_pose_at) against parsing every pose file, in fresh subprocesses
under an empty ACTIVEAD_HOME of their own: the first load (which fills the cache), then the two
alternately, --repeat times each, medians and their ratio.

    python bench/pool_load.py [--dir /tmp/activead-bench-trainval] [--repeat 3]
    python bench/pool_load.py --can-cache [--repeat 3]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time

VERSION = "v1.0-trainval"
N_SCENES, N_KEY, N_AGENTS = 850, 40, 35
CHANNELS = (["LIDAR_TOP"] + [f"CAM_{c}" for c in ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "BACK", "BACK_LEFT", "BACK_RIGHT")]
            + [f"RADAR_{c}" for c in ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "BACK_LEFT", "BACK_RIGHT")])
SWEEPS = {"LIDAR_TOP": 9, **{c: 5 for c in CHANNELS if c.startswith("CAM")},
          **{c: 5 if i % 2 else 6 for i, c in enumerate(c for c in CHANNELS if c.startswith("RADAR"))}}


class Tok:
    def __init__(self):
        self.n = 0

    def __call__(self) -> str:
        self.n += 1
        return hashlib.md5(str(self.n).encode()).hexdigest()


class ArrayWriter:
    """Streams a JSON array of records formatted like nuScenes' tables (indent=0)."""

    def __init__(self, path):
        self.f = open(path + ".tmp", "w")
        self.path, self.first, self.buf = path, True, []
        self.f.write("[\n")

    def add(self, rec):
        self.buf.append(json.dumps(rec, indent=0))
        if len(self.buf) >= 20000:
            self.flush()

    def flush(self):
        if self.buf:
            self.f.write(("" if self.first else ",\n") + ",\n".join(self.buf))
            self.first, self.buf = False, []

    def close(self):
        self.flush()
        self.f.write("\n]")
        self.f.close()
        os.replace(self.path + ".tmp", self.path)


def build(root: str) -> None:
    from curation.pool.writer import ATTRIBUTES, CATEGORIES, VISIBILITY
    d = os.path.join(root, VERSION)
    os.makedirs(d, exist_ok=True)
    os.makedirs(os.path.join(root, "maps"), exist_ok=True)
    tok = Tok()
    W = {t: ArrayWriter(os.path.join(d, f"{t}.json")) for t in
         ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")}
    cats = []
    for i, c in enumerate(CATEGORIES, 1):
        cats.append(tok())
        W["category"].add({"token": cats[-1], "name": c, "description": c, "index": i})
    attrs = []
    for a in ATTRIBUTES:
        attrs.append(tok())
        W["attribute"].add({"token": attrs[-1], "name": a, "description": a})
    for t, level in VISIBILITY:
        W["visibility"].add({"token": t, "level": level, "description": level})
    sensors = {}
    for c in CHANNELS:
        sensors[c] = tok()
        W["sensor"].add({"token": sensors[c], "channel": c,
                         "modality": "lidar" if c.startswith("LIDAR") else "camera" if c.startswith("CAM") else "radar"})
    n_logs = 68
    logs, cal = [], []
    for li in range(n_logs):
        logs.append(tok())
        W["log"].add({"token": logs[-1], "logfile": f"log-{li}", "vehicle": "n015", "date_captured": "2018-08-01",
                      "location": ("boston-seaport", "singapore-onenorth", "singapore-queenstown",
                                   "singapore-hollandvillage")[li % 4]})
        cs = {}
        for c in CHANNELS:
            cs[c] = tok()
            W["calibrated_sensor"].add({"token": cs[c], "sensor_token": sensors[c],
                                        "translation": [0.94, 0.0, 1.84], "rotation": [0.7071, 0.0, 0.0, -0.7071],
                                        "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]
                                        if c.startswith("CAM") else []})
        cal.append(cs)
    from PIL import Image
    for m in range(4):
        fn = f"maps/map{m}.png"
        Image.new("L", (64, 64), 255).save(os.path.join(root, fn))
        W["map"].add({"token": tok(), "log_tokens": logs[m::4], "category": "semantic_prior", "filename": fn})
    t0 = 1_530_000_000_000_000
    for si in range(N_SCENES):
        cs = cal[si % n_logs]
        scene_tok = tok()
        s_toks = [tok() for _ in range(N_KEY)]
        ts = [t0 + i * 500_000 for i in range(N_KEY)]
        for i in range(N_KEY):
            W["sample"].add({"token": s_toks[i], "timestamp": ts[i], "prev": s_toks[i - 1] if i else "",
                             "next": s_toks[i + 1] if i + 1 < N_KEY else "", "scene_token": scene_tok})
        for c in CHANNELS:
            recs = []
            for i in range(N_KEY):
                for k in range(SWEEPS[c] + 1):
                    t = ts[i] + k * (500_000 // (SWEEPS[c] + 1)) + (0 if k else 0)
                    recs.append((s_toks[i], t, k == 0))
            sd_toks = [tok() for _ in recs]
            for j, (stok, t, key) in enumerate(recs):
                ego = tok()
                x = 10.0 * (t - t0) / 1e6
                W["ego_pose"].add({"token": ego, "timestamp": t, "rotation": [1.0, 0.0, 0.0, 0.0],
                                   "translation": [x + si * 1000.0, 0.0, 0.0]})
                folder = "samples" if key else "sweeps"
                W["sample_data"].add({
                    "token": sd_toks[j], "sample_token": stok, "ego_pose_token": ego, "calibrated_sensor_token": cs[c],
                    "timestamp": t, "fileformat": "pcd" if not c.startswith("CAM") else "jpg", "is_key_frame": key,
                    "height": 900 if c.startswith("CAM") else 0, "width": 1600 if c.startswith("CAM") else 0,
                    "filename": f"{folder}/{c}/n015-{si}-{c}__{t}.{'jpg' if c.startswith('CAM') else 'pcd.bin'}",
                    "prev": sd_toks[j - 1] if j else "", "next": sd_toks[j + 1] if j + 1 < len(recs) else ""})
        for a in range(N_AGENTS):
            inst = tok()
            ann = [tok() for _ in range(N_KEY)]
            W["instance"].add({"token": inst, "category_token": cats[(a * 7) % len(cats)], "nbr_annotations": N_KEY,
                               "first_annotation_token": ann[0], "last_annotation_token": ann[-1]})
            for i in range(N_KEY):
                W["sample_annotation"].add({
                    "token": ann[i], "sample_token": s_toks[i], "instance_token": inst, "visibility_token": "4",
                    "attribute_tokens": [attrs[a % 8]], "translation": [si * 1000.0 + 5.0 * i + a, a * 2.0, 1.0],
                    "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0], "prev": ann[i - 1] if i else "",
                    "next": ann[i + 1] if i + 1 < N_KEY else "", "num_lidar_pts": 10, "num_radar_pts": 1})
        W["scene"].add({"token": scene_tok, "log_token": logs[si % n_logs], "nbr_samples": N_KEY,
                        "first_sample_token": s_toks[0], "last_sample_token": s_toks[-1],
                        "name": f"scene-{si + 1:04d}", "description": "Night, rain" if si % 9 == 0 else "Day, clear"})
        t0 += 60_000_000
    for w in W.values():
        w.close()
    open(os.path.join(root, ".complete"), "w").write("ok")


CHILD = {
    "activead": "from curation.pool import load_nuscenes as L; p = L({root!r}, {v!r}); n = len(p.frames)",
    "devkit": "from nuscenes.nuscenes import NuScenes; n = len(NuScenes({v!r}, {root!r}, verbose=False).sample)",
}


CAN_CHILD = {  # each prints a digest of the frames' numeric columns, so that both are seen to agree
    "cached": "import curation.pool.nuscenes as nu",
    "parse": "import curation.pool.nuscenes as nu; nu._cached_can_pose_at = lambda p, t, c: nu._can_pose_at(p, t)",
}
CAN_LOAD = ("; p = nu.load_nuscenes({root!r}, {v!r}); import hashlib; "
            "n = hashlib.sha256(p.frames.select_dtypes('number').to_numpy().tobytes()).hexdigest()[:12]")


def run_child(which: str, root: str, version: str = VERSION, env=None, kind=int) -> tuple[float, float, object]:
    body = (CAN_CHILD[which] + CAN_LOAD if which in CAN_CHILD else CHILD[which]).format(root=root, v=version)
    code = ("import time, resource; t = time.perf_counter(); " + body
            + "; dt = time.perf_counter() - t; print(dt, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, n)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=env).stdout.split()
    return float(out[0]), float(out[1]), kind(out[2])


def can_cache(repeat: int) -> None:
    import tempfile

    from curation.pool.default import ensure_default_pool
    root, version = ensure_default_pool(progress=False)  # refuses, in one line, a pool not built yet
    with tempfile.TemporaryDirectory(prefix="activead-can-cache-") as home:
        env = {**os.environ, "ACTIVEAD_HOME": home}
        first = run_child("cached", root, version, env, str)
        runs = {"parse": [], "cached": []}
        for _ in range(repeat):
            for which in runs:
                runs[which].append(run_child(which, root, version, env, str))
    digests = {r[2] for rs in runs.values() for r in rs} | {first[2]}
    print(f"default pool {root} ({version}): first load, filling the cache, {first[0]:.2f} s")
    med = {}
    for which, rs in runs.items():
        med[which] = statistics.median(r[0] for r in rs)
        print(f"{which:>7}: median {med[which]:.2f} s  runs: {', '.join(f'{r[0]:.2f}' for r in rs)} s  "
              f"peak RSS {statistics.median(r[1] for r in rs):.0f} MiB")
    print(f"with the cache {med['parse'] / med['cached']:.1f}x faster; frames "
          + ("identical" if len(digests) == 1 else f"DIFFER: {sorted(digests)}") + f" ({first[2]})")
    if len(digests) != 1:
        raise SystemExit(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="/tmp/activead-bench-trainval")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--can-cache", action="store_true", help="time the default pool's CAN bus cache instead")
    a = ap.parse_args()
    if a.can_cache:
        return can_cache(a.repeat)
    if not os.path.exists(os.path.join(a.dir, ".complete")):
        t = time.perf_counter()
        build(a.dir)
        print(f"built the dataset in {time.perf_counter() - t:.0f} s at {a.dir}")
    sizes = {f: os.path.getsize(os.path.join(a.dir, VERSION, f)) / 2**20 for f in os.listdir(os.path.join(a.dir, VERSION))}
    print(f"tables: {sum(sizes.values()):.0f} MiB (sample_data {sizes['sample_data.json']:.0f}, ego_pose "
          f"{sizes['ego_pose.json']:.0f}, sample_annotation {sizes['sample_annotation.json']:.0f})")
    res = {}
    for which in ("activead", "devkit"):
        runs = [run_child(which, a.dir) for _ in range(a.repeat)]
        res[which] = (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs), runs[0][2])
        print(f"{which:>9}: {res[which][0]:7.2f} s  peak RSS {res[which][1]:7.0f} MiB  ({res[which][2]} key frames)  "
              f"runs: {', '.join(f'{r[0]:.2f}' for r in runs)} s")
    (ta, ma, _), (td, md, _) = res["activead"], res["devkit"]
    print(f"speed-up {td / ta:.1f}x (target >= 10x); memory {ma / md:.2f} of the devkit's peak (target <= 0.33)")


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/pool_load.py")
