"""One SUMO run driven through libsumo with subscriptions, and the clips cut from it.

Runs in a worker process that never imports pyarrow (libsumo is built against another libarrow)
nor curation.pool. Output: :class:`SimClip` records, pure numpy, in a deterministic order.

Agent positions are box centres (SUMO reports the front bumper): centre = front - l/2 * heading.
Yaw is counter-clockwise from +x (SUMO's angle is clockwise from north: yaw = 90° - angle).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np

from curation.sim.conditions import CONDITIONS, Condition, RunPlan
from curation.sim.town import build_town, sumo_binary, sumo_home
from curation.sim.windows import CLIP_FRAMES, STEP_S, reject_reasons, window_starts

RADIUS_M = 60.0   # agents within this distance of the ego are annotated
WARMUP_S = 240.0  # s of traffic before recording starts

# class index -> (nuScenes category, height m)
CLASSES = (("vehicle.car", 1.55), ("vehicle.truck", 3.3), ("vehicle.bus.rigid", 3.1),
           ("vehicle.bicycle", 1.7), ("human.pedestrian.adult", 1.75))
CLASS_OF_VCLASS = {"passenger": 0, "truck": 1, "bus": 2, "bicycle": 3, "pedestrian": 4}


@dataclass
class SimClip:
    """One clip as the simulator recorded it (box centres, global metres, yaw rad, 0.5 s steps).

    ego (40, 6): x, y, yaw, speed m/s, accel m/s², lane change flag; ego_size (3,) w, l, h.
    agent_cls (A,), agent_size (A, 3) w, l, h, agent_key (A,) str (the SUMO id): the agents seen.
    obs_frame, obs_agent (M,) int; obs (M, 4): x, y, yaw, speed of agent ``obs_agent`` at
    frame ``obs_frame`` (within RADIUS_M of the ego), sorted by (frame, agent).
    junction (40,) bool: the ego is inside a junction; ped_min_dist (40,) m.
    """

    run: int
    split: str
    condition: str
    location_index: int
    ego_key: str
    start_step: int
    ego: np.ndarray
    ego_size: np.ndarray
    agent_cls: np.ndarray
    agent_size: np.ndarray
    agent_key: np.ndarray
    obs_frame: np.ndarray
    obs_agent: np.ndarray
    obs: np.ndarray
    junction: np.ndarray
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        n = self.ego.shape[0]
        if self.ego.shape != (n, 6) or self.junction.shape != (n,):
            raise ValueError(f"SimClip ego must be (F, 6), got {self.ego.shape}")
        a = len(self.agent_cls)
        if self.agent_size.shape != (a, 3) or self.agent_key.shape != (a,):
            raise ValueError("SimClip agent arrays disagree in length")
        m = len(self.obs_frame)
        if self.obs.shape != (m, 4) or self.obs_agent.shape != (m,):
            raise ValueError("SimClip observations disagree in length")


# ---------------------------------------------------------------------------------- demand
def _vtypes_xml(cond: Condition, rng: np.random.Generator) -> str:
    """Vehicle and person type distributions: each member a driver with its own imperfection."""
    def member(vid, vclass, length, width, height, speed_factor, sigma, extra=""):
        return (f'    <vType id="{vid}" vClass="{vclass}" length="{length:.2f}" width="{width:.2f}" '
                f'height="{height:.2f}" speedFactor="{speed_factor:.3f}" speedDev="0.08" '
                f'sigma="{min(sigma, 1.0):.3f}" tau="{cond.tau * rng.uniform(0.85, 1.2):.2f}" '
                f'minGap="{cond.min_gap * rng.uniform(0.8, 1.2):.2f}" decel="{cond.decel:.2f}" {extra}/>')

    out = ["<additional>"]
    spec = (("cars", "passenger", 8, (4.2, 4.9), (1.75, 1.95), 1.0),
            ("trucks", "truck", 3, (6.5, 8.5), (2.3, 2.55), 0.85),
            ("buses", "bus", 2, (11.5, 12.2), (2.5, 2.55), 0.8),
            ("bikes", "bicycle", 3, (1.6, 1.9), (0.6, 0.7), 0.9))
    for name, vclass, k, (l0, l1), (w0, w1), sf in spec:
        out.append(f'  <vTypeDistribution id="{name}">')
        for i in range(k):
            lc = (f'lcSpeedGain="{rng.uniform(0.5, 3.0):.2f}" lcAssertive="{rng.uniform(0.8, 2.0):.2f}" '
                  f'lcCooperative="{rng.uniform(0.3, 1.0):.2f}" lcKeepRight="{rng.uniform(0.2, 1.5):.2f}" '
                  f'probability="1"')
            out.append(member(f"{name}{i}", vclass, rng.uniform(l0, l1), rng.uniform(w0, w1),
                              CLASSES[CLASS_OF_VCLASS[vclass]][1],
                              sf * cond.speed_factor * rng.uniform(0.85, 1.15),
                              rng.uniform(0.2, 0.6) + cond.sigma_add, lc))
        out.append("  </vTypeDistribution>")
    out.append('  <vTypeDistribution id="peds">')
    for i in range(3):
        out.append(f'    <vType id="peds{i}" vClass="pedestrian" length="0.5" width="0.65" height="1.75" '
                   f'speedFactor="{rng.uniform(0.8, 1.2):.3f}" maxSpeed="{cond.ped_speed:.2f}" probability="1"/>')
    out.append("  </vTypeDistribution>")
    out.append("</additional>")
    return "\n".join(out) + "\n"


def _random_trips(net: str, out: str, seed: int, end: float, period: float, prefix: str, attrs: str,
                  vclass: str | None, persons: bool = False, fringe: bool = True) -> None:
    """randomTrips.py from SUMO's tools, called in-process."""
    tools = os.path.join(sumo_home(), "tools")
    if tools not in sys.path:
        sys.path.insert(0, tools)
    import randomTrips  # type: ignore

    args = ["-n", net, "-o", out, "--seed", str(seed), "-b", "0", "-e", f"{end:.1f}",
            "--period", f"{period:.4f}", "--prefix", prefix, "--trip-attributes", attrs,
            "--min-distance", "150", "--no-validate"]
    if fringe:
        args += ["--fringe-factor", "max"]
    if vclass and "type=" not in attrs:
        args += ["--vehicle-class", vclass]
    if persons:
        args += ["--persons"]
    randomTrips.main(randomTrips.get_options(args))


