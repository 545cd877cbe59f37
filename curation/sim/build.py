"""Building the simulated pool: SUMO runs and LiDAR in worker processes, tables in this one."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context

import numpy as np

from curation.errors import ActiveADError
from curation.pool.maps import MAP_RESOLUTION
from curation.sim.conditions import SPLITS, plan_runs
from curation.sim.lidar import DEFAULT_AZIMUTHS
from curation.sim.town import LOCATIONS, Town, build_town, drivable_mask, lane_shapes

T0_US = 1_700_000_000_000_000   # the first clip's first key frame, µs (fixed: no wall clock)
CLIP_GAP_US = 60_000_000        # clips start 60 s apart
RENDER_CHUNK = 8                # clips per LiDAR task
LANES_FORMAT = "activead.lanes/v1"
SIM_RECORD = "sim_clips.json"   # the simulator's own record of each clip (provenance, tests)
AZIMUTH_RANGE = (36, 2160)      # allowed LiDAR columns per ring (10° to 1/6°)
SWEEPS_MAX = 9                  # LiDAR sweeps between two key frames at most (nuScenes has about 9: 20 Hz)


class SimError(ActiveADError):
    """The simulated pool could not be built (bad arguments, a failed SUMO run)."""


def _town(location_index: int, seed: int) -> Town:
    """The town of a location (its network built in a scratch folder that is then removed)."""
    with tempfile.TemporaryDirectory(prefix="activead-town-") as tmp:
        return build_town(location_index, tmp, seed)


PARENT_POLL_S = 0.5  # how often a worker checks that the build that started it is still there


def _watch_parent(parent: int) -> None:
    """The workers' initializer: a daemon thread that ends the worker within PARENT_POLL_S once the
    build that started it is gone (killed, its workers would go on writing into a folder that
    nobody will complete)."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="activead-build-watch", daemon=True).start()


def _sim_task(plan, workdir: str, town_seed: int, minutes=None):
    """One SUMO run in a worker; with ``minutes`` (a queue) it puts (run index, simulated s) per minute."""
    from curation.sim.traffic import run_plan

    folder = os.path.join(workdir, f"run-{plan.index:03d}")
    report = None if minutes is None else (lambda t: minutes.put((plan.index, float(t))))
    try:
        return run_plan(plan, folder, town_seed, report)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _render_task(clips, names, t0s, dataroot: str, seed: int, azimuths: int, sweeps: int = 0):
    from curation.sim.render import render_clip

    towns = {}
    out = []
    for clip, name, t0 in zip(clips, names, t0s, strict=False):
        if clip.location_index not in towns:
            towns[clip.location_index] = _town(clip.location_index, seed)
        ts = t0 + np.arange(clip.ego.shape[0], dtype=np.int64) * 500_000
        out.append(render_clip(clip, towns[clip.location_index], dataroot, name, ts, seed, azimuths, sweeps))
    return out


