"""Options shared by the commands that take a pool, and the one way they open it."""

from __future__ import annotations

from typing import Annotated

import typer

from curation.pool import Pool
from curation.pool.rules import DEFAULT_TAU_C

DataRoot = Annotated[str | None, typer.Option("--dataroot", help="nuScenes-format dataset root; default: the embedded pool.")]
Version = Annotated[str | None, typer.Option("--version", help="Table folder, e.g. v1.0-mini or v1.0-trainval.")]
Splits = Annotated[str | None, typer.Option("--splits", help="JSON {split: [scene names]} overriding the dataset's own splits.")]
Split = Annotated[str | None, typer.Option("--split", help="Use only the clips of this split (train, val, ...).")]
TauC = Annotated[float, typer.Option("--tau-c", help="Turn-count threshold τc for the L/R/O/S category.")]


def open_pool(dataroot: str | None, version: str | None, splits: str | None = None,
              split: str | None = None, tau_c: float = DEFAULT_TAU_C) -> Pool:
    """The pool of a command; without --dataroot the embedded default pool, built on first use (the
    CLI says so on stderr first and shows a progress bar)."""
    from curation import api

    return api.open_pool(dataroot, version, splits, split, tau_c, build=True)


def nonempty_path(value):
    """``--out``'s check (a typer callback): an empty or blank path, which would name the current
    folder, is refused in one line before anything runs."""
    if value is not None and not str(value).strip():
        raise typer.BadParameter("an empty path names the current folder; name a file or folder")
    return value
