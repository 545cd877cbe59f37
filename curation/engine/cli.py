"""typer options for the commands that run inference or scoring: ``--engine`` and ``--ray-address``.

Add ``engine: EngineOpt = "local", ray_address: RayAddressOpt = None`` to a command and open the
engine with ``with engine_from_options(engine, ray_address) as eng: ...``.
"""

from __future__ import annotations

from typing import Annotated

import typer

EngineOpt = Annotated[str, typer.Option(
    "--engine", help="Where inference and scoring run: local (this process) or ray (Ray Data; a local Ray "
         "instance unless --ray-address).")]
RayAddressOpt = Annotated[str | None, typer.Option(
    "--ray-address", help="Address of a running Ray cluster (`ray start --head` prints it), e.g. "
                          "10.0.0.5:6379 or ray://10.0.0.5:10001; implies --engine ray.")]

#: option name -> Annotated type, for commands that build their signature programmatically
ENGINE_OPTIONS = {"engine": EngineOpt, "ray_address": RayAddressOpt}


def engine_from_options(engine: str = "local", ray_address: str | None = None):
    """The engine the CLI options ask for (a context manager: Ray stops at the end)."""
    from curation.engine import make_engine
    return make_engine("ray" if ray_address else engine, address=ray_address)
