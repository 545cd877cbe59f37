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


def default_pool_ready() -> bool:
    return (default_pool_root() / COMPLETE_MARKER).exists()


def ensure_default_pool(progress: bool = True) -> tuple[str, str]:
    """(dataroot, version) of the default pool, building it first if it is not there."""
    root = default_pool_root()
    if not default_pool_ready():
        from curation.sim import build_default_pool  # the simulator is only needed once

        build_default_pool(str(root), progress=progress)
    return str(root), DEFAULT_VERSION