def build_pool(out: str, clips: int = 1000, seed: int = 0, workers: int = 1, progress: bool = True,
               version: str = "v1.0-sim", azimuths: int = DEFAULT_AZIMUTHS, traffic: float = 1.0,
               sweeps: int = 0) -> dict:
    """Simulate and write a nuScenes-format pool at ``out/<version>/``.

    Writes the 13 tables, ``samples/LIDAR_TOP/*.pcd.bin``, ``can_bus/<scene>_pose.json`` (50 Hz),
    ``maps/*.png`` (drivable mask, 0.1 m per pixel), ``<version>/splits.json`` and the lane centre
    lines ``<version>/lanes.json`` (see :mod:`curation.sim`). ``traffic`` multiplies every
    condition's vehicle and person rates and ``azimuths`` is the LiDAR's columns per ring (1.0 and
    180 are the default pool; the completion marker records any other). ``sweeps`` > 0 adds that many
    LiDAR sweeps evenly between each pair of key frames (``sweeps/LIDAR_TOP/``, non-key-frame
    ``sample_data`` with their own ego poses, as nuScenes' 20 Hz sweeps; the agents and the ego
    moved linearly between SUMO's 0.5 s steps); the key frames stay byte for byte those of a build
    without them. Returns a summary: clips
    per split and condition, annotations, LiDAR points, bytes on disk, seconds.
    """
    if not 1 <= clips <= 9999:
        raise SimError(f"--clips must be between 1 and 9999 (scene names are scene-NNNN), got {clips}")
    if workers < 1:
        raise SimError(f"--workers must be >= 1, got {workers}")
    try:
        plans = plan_runs(clips, seed, traffic=traffic)  # pure: it checks the traffic before anything is written
    except ValueError as e:
        raise SimError(f"--{e}") from None
    if not (isinstance(azimuths, int) and AZIMUTH_RANGE[0] <= azimuths <= AZIMUTH_RANGE[1]):
        raise SimError(f"--azimuths must be an integer between {AZIMUTH_RANGE[0]} and {AZIMUTH_RANGE[1]} "
                       f"(LiDAR columns per ring), got {azimuths}")
    if not (isinstance(sweeps, int) and not isinstance(sweeps, bool) and 0 <= sweeps <= SWEEPS_MAX):
        raise SimError(f"--sweeps must be an integer between 0 and {SWEEPS_MAX} (LiDAR sweeps between two key "
                       f"frames), got {sweeps}")
    params = (f"clips={clips} seed={seed}" + ("" if traffic == 1.0 else f" traffic={traffic:g}")
              + ("" if azimuths == DEFAULT_AZIMUTHS else f" azimuths={azimuths}")
              + (f" sweeps={sweeps}" if sweeps else ""))
    t_start = time.perf_counter()
    out = os.path.abspath(os.path.expanduser(str(out)))
    if os.path.exists(os.path.join(out, version)):
        raise SimError(f"{os.path.join(out, version)} already exists; choose an empty --out")
    os.makedirs(out, exist_ok=True)
    from curation.io import atomic_write_text
    from curation.pool.default import COMPLETE_MARKER
    from curation.pool.nuscenes import BUILD_STARTED
    # the reader refuses a folder that holds this but not the completion marker (a killed build)
    atomic_write_text(os.path.join(out, BUILD_STARTED), f"activead pool build-sim {version} {params}: "
                                                        f"complete once {COMPLETE_MARKER} exists\n")
    offsets = np.concatenate([[0], np.cumsum([p.clips for p in plans])])
    names = [f"scene-{g + 1:04d}" for g in range(clips)]
    t0s = [T0_US + g * CLIP_GAP_US for g in range(clips)]

    bar = sim = minutes = manager = None
    if progress:
        from tqdm.auto import tqdm

        from curation.sim.traffic import WARMUP_S, record_seconds

        manager = get_context("spawn").Manager()
        minutes = manager.Queue()
        run_min = {p.index: (WARMUP_S + record_seconds(p)) / 60.0 for p in plans}
        done_min = dict.fromkeys(run_min, 0.0)
        sim = tqdm(total=round(sum(run_min.values()), 1), desc="simulating (SUMO)", unit="sim-min",
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} simulated minutes [{elapsed}<{remaining}{postfix}]")
        bar = tqdm(total=clips, desc="simulated pool", unit="clip")
    by_index = {p.index: p for p in plans}

    def sim_minutes(index: int, t_min: float) -> None:
        """Advance the simulation bar to ``t_min`` simulated minutes of run ``index`` (town in the postfix)."""
        step = min(t_min, run_min[index]) - done_min[index]
        if step > 0:
            done_min[index] += step
            sim.update(round(step, 3))
            p = by_index[index]
            sim.set_postfix_str(f"{LOCATIONS[p.location_index]} {p.split}/{p.condition}: "
                                f"{done_min[index]:.0f}/{run_min[index]:.0f} min", refresh=False)
    rendered: dict[int, object] = {}
    stats: dict[int, dict] = {}
    workdir = tempfile.mkdtemp(prefix=".sim-work-", dir=out)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_watch_parent,
                                 initargs=(os.getpid(),)) as ex:
            pending = {ex.submit(_sim_task, p, workdir, seed, minutes): ("sim", p)
                       for p in sorted(plans, key=lambda p: (-p.clips, p.index))}
            while pending:
                done, _ = wait(list(pending), timeout=0.5 if sim is not None else None,
                               return_when=FIRST_COMPLETED)
                while minutes is not None and not minutes.empty():
                    index, t = minutes.get()
                    sim_minutes(index, t / 60.0)
                for fut in done:
                    kind, arg = pending.pop(fut)
                    try:
                        res = fut.result()
                    except RuntimeError as e:
                        raise SimError(f"simulation failed: {e}") from e
                    if kind == "sim":
                        sim_clips, st = res
                        if sim is not None:
                            sim_minutes(arg.index, run_min[arg.index])  # the run's last partial minute
                        stats[arg.index] = st
                        base = int(offsets[arg.index])
                        for c0 in range(0, len(sim_clips), RENDER_CHUNK):
                            g = list(range(base + c0, base + min(c0 + RENDER_CHUNK, len(sim_clips))))
                            f2 = ex.submit(_render_task, sim_clips[c0:c0 + RENDER_CHUNK], [names[i] for i in g],
                                           [t0s[i] for i in g], out, seed, azimuths, sweeps)
                            pending[f2] = ("render", g)
                    else:
                        for g, r in zip(arg, res, strict=False):
                            rendered[g] = r
                        if bar is not None:
                            bar.update(len(arg))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
        for b in (sim, bar):
            if b is not None:
                b.close()
        if manager is not None:
            manager.shutdown()
    summary = _write_tables(out, version, plans, rendered, names, t0s, seed)
    summary["seconds"] = round(time.perf_counter() - t_start, 1)
    summary["runs"] = len(plans)
    summary["traffic"] = traffic
    summary["azimuths"] = azimuths
    summary["sweeps"] = sweeps
    summary["rejected_windows"] = {k: int(sum(s.get(k, 0) for s in stats.values()))
                                   for k in ("windows", "collision", "teleport", "stopped", "valid")}
    atomic_write_text(os.path.join(out, COMPLETE_MARKER), f"{version} {params}\n")  # last
    return summary