def write_demand(folder: str, net: str, cond: Condition, seed: int, end: float, traffic: float = 1.0) -> list[str]:
    """The vehicle types and the trips of one run; ``traffic`` multiplies the condition's vehicle and
    person rates (per hour). Returns the route files for SUMO."""
    rng = np.random.default_rng(seed)
    types = os.path.join(folder, "types.add.xml")
    with open(types, "w") as f:
        f.write(_vtypes_xml(cond, rng))
    veh_h = cond.vehicle_rate * traffic
    mix = (("cars", "passenger", 0.82), ("trucks", "truck", 0.07), ("buses", "bus", 0.03),
           ("bikes", "bicycle", 0.08))
    files = [types]
    for i, (name, vclass, share) in enumerate(mix):
        out = os.path.join(folder, f"{name}.trips.xml")
        depart = 'departLane="best" departSpeed="max"' if name != "bikes" else 'departLane="best"'
        _random_trips(net, out, seed + i, end, 3600.0 / (veh_h * share), name[:2], f'type="{name}" {depart}',
                      vclass)
        files.append(out)
        # a first wave that starts inside the town so that recording need not wait for the fringe
        out0 = os.path.join(folder, f"{name}.seed.trips.xml")
        _random_trips(net, out0, seed + 10 + i, 60.0, 3600.0 / (veh_h * share * 5.0), name[:2] + "i",
                      f'type="{name}" departLane="best"', vclass, fringe=False)
        files.append(out0)
    out = os.path.join(folder, "peds.trips.xml")
    _random_trips(net, out, seed + 20, end, 3600.0 / (cond.person_rate * traffic), "pe", 'type="peds"', "pedestrian",
                  persons=True, fringe=False)
    files.append(out)
    return files


# ---------------------------------------------------------------------------------- simulate
@dataclass
class Record:
    """What a run recorded, as flat arrays over (step, agent) rows."""

    keys: list[str]          # agent index -> SUMO id
    cls: np.ndarray          # (A,) class index
    size: np.ndarray         # (A, 3) w, l, h
    step: np.ndarray         # (R,) int
    agent: np.ndarray        # (R,) int
    state: np.ndarray        # (R, 6) x, y (centre), yaw, speed, accel, lane index
    road_junction: np.ndarray  # (R,) bool: inside a junction
    collided: set            # {(step, agent)}
    teleported: set          # {(step, agent)}


