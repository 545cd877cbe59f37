"""What has been done so far: the planner rounds, manifests and reviews the app (and loop runs) wrote.

Folders under ``$ACTIVEAD_HOME/app`` (see :func:`curation.pool.default.activead_home`):
``rounds/<key>/`` (the app's first round: round0.json, outputs.npz, model.ckpt) and ``reviews/``
(one ``activead.review/v1`` file per pool, :func:`default_review_path`); the notebooks' manifests go
to the exports folder (:func:`exports_dir`, ``$ACTIVEAD_HOME/exports``). Everything here reads;
nothing writes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from curation.errors import ActiveADError

MAX_SCAN = 200  # files looked at per folder, newest first


def app_dir() -> Path:
    """``$ACTIVEAD_HOME/app``."""
    from curation.pool.default import activead_home

    return activead_home() / "app"


def default_review_path(pool) -> str:
    """The review file of ``pool`` the app reads and writes: ``app/reviews/review-<fingerprint[:16]>.json``."""
    return str(app_dir() / "reviews" / f"review-{pool.fingerprint[:16]}.json")


EXPORTS_ENV = "ACTIVEAD_EXPORTS"


def exports_dir() -> str:
    """The folder the app's notebooks write manifests under (absolute; not created here):
    ``$ACTIVEAD_EXPORTS``, else ``$ACTIVEAD_HOME/exports``."""
    d = os.environ.get(EXPORTS_ENV)
    if not d:
        from curation.pool.default import activead_home

        d = os.path.join(str(activead_home()), "exports")
    return os.path.abspath(os.path.expanduser(d))


@dataclass(frozen=True)
class RoundEntry:
    """A trained planner round: its manifest (the labeled clips), the clips labeled after it, the
    outputs and checkpoint beside it, and its validation metrics (L2 m, collision %) when evaluated."""

    manifest: str
    strategy: str
    round: int
    labeled: int
    outputs: str | None
    checkpoint: str | None
    l2_avg: float | None = None
    collision_avg: float | None = None


@dataclass(frozen=True)
class ManifestEntry:
    path: str
    strategy: str
    round: int
    selected: int
    review: str | None
    mtime: float


@dataclass(frozen=True)
class ReviewEntry:
    path: str
    fingerprint: str
    approve: int
    reject: int
    defer: int
    mtime: float


@dataclass(frozen=True)
class Workspace:
    rounds: list[RoundEntry]
    manifests: list[ManifestEntry]
    reviews: list[ReviewEntry]


def _json_files(d: str) -> list[str]:
    try:
        names = [os.path.join(d, n) for n in os.listdir(d) if n.endswith(".json") and not n.startswith(".")]
    except OSError:
        return []
    files = [p for p in names if os.path.isfile(p)]
    return sorted(files, key=lambda p: os.path.getmtime(p), reverse=True)[:MAX_SCAN]


def _schema(path: str) -> str | None:
    """The ``schema`` of a small JSON file, None if it has none or is not JSON."""
    try:
        if os.path.getsize(path) > 64 << 20:
            return None
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError, RecursionError):
        return None
    return d.get("schema") if isinstance(d, dict) and isinstance(d.get("schema"), str) else None


def _beside(d: str, *names: str) -> str | None:
    return next((os.path.join(d, n) for n in names if os.path.exists(os.path.join(d, n))), None)


def _rounds_of_run(run: str) -> list[RoundEntry]:
    """The rounds of a loop run folder (``rounds/NN/state.json``)."""
    out = []
    rdir = os.path.join(run, "rounds")
    for name in sorted(os.listdir(rdir)) if os.path.isdir(rdir) else []:
        st = os.path.join(rdir, name, "state.json")
        try:
            with open(st, encoding="utf-8") as f:
                s = json.load(f)
            m = s.get("metrics") or {}
            out.append(RoundEntry(manifest=_beside(os.path.join(rdir, name), "manifest.json") or st,
                                  strategy=str(s.get("strategy", run)), round=int(s["round"]),
                                  labeled=len(s.get("labeled", [])), outputs=None,
                                  checkpoint=_beside(os.path.join(rdir, name), "planner.ckpt"),
                                  l2_avg=(m.get("L2") or {}).get("avg"),
                                  collision_avg=(m.get("collision") or {}).get("avg")))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def scan(home: Path | None = None, manifest_dirs=(), runs=()) -> Workspace:
    """The rounds and reviews under ``home`` (default :func:`app_dir`), the manifests in the exports
    folder (:func:`exports_dir`, when ``home`` is the default) and in ``manifest_dirs``, and the
    rounds of the loop run folders ``runs``; unreadable files are skipped."""
    from curation.manifest import read_manifest
    from curation.review import read_review

    exports = [exports_dir()] if home is None else []
    home = Path(home) if home is not None else app_dir()
    rounds = []
    rdir = home / "rounds"
    for key in sorted(os.listdir(rdir)) if rdir.is_dir() else []:
        d = str(rdir / key)
        mp = os.path.join(d, "round0.json")
        try:
            m = read_manifest(mp)
        except ActiveADError:
            continue
        rounds.append(RoundEntry(manifest=mp, strategy=m.strategy, round=m.round, labeled=len(m.labeled_after),
                                 outputs=_beside(d, "outputs.npz"), checkpoint=_beside(d, "model.ckpt")))
    for run in runs:
        rounds.extend(_rounds_of_run(str(run)))
    manifests, seen = [], set()
    for d in [*exports, *map(str, manifest_dirs)]:
        for p in _json_files(d):
            if os.path.realpath(p) in seen or _schema(p) != "activead.manifest/v1":
                continue
            seen.add(os.path.realpath(p))
            try:
                m = read_manifest(p)
            except ActiveADError:
                continue
            manifests.append(ManifestEntry(path=p, strategy=m.strategy, round=m.round, selected=len(m.selected),
                                           review=(m.review or {}).get("path"), mtime=os.path.getmtime(p)))
    reviews = []
    for p in _json_files(str(home / "reviews")):
        try:
            r = read_review(p)
        except ActiveADError:
            continue
        c = r.counts()
        reviews.append(ReviewEntry(path=p, fingerprint=r.fingerprint, approve=c["approve"], reject=c["reject"],
                                   defer=c["defer"], mtime=os.path.getmtime(p)))
    return Workspace(rounds=rounds, manifests=manifests, reviews=reviews)
