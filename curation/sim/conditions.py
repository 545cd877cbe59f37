"""Weather x lighting conditions and how the pool's clips are spread over simulation runs.

A condition changes the drivers (SUMO vehicle and person types: slower, longer headways, more
imperfection in rain and at night), the demand (fewer cars and people at night) and the LiDAR
(rain: dropout and spurious near returns; night: shorter range, noisier).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from curation.sim.town import LOCATIONS

SPLITS = ("train", "val", "test")
SPLIT_SHARES = (0.70, 0.15, 0.15)
TRAFFIC_RANGE = (0.25, 4.0)  # allowed demand multipliers (SUMO jams for good beyond 4x)


@dataclass(frozen=True)
class Condition:
    """Driver, demand and sensor parameters of one weather x lighting condition."""

    name: str            # DS, DR, NS, NR
    rain: bool
    night: bool
    share: float         # nuScenes training proportion
    speed_factor: float  # multiplies every vehicle type's speedFactor
    tau: float           # s, desired headway
    min_gap: float       # m
    decel: float         # m/s², comfortable deceleration
    sigma_add: float     # added to each type's driver imperfection sigma
    ped_speed: float     # m/s, pedestrians' max walking speed
    vehicle_rate: float  # vehicles inserted per hour
    person_rate: float   # pedestrians inserted per hour
    lidar_range: float   # m
    range_noise: float   # m, std of the range noise
    dropout: float       # probability that a return is lost
    spurious: float      # probability that a ray returns a spurious near point (rain drops)


CONDITIONS = {
    "DS": Condition("DS", False, False, 0.70, 1.00, 1.0, 2.5, 4.5, 0.00, 1.35, 3600, 3000, 70.0, 0.02, 0.01, 0.0),
    "DR": Condition("DR", True, False, 0.18, 0.85, 1.8, 4.0, 3.0, 0.15, 1.20, 3200, 1500, 60.0, 0.03, 0.10, 0.006),
    "NS": Condition("NS", False, True, 0.10, 0.92, 1.4, 3.0, 3.8, 0.10, 1.30, 2200, 1000, 50.0, 0.05, 0.04, 0.0),
    "NR": Condition("NR", True, True, 0.02, 0.80, 2.0, 4.5, 2.8, 0.25, 1.15, 2000, 600, 45.0, 0.06, 0.12, 0.008),
}


def largest_remainder(total: int, shares) -> list[int]:
    """Integer quotas proportional to ``shares`` that sum to ``total`` exactly (the one rounding rule,
    :func:`curation.select.diversity.largest_remainder`, on ``total · shares / Σ shares``)."""
    from curation.select.diversity import largest_remainder as rounding

    shares = np.asarray(shares, dtype=np.float64)
    return [int(v) for v in rounding(total * shares / shares.sum(), int(total))]


@dataclass(frozen=True)
class RunPlan:
    """One simulation run: its split, condition, town, seeds and how many clips it must give."""

    index: int
    split: str
    condition: str
    location_index: int
    seed: int            # SUMO's and the demand's seed
    clips: int
    traffic: float = 1.0  # multiplies the condition's vehicle and person rates (1.0: the default pool)


def derive_seed(*parts) -> int:
    """A 31-bit seed from any parts (stable across processes and Python versions)."""
    return int(hashlib.md5(":".join(map(str, parts)).encode()).hexdigest()[:8], 16) & 0x7FFFFFFF


def plan_runs(clips: int, seed: int = 0, max_clips_per_run: int = 90, traffic: float = 1.0) -> list[RunPlan]:
    """Spread ``clips`` over runs: split shares 70/15/15, condition shares per split, at most
    ``max_clips_per_run`` per run. Train, val and test never share a run (or its agents).
    ``traffic`` multiplies every run's vehicle and person insertion rates (the seeds do not change)."""
    if clips < 1:
        raise ValueError(f"clips must be >= 1, got {clips}")
    if not (math.isfinite(traffic) and TRAFFIC_RANGE[0] <= traffic <= TRAFFIC_RANGE[1]):
        raise ValueError(f"traffic must be between {TRAFFIC_RANGE[0]} and {TRAFFIC_RANGE[1]} (a multiplier of the "
                         f"default demand), got {traffic}")
    n_towns = len(LOCATIONS)
    plans = []
    names = list(CONDITIONS)
    for split, n_split in zip(SPLITS, largest_remainder(clips, SPLIT_SHARES), strict=False):
        for cond, n in zip(names, largest_remainder(n_split, [CONDITIONS[c].share for c in names]), strict=False):
            if n == 0:
                continue
            k = -(-n // max_clips_per_run)
            for part, m in enumerate(largest_remainder(n, [1.0] * k)):
                idx = len(plans)
                plans.append(RunPlan(idx, split, cond, idx % n_towns, derive_seed(seed, split, cond, part), m,
                                     float(traffic)))
    return plans