def _write_tables(out: str, version: str, plans, rendered, names, t0s, seed: int) -> dict:
    from curation.io import atomic_write_json
    from curation.sim.lidar import SENSOR_Q, SENSOR_T
    from curation.sim.render import ego_origin
    from curation.sim.tables import SimWriter

    w = SimWriter(out, version, namespace=f"activead-sim-{seed}")
    lidar_cs = w.add_calibrated_sensor(w.add_sensor("LIDAR_TOP", "lidar"), SENSOR_T, SENSOR_Q)
    logs = {p.index: w.add_log(LOCATIONS[p.location_index], logfile=f"sim-{p.split}-{p.condition}-run{p.index:03d}",
                               vehicle="sim-ego") for p in plans}
    lanes_doc = {"format": LANES_FORMAT, "frame": "global metres, x east, y north", "locations": {}}
    with tempfile.TemporaryDirectory(prefix=".sim-net-", dir=out) as tmp:
        for li, loc in enumerate(LOCATIONS):
            town = build_town(li, os.path.join(tmp, loc), seed)
            lanes = lane_shapes(town.net_file)
            lanes_doc["locations"][loc] = {"extent": list(town.extent), "lanes": lanes}
            w.add_map([logs[p.index] for p in plans if p.location_index == li] or [],
                      drivable_mask(lanes, town.extent, MAP_RESOLUTION))
    # maps without logs are fine; every log is covered by its location's map
    split_names: dict[str, list[str]] = {s: [] for s in SPLITS}
    per_cond: dict[str, int] = {}
    n_ann = n_pts = 0
    record = {}
    for g in range(len(names)):
        r = rendered[g]
        info = w.add_clip(r, names[g], logs[r.sim.run], lidar_cs, t0s[g])
        xy, yaw = ego_origin(r.sim)
        record[names[g]] = {"run": r.sim.run, "split": r.sim.split, "condition": r.sim.condition,
                            "ego": r.sim.ego_key, "start_step": r.sim.start_step,
                            "xy": np.round(xy, 4).tolist(), "yaw": np.round(yaw, 6).tolist(),
                            "speed": np.round(r.sim.ego[:, 3], 4).tolist(), "points": r.points.tolist()}
        w.write_can()
        split_names[r.sim.split].append(names[g])
        per_cond[f"{r.sim.split}/{r.sim.condition}"] = per_cond.get(f"{r.sim.split}/{r.sim.condition}", 0) + 1
        n_ann += info["annotations"]
        n_pts += int(r.points.sum())
    root = w.write()
    atomic_write_json(os.path.join(root, "splits.json"), split_names, indent=None)
    atomic_write_json(os.path.join(root, "lanes.json"), lanes_doc, indent=None)
    atomic_write_json(os.path.join(root, SIM_RECORD), record, indent=None)
    size = 0
    for dirpath, _, files in os.walk(out):
        size += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    return {"dataroot": out, "version": version, "clips": len(names),
            "splits": {k: len(v) for k, v in split_names.items()}, "conditions": per_cond,
            "annotations": n_ann, "lidar_points": n_pts, "bytes": size}
