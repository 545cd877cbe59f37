"""The typer applications that command modules register on."""

from __future__ import annotations

import typer

app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
                  help="activead: choose which driving clips to annotate for an end-to-end planner.")
pool_app = typer.Typer(no_args_is_help=True, help="Inspect and build pools of clips.")
select_app = typer.Typer(no_args_is_help=True, help="Select clips to label and write a manifest.")
manifest_app = typer.Typer(no_args_is_help=True, help="Check and convert label manifests.")
app.add_typer(pool_app, name="pool")
app.add_typer(select_app, name="select")
app.add_typer(manifest_app, name="manifest")
