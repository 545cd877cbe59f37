"""Where a notebook served as an app may write: under one exports folder, never through a symlink.

A browser drives the app, so a path typed into a notebook's "write to" box is untrusted. Under
``marimo run`` (``activead app`` or by hand) :func:`export_path` maps it into the exports folder
(``$ACTIVEAD_EXPORTS``, default ``<ACTIVEAD_HOME>/exports``): a relative name, or an absolute one
inside that folder; ``..`` that leaves it, a symlink at any part of the path below it and a directory
at the target are refused with one line. ``activead app --allow-write-anywhere`` sets
``$ACTIVEAD_ALLOW_WRITE_ANYWHERE=1``: any path then, still never a symlink at the target. Run as a
script (``python notebooks/export_manifest.py --out M.json``) the user's own ``--out`` is taken as the
CLI takes it.
"""

from __future__ import annotations

import os
import stat

from curation.errors import ActiveADError
from curation.workspace import exports_dir  # the folder is the workspace's

ANYWHERE_ENV = "ACTIVEAD_ALLOW_WRITE_ANYWHERE"


class ExportPathError(ActiveADError):
    """A notebook write path outside the exports folder, through a symlink, or not a file name."""


def write_anywhere() -> bool:
    return os.environ.get(ANYWHERE_ENV, "") not in ("", "0")


def _is_link(p: str) -> bool:
    try:
        return stat.S_ISLNK(os.lstat(p).st_mode)
    except FileNotFoundError:
        return False


def _check_leaf(requested: str, p: str) -> None:
    if _is_link(p):
        raise ExportPathError(f"write to '{requested}': {p} is a symlink; symlinks are never followed")
    if os.path.isdir(p):
        raise ExportPathError(f"write to '{requested}': {p} is a directory; name a file")


def export_path(requested: str, extra_suffixes: tuple[str, ...] = (), *, root: str | None = None,
                anywhere: bool | None = None) -> str:
    """The absolute path a notebook may write for ``requested`` (the box's text).

    ``extra_suffixes``: sibling files the write also makes (a manifest's ``.csv`` twin), checked the
    same way. Confined mode creates the missing folders below the exports folder."""
    text = str(requested).strip()
    if not text or "\x00" in text:
        raise ExportPathError(f"write to {requested!r}: give a file name")
    anywhere = write_anywhere() if anywhere is None else anywhere
    if anywhere:
        p = os.path.abspath(os.path.expanduser(text))
    else:
        base = os.path.realpath(root or exports_dir())
        rel = os.path.relpath(os.path.normpath(text), base) if os.path.isabs(text) else os.path.normpath(text)
        parts = rel.split(os.sep)
        if rel in (".", "") or parts[0] == ".." or os.path.isabs(rel):
            raise ExportPathError(f"write to '{requested}': outside the exports folder {base} "
                                  f"(activead app --allow-write-anywhere lifts this)")
        os.makedirs(base, exist_ok=True)
        cur = base
        for part in parts[:-1]:  # every folder below the exports folder: real, never a symlink
            cur = os.path.join(cur, part)
            if _is_link(cur):
                raise ExportPathError(f"write to '{requested}': {cur} is a symlink; symlinks are never followed")
            if not os.path.isdir(cur):
                try:
                    os.mkdir(cur, 0o755)
                except OSError as e:
                    raise ExportPathError(f"write to '{requested}': cannot create {cur} "
                                          f"({e.strerror or type(e).__name__})") from None
        p = os.path.join(base, rel)
    _check_leaf(requested, p)
    stem = os.path.splitext(p)[0]
    for suf in extra_suffixes:
        _check_leaf(requested, stem + suf)
    return p


def notebook_target(as_app: bool, requested: str, extra_suffixes: tuple[str, ...] = ()) -> str:
    """A notebook's write path: :func:`export_path` when served as an app (a browser typed it), the
    user's own path when run as a script."""
    return export_path(requested, extra_suffixes) if as_app else str(requested)


def write_from_notebook(as_app: bool, requested: str, write, extra_suffixes: tuple[str, ...] = (".csv",)):
    """``write(target)`` at :func:`notebook_target`'s path. Returns (target, None), or, served as an
    app, (None, the one-line reason) when the path is refused or the write fails, for the page to
    show; run as a script the error propagates (the CLI's one line)."""
    try:
        target = notebook_target(as_app, requested, extra_suffixes)
        write(target)
        return target, None
    except ActiveADError as e:
        if not as_app:
            raise
        return None, str(e)


def outcome(mo, written: str | None, problem: str | None):
    """The page's line about a notebook write: plain text (a path is never markdown)."""
    if problem:
        return mo.callout(mo.plain_text(f"not written: {problem}"), kind="danger")
    return mo.plain_text(f"wrote {written}") if written else None