def simulate(plan: RunPlan, folder: str, record_s: float, town_seed: int = 0, on_minute=None) -> Record:
    """Run SUMO for WARMUP_S + record_s seconds and record every vehicle and person; ``on_minute(t)``
    (if given) is called after each simulated minute, t the simulated seconds so far."""
    import libsumo as traci  # noqa: N813  (the libsumo API is TraCI's)
    from libsumo import constants as tc

    os.makedirs(folder, exist_ok=True)
    cond = CONDITIONS[plan.condition]
    town = build_town(plan.location_index, os.path.join(folder, "town"), seed=town_seed)
    end = WARMUP_S + record_s
    routes = write_demand(folder, town.net_file, cond, plan.seed, end, plan.traffic)
    cmd = [sumo_binary("sumo"), "-n", town.net_file, "-a", routes[0], "-r", ",".join(routes[1:]),
           "--step-length", str(STEP_S), "--seed", str(plan.seed), "--begin", "0", "--end", f"{end:.1f}",
           "--lanechange.duration", "3", "--collision.check-junctions", "--collision.action", "warn",
           "--time-to-teleport", "90", "--no-step-log", "--no-warnings", "--threads", "1",
           "--device.rerouting.threads", "0", "--ignore-route-errors", "--max-depart-delay", "60",
           "--pedestrian.model", "striping", "--default.carfollowmodel", "Krauss"]
    traci.start(cmd)
    try:
        return _record_loop(traci, tc, end, on_minute)
    finally:
        traci.close()


def _record_loop(traci, tc, end: float, on_minute=None) -> Record:
    veh_vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_LANE_INDEX,
                tc.VAR_ROAD_ID)
    per_vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED)
    index: dict[str, int] = {}
    keys, cls, size = [], [], []
    rows_step, rows_agent, rows_state, rows_junc = [], [], [], []
    collided, teleported = set(), set()
    n_warm = int(round(WARMUP_S / STEP_S))
    n_end = int(round(end / STEP_S))
    veh = traci.vehicle
    per = traci.person

    def register(key: str, vclass: str, w: float, length: float, h: float) -> int:
        index[key] = len(keys)
        keys.append(key)
        cls.append(CLASS_OF_VCLASS.get(vclass, 0))
        size.append((w, length, h))
        return index[key]

    per_minute = int(round(60.0 / STEP_S))
    for k in range(n_end):
        traci.simulationStep()
        if on_minute is not None and (k + 1) % per_minute == 0:
            on_minute((k + 1) * STEP_S)
        if k < n_warm - 1:
            continue
        if k == n_warm - 1:  # subscribe to everybody present at the start of the recording
            for v in veh.getIDList():
                veh.subscribe(v, veh_vars)
            for p in per.getIDList():
                per.subscribe(p, per_vars)
            continue
        for v in traci.simulation.getDepartedIDList():
            veh.subscribe(v, veh_vars)
        for p in traci.simulation.getDepartedPersonIDList():
            per.subscribe(p, per_vars)
        step = k - n_warm
        for c in traci.simulation.getCollisions():
            for key in (c.collider, c.victim):
                if key in index:
                    collided.add((step, index[key]))
                else:
                    collided.add((step, key))
        for key in traci.simulation.getStartingTeleportIDList():
            teleported.add((step, key))
        for key, r in veh.getAllSubscriptionResults().items():
            i = index.get(key)
            if i is None:
                vt = veh.getTypeID(key)
                i = register(key, traci.vehicletype.getVehicleClass(vt), traci.vehicletype.getWidth(vt),
                             traci.vehicletype.getLength(vt), traci.vehicletype.getHeight(vt))
            x, y = r[tc.VAR_POSITION]
            yaw = math.radians(90.0 - r[tc.VAR_ANGLE])
            half = size[i][1] / 2
            rows_step.append(step)
            rows_agent.append(i)
            rows_state.append((x - half * math.cos(yaw), y - half * math.sin(yaw), yaw, r[tc.VAR_SPEED],
                               r[tc.VAR_ACCELERATION], r[tc.VAR_LANE_INDEX]))
            rows_junc.append(r[tc.VAR_ROAD_ID][:1] == ":")
        for key, r in per.getAllSubscriptionResults().items():
            i = index.get(key)
            if i is None:
                i = register(key, "pedestrian", per.getWidth(key), per.getLength(key), 1.75)
            x, y = r[tc.VAR_POSITION]
            rows_step.append(step)
            rows_agent.append(i)
            rows_state.append((x, y, math.radians(90.0 - r[tc.VAR_ANGLE]), r[tc.VAR_SPEED], 0.0, -1))
            rows_junc.append(False)
    # keys of agents that collided/teleported before they were registered
    fix = lambda s: {(st, index[a]) if isinstance(a, str) else (st, a) for st, a in s if not isinstance(a, str) or a in index}  # noqa: E731
    return Record(keys, np.asarray(cls, np.int64), np.asarray(size, np.float64).reshape(-1, 3),
                  np.asarray(rows_step, np.int64), np.asarray(rows_agent, np.int64),
                  np.asarray(rows_state, np.float64).reshape(-1, 6), np.asarray(rows_junc, bool),
                  fix(collided), fix(teleported))


