"""Where the embedded default pool lives: ``$ACTIVEAD_HOME``, else ``$XDG_CACHE_HOME/activead``,
else ``~/.cache/activead``; under it ``pools/default/`` with the table folder ``v1.0-sim``."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_VERSION = "v1.0-sim"
COMPLETE_MARKER = ".complete"


def activead_home() -> Path:
    if os.environ.get("ACTIVEAD_HOME"):
        return Path(os.environ["ACTIVEAD_HOME"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "activead"


def default_pool_root() -> Path:
    return activead_home() / "pools" / "default"


def sim_build_params(dataroot: str) -> dict[str, str]:
    """What ``pool build-sim`` recorded in ``dataroot``'s completion marker (``<version> clips=N
    seed=S [traffic=F] [azimuths=A] [sweeps=N]``) as ``{"clips": "1000", "seed": "0", ...}``; empty for any other pool, or a
    marker that does not read as that (it is never trusted further than printing)."""
    try:
        with open(os.path.join(str(dataroot), COMPLETE_MARKER), encoding="utf-8") as f:
            words = f.read(512).split()
    except (OSError, UnicodeDecodeError):
        return {}
    pairs = [w.split("=", 1) for w in words[1:] if "=" in w]
    return {k: v for k, v in pairs if k in ("clips", "seed", "traffic", "azimuths", "sweeps") and v.replace(".", "", 1).isdigit()}


def default_pool_ready() -> bool:
    return (default_pool_root() / COMPLETE_MARKER).exists()


BUILD_HINT = "activead pool build-default"


def ensure_default_pool(progress: bool = True, build: bool = False) -> tuple[str, str]:
    """(dataroot, version) of the default pool.

    A library call never builds it implicitly: without ``build`` a missing pool is a
    :class:`curation.errors.PoolError` that says how to build it. With ``build`` (the CLI and
    ``activead app``, on first use) it says so on stderr first, then builds with a progress bar.
    """
    root = default_pool_root()
    if not default_pool_ready():
        if not build:
            from curation.errors import PoolError

            raise PoolError(f"the embedded default pool is not built yet (about 4 GB, a few minutes); build it "
                            f"with `{BUILD_HINT}`, or give --dataroot", path=str(root))
        import sys

        print(f"activead: building the embedded default pool under {root} (once: about 4 GB, a few minutes on "
              f"2 cores) ...", file=sys.stderr, flush=True)
        from curation.sim import build_default_pool  # the simulator is only needed once

        build_default_pool(str(root), progress=progress)
    return str(root), DEFAULT_VERSION
