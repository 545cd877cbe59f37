"""Process checks for the tests that kill things (/proc only, Linux)."""

from __future__ import annotations

import os


def _stat_fields(pid) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (state first), None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    fields = _stat_fields(pid)
    return fields is not None and fields[0] != "Z"


def children(pid: int) -> set[int]:
    """The live processes whose parent is ``pid``."""
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            fields = _stat_fields(d)
            if fields is not None and int(fields[1]) == pid and fields[0] != "Z":
                out.add(int(d))
    return out