# ---------------------------------------------------------------------------------- clips
def cut_clips(rec: Record, plan: RunPlan, rng: np.random.Generator, stats: dict | None = None) -> list[SimClip]:
    """Every valid non-overlapping car window, then ``plan.clips`` of them drawn at random."""
    order = np.lexsort((rec.step, rec.agent))
    step, agent, state = rec.step[order], rec.agent[order], rec.state[order]
    junc = rec.road_junction[order]
    bounds = np.flatnonzero(np.r_[True, agent[1:] != agent[:-1], True])
    candidates = []  # (agent, row of the window start)
    counts = {"windows": 0, "collision": 0, "teleport": 0, "stopped": 0}
    for a0, a1 in zip(bounds[:-1], bounds[1:], strict=False):
        a = int(agent[a0])
        if rec.cls[a] != 0:
            continue
        st = step[a0:a1]
        if len(st) < CLIP_FRAMES or (np.diff(st) != 1).any():
            continue  # gaps never happen for vehicles; be safe
        col = np.array([(int(s), a) in rec.collided for s in st])
        tp = np.array([(int(s), a) in rec.teleported for s in st])
        starts = window_starts(len(st), CLIP_FRAMES, phase=int(rng.integers(0, CLIP_FRAMES)) if
                               len(st) >= 2 * CLIP_FRAMES else 0)
        reasons = reject_reasons(state[a0:a1, :2], state[a0:a1, 3], col, tp, starts)
        counts["windows"] += len(starts)
        counts["collision"] += int(((reasons & 1) > 0).sum())
        counts["teleport"] += int(((reasons & 2) > 0).sum())
        counts["stopped"] += int(((reasons & 4) > 0).sum())
        candidates += [(a, a0 + int(s)) for s, r in zip(starts, reasons, strict=False) if r == 0]
    if stats is not None:
        stats.update(counts, valid=len(candidates))
    if len(candidates) < plan.clips:
        raise RuntimeError(f"run {plan.index} ({plan.split} {plan.condition}) gave {len(candidates)} valid "
                           f"windows, {plan.clips} needed")
    pick = np.sort(rng.choice(len(candidates), size=plan.clips, replace=False))
    # rows by step for the neighbourhood queries
    by_step = np.argsort(rec.step, kind="stable")
    s_sorted = rec.step[by_step]
    clips = []
    for p in pick:
        a, r0 = candidates[int(p)]
        s0 = int(step[r0])
        ego_rows = slice(r0, r0 + CLIP_FRAMES)
        ego_state = state[ego_rows]
        lo, hi = np.searchsorted(s_sorted, [s0, s0 + CLIP_FRAMES])
        rows = by_step[lo:hi]
        f = rec.step[rows] - s0
        d = np.hypot(rec.state[rows, 0] - ego_state[f, 0], rec.state[rows, 1] - ego_state[f, 1])
        keep = (d <= RADIUS_M) & (rec.agent[rows] != a)
        rows, f = rows[keep], f[keep]
        agents, local = np.unique(rec.agent[rows], return_inverse=True)
        o = np.lexsort((local, f))
        lane = ego_state[:, 5]
        lc = np.r_[0.0, (np.diff(lane) != 0) & ~junc[ego_rows][1:] & ~junc[ego_rows][:-1]]
        ego = np.column_stack([ego_state[:, :5], lc])
        clips.append(SimClip(plan.index, plan.split, plan.condition, plan.location_index, rec.keys[a], s0,
                             ego, rec.size[a], rec.cls[agents], rec.size[agents],
                             np.asarray([rec.keys[i] for i in agents], dtype=object),
                             f[o].astype(np.int64), local[o].astype(np.int64),
                             rec.state[rows][o][:, :4], junc[ego_rows].copy()))
    return clips


def record_seconds(plan: RunPlan) -> float:
    """Recorded time of a run: long enough for its quota with room to draw from."""
    return float(max(150.0, 4.0 * plan.clips))


def run_plan(plan: RunPlan, folder: str, town_seed: int = 0, on_minute=None) -> tuple[list[SimClip], dict]:
    """Simulate one run and cut its clips (the worker's task); ``on_minute`` as :func:`simulate`'s."""
    rec = simulate(plan, folder, record_seconds(plan), town_seed, on_minute)
    stats = {"agents": len(rec.keys), "rows": int(len(rec.step)), "collisions": len(rec.collided)}
    clips = cut_clips(rec, plan, np.random.default_rng(plan.seed), stats)
    return clips, stats
