"""`activead` command line. Domain errors print as one line (exit 2), never as a traceback."""

from __future__ import annotations

import sys

from curation.cli import pool_cmds  # noqa: F401  (registers commands)
from curation.cli.app import app
from curation.errors import ActiveADError, exit_one_line

for _mod in ("sim_cmds", "select_cmds", "planner_cmds", "loop_cmds", "app_cmds", "similar_cmds", "export_cmds"):
    try:
        __import__(f"curation.cli.{_mod}")
    except ModuleNotFoundError as _e:  # a command module that is not part of this build yet
        if _e.name != f"curation.cli.{_mod}":
            raise


def _click_error(e: BaseException) -> tuple[str, int] | None:
    """A click/typer usage error (a missing option, a value out of range, no such command) as one
    line and its exit code; None for any other exception. Duck-typed: typer vendors click from 0.17
    on, so the classes live in ``typer._click`` or in ``click`` depending on the version."""
    if not (hasattr(e, "format_message") and hasattr(e, "exit_code")):
        return None
    ctx = getattr(e, "ctx", None)
    if type(e).__name__ == "NoArgsIsHelpError" and ctx is not None:  # `activead` alone: the help
        return ctx.get_help(), int(e.exit_code)
    where = ctx.command_path if ctx is not None else "activead"
    msg = " ".join(str(e.format_message()).split())
    hint = f" (see '{where} --help')" if ctx is not None else ""
    return f"{where}: error: {msg}{hint}", int(e.exit_code)


def main() -> None:
    """Run the CLI. Domain errors and usage errors (a missing option, a value out of range) print as
    one line on stderr (exit 2, never a traceback or a box); ``typer.Exit(code)`` exits with its code."""
    import typer

    try:
        rv = app(prog_name="activead", standalone_mode=False)
    except typer.Abort:
        print("activead: aborted", file=sys.stderr)
        sys.exit(1)
    except (ActiveADError, ValueError, FileNotFoundError) as e:
        exit_one_line("activead", e)
    except Exception as e:
        usage = _click_error(e)
        if usage is None:
            raise
        print(usage[0], file=sys.stderr)
        sys.exit(usage[1])
    if isinstance(rv, int) and not isinstance(rv, bool):  # typer.Exit(code) in non-standalone mode
        sys.exit(rv)
