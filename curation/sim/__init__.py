"""The embedded default pool: SUMO traffic in a generated town, written as a nuScenes-format dataset.

``build_pool(out, clips, seed, workers)`` writes ``out/<version>/`` (the 13 tables), LiDAR key-frame
sweeps ``out/samples/LIDAR_TOP/*.pcd.bin`` (float32 (N, 5) x, y, z, intensity, ring in the
LIDAR_TOP frame: x right, y forward, z up), CAN bus ``out/can_bus/<scene>_pose.json`` (50 Hz pose
messages), drivable-area masks ``out/maps/<token>.png`` (0.1 m per pixel, row 0 at the top of the
map, origin at the lower-left corner) and two sidecars:

- ``out/<version>/splits.json``: ``{"train": [scene names], "val": [...], "test": [...]}``.
- ``out/<version>/lanes.json``: lane centre lines for the 3D view::

      {"format": "activead.lanes/v1", "frame": "global metres, x east, y north",
       "locations": {"<log location>": {"extent": [x_max, y_max],
                                        "lanes": [{"id": "<SUMO lane id>", "width": 3.2,
                                                   "xy": [[x, y], ...]}, ...]}}}

  One entry per location (``log.location``); vehicle lanes only (sidewalks and crossings left
  out), junction-internal lanes (ids starting with ':') included.

Pipeline: :mod:`conditions` plans the runs (split x condition, seeds) -> :mod:`traffic` runs SUMO
through libsumo and cuts clips (:mod:`windows` holds the rejection rules) -> :mod:`render` casts
the LiDAR (:mod:`lidar`) -> :mod:`tables` writes the tables. Deterministic by seed.
"""

from __future__ import annotations

import os
import shutil

__all__ = ["build_default_pool", "build_pool"]


def build_pool(out: str, clips: int = 1000, seed: int = 0, workers: int = 1, progress: bool = True,
               version: str = "v1.0-sim", **kwargs) -> dict:
    """Simulate ``clips`` clips (70/15/15 train/val/test) into ``out``; see :func:`curation.sim.build.build_pool`."""
    from curation.sim.build import build_pool as _build

    return _build(out, clips=clips, seed=seed, workers=workers, progress=progress, version=version, **kwargs)


def build_default_pool(root: str, progress: bool = True) -> None:
    """Build the default 1,000-clip pool into ``root`` (version v1.0-sim) and mark it complete.

    Built in a private sibling folder (:func:`curation.io.atomic_dir`) and renamed: :func:`build_pool`
    writes the completion marker last, so ``root`` is either absent or a complete pool. A ``root``
    without the marker (an interrupted build of an older version) is removed first; one that another
    process built while this one ran is kept (same seed, same pool).
    """
    from curation.io import atomic_dir
    from curation.pool.default import COMPLETE_MARKER, DEFAULT_VERSION

    root = os.path.abspath(str(root))
    if os.path.islink(root) and not os.path.exists(os.path.join(root, COMPLETE_MARKER)):
        from curation.errors import PoolError  # someone's link: never removed, never built through
        raise PoolError(f"is a symbolic link to {os.path.realpath(root)}, which holds no complete pool "
                        f"({COMPLETE_MARKER}); remove the link or point it at a complete pool", path=root)
    if os.path.isdir(root) and not os.path.exists(os.path.join(root, COMPLETE_MARKER)):
        shutil.rmtree(root)
    with atomic_dir(root, exists="keep") as tmp:
        os.chmod(tmp, 0o755)  # mkdtemp makes it 0700; the pool is read by whoever may read the cache
        build_pool(tmp, clips=1000, seed=0, workers=max(1, min(os.cpu_count() or 1, 8)), progress=progress,
                   version=DEFAULT_VERSION)
