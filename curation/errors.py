"""Domain errors. Every error a user can cause names the file, the record and the field."""

from __future__ import annotations


class ActiveADError(Exception):
    """Base of all errors that the CLI reports as one line, without a traceback."""


class PoolError(ActiveADError):
    """A pool source is missing, malformed or inconsistent.

    ``path`` is the file, ``token`` the record, ``field`` the field (each may be None).
    """

    def __init__(self, message: str, *, path: str | None = None, token: str | None = None,
                 field: str | None = None):
        self.path, self.token, self.field = path, token, field
        where = []
        if path is not None:
            where.append(str(path))
        if token is not None:
            where.append(f"record {token}")
        if field is not None:
            where.append(f"field '{field}'")
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class SelectionError(ActiveADError):
    """A selection request that cannot be satisfied (budget, parameters, exhausted pool)."""


class MissingInputError(SelectionError):
    """A strategy was run without an input it needs (``what``: outputs, sensors, embeddings)."""

    def __init__(self, message: str, *, what: str):
        self.what = what
        super().__init__(message)


class ManifestError(ActiveADError):
    """A manifest file that is malformed or does not belong to the pool."""


class OutputsError(ActiveADError):
    """A PlannerOutputs file or object that violates the contract; names the key and index."""


class LabelAccessError(ActiveADError):
    """Labels of a clip were asked for before the Oracle revealed them."""


def exit_one_line(prog: str, error) -> None:
    """Print ``<prog>: error: <error>`` as one line on stderr and exit 2 (the CLI's and the scripts' way)."""
    import sys
    print(f"{prog}: error: {error}", file=sys.stderr)
    sys.exit(2)


def run_script(main, prog: str):
    """Run a script's ``main()``: a domain error (or a missing file) is :func:`exit_one_line`;
    otherwise exit with main's return value (None: 0). A reader that closed the pipe (``| head``)
    ends it quietly with exit 1, as the CLI does. For the ``bench/`` scripts."""
    import os
    import sys
    try:
        rv = main()
    except (ActiveADError, FileNotFoundError) as e:
        exit_one_line(prog, e)
    except BrokenPipeError:
        # Python's own recipe: stdout's last flush at exit would raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)
    sys.exit(rv if isinstance(rv, int) and not isinstance(rv, bool) else 0)
