"""Review decisions (``activead.review/v1``, specified here; DESIGN.md §9 has the use case that reads
them) and the rule that selection follows them.

A review is JSON, written atomically::

    {"schema": "activead.review/v1", "pool": {"source": {...}, "fingerprint": "..."},
     "clips": {clip_id: {"decision": "approve"|"reject"|"defer", "note": str, "time": ISO-8601 UTC,
                         "reviewer": str}}}

Selection with a review (:func:`plan_review`, :func:`apply_review`): rejected clips leave the
candidates; approved clips are taken first (in the order they were decided) and count in the budget;
the rest of the budget goes to the strategy, which runs with the approved and rejected clips excluded.
Deferred clips are candidates like any other. The manifest records ``review: {"path", "sha256"}``.

Everything here is pure (a :class:`Review` is frozen; :func:`decide` returns a new one) except
:func:`read_review` and :func:`write_review`.
"""

from __future__ import annotations

import datetime as _dt
import getpass
import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

from curation.errors import ActiveADError, SelectionError
from curation.io import input_file

SCHEMA = "activead.review/v1"
DECISIONS = ("approve", "reject", "defer")
MAX_BYTES = 64 << 20  # a review larger than this is not a review


class ReviewError(ActiveADError):
    """A review file that is malformed, tampered with or made on another pool; names file and field."""


@dataclass(frozen=True)
class Decision:
    """One clip's decision: ``decision`` ∈ :data:`DECISIONS`, a free-text ``note``, ``time`` (ISO-8601
    UTC, seconds) and ``reviewer`` (``$USER`` by default)."""

    decision: str
    note: str = ""
    time: str = ""
    reviewer: str = ""

    def __post_init__(self):
        if self.decision not in DECISIONS:
            raise ReviewError(f"decision '{self.decision}' is not one of {', '.join(DECISIONS)}")


@dataclass(frozen=True)
class Review:
    """The decisions on one pool: its ``source`` dict and ``fingerprint``, and ``clips`` (clip id →
    :class:`Decision`, in the order they were first decided)."""

    source: dict
    fingerprint: str
    clips: Mapping[str, Decision] = field(default_factory=dict)
    schema: str = SCHEMA

    def ids(self, decision: str) -> list[str]:
        """Clip ids with ``decision``, ordered by decision time, ties by clip id."""
        hits = [(d.time, cid) for cid, d in self.clips.items() if d.decision == decision]
        return [cid for _, cid in sorted(hits)]

    @property
    def approved(self) -> list[str]:
        return self.ids("approve")

    @property
    def rejected(self) -> list[str]:
        return self.ids("reject")

    def counts(self) -> dict[str, int]:
        """Clips per decision, every decision present (0 when none)."""
        out = dict.fromkeys(DECISIONS, 0)
        for d in self.clips.values():
            out[d.decision] += 1
        return out

    def to_dict(self) -> dict:
        return {"schema": self.schema, "pool": {"source": dict(self.source), "fingerprint": self.fingerprint},
                "clips": {cid: {"decision": d.decision, "note": d.note, "time": d.time, "reviewer": d.reviewer}
                          for cid, d in self.clips.items()}}


def now_utc() -> str:
    """The current time as ISO-8601 UTC with seconds, e.g. ``2026-12-16T15:20:00Z``."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def current_reviewer() -> str:
    """``$USER`` (else the login name, else "unknown")."""
    user = os.environ.get("USER")
    if user:
        return user
    try:
        return getpass.getuser()
    except Exception:
        return "unknown"


def new_review(pool) -> Review:
    """An empty review of ``pool`` (its source and fingerprint)."""
    return Review(source=pool.source.to_dict(), fingerprint=pool.fingerprint, clips={})


def decide(review: Review, clip_id: str, decision: str, note: str = "", reviewer: str | None = None,
           time: str | None = None) -> Review:
    """A new Review with ``clip_id``'s decision set (replacing an earlier one, keeping its place);
    ``reviewer`` defaults to :func:`current_reviewer`, ``time`` to :func:`now_utc`."""
    d = Decision(decision=decision, note=str(note or ""), time=time or now_utc(),
                 reviewer=reviewer if reviewer is not None else current_reviewer())
    return replace(review, clips={**review.clips, str(clip_id): d})


def undecide(review: Review, clip_id: str) -> Review:
    """A new Review without ``clip_id``'s decision."""
    return replace(review, clips={k: v for k, v in review.clips.items() if k != str(clip_id)})


# --------------------------------------------------------------------------- IO
def review_json(review: Review) -> bytes:
    """The review as UTF-8 JSON (indent 1, no NaN), byte-identical for equal reviews."""
    return (json.dumps(review.to_dict(), indent=1, ensure_ascii=False, allow_nan=False) + "\n").encode()


def write_review(path: str, review: Review) -> str:
    """Write ``review`` to ``path`` atomically (:func:`curation.io.atomic_write_bytes`); returns the path."""
    from curation.io import atomic_write_bytes

    atomic_write_bytes(path, review_json(review))
    return path


def _field(path: str, name: str, why: str, value=None) -> ReviewError:
    shown = "" if value is None else f" (got {json.dumps(value, ensure_ascii=False, default=str)[:60]})"
    return ReviewError(f"{path}: field '{name}' {why}{shown}")


def _str(d: dict, key: str, path: str, where: str, allow_empty: bool = True) -> str:
    if key not in d:
        raise _field(path, where + key, "is missing")
    v = d[key]
    if not isinstance(v, str) or (not allow_empty and not v):
        raise _field(path, where + key, "must be a non-empty string" if not allow_empty else "must be a string", v)
    return v


def _valid_time(s: str) -> bool:
    try:
        _dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
        return True
    except ValueError:
        return False


def review_from_dict(d, path: str = "<review>") -> Review:
    """Validate a parsed review; any error names ``path`` and the field (one line)."""
    if not isinstance(d, dict):
        raise ReviewError(f"{path}: expected a JSON object at the top level")
    schema = _str(d, "schema", path, "")
    if schema != SCHEMA:
        raise _field(path, "schema", f"is not '{SCHEMA}'", schema)
    pool = d.get("pool")
    if not isinstance(pool, dict):
        raise _field(path, "pool", "must be an object with 'source' and 'fingerprint'", pool)
    src = pool.get("source")
    if not isinstance(src, dict):
        raise _field(path, "pool.source", "must be an object", src)
    fp = _str(pool, "fingerprint", path, "pool.", allow_empty=False)
    clips = d.get("clips")
    if not isinstance(clips, dict):
        raise _field(path, "clips", "must be an object {clip_id: decision}", clips)
    out = {}
    for cid, rec in clips.items():
        w = f"clips.{cid}."
        if not cid:
            raise _field(path, "clips", "has an empty clip id")
        if not isinstance(rec, dict):
            raise _field(path, f"clips.{cid}", "must be an object", rec)
        dec = _str(rec, "decision", path, w)
        if dec not in DECISIONS:
            raise _field(path, w + "decision", f"must be one of {', '.join(DECISIONS)}", dec)
        t = _str(rec, "time", path, w, allow_empty=False)
        if not _valid_time(t):
            raise _field(path, w + "time", "is not an ISO-8601 time", t)
        out[cid] = Decision(decision=dec, note=_str(rec, "note", path, w), time=t,
                            reviewer=_str(rec, "reviewer", path, w))
    return Review(source=src, fingerprint=fp, clips=out, schema=schema)


def read_review(path: str) -> Review:
    """Read and validate a review file (bounded size, plain JSON: nothing in it can run)."""
    input_file(path, ReviewError, "review file")
    if os.path.getsize(path) > MAX_BYTES:
        raise ReviewError(f"{path}: {os.path.getsize(path)} bytes is too large for a review")
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (ValueError, RecursionError) as e:  # malformed, not UTF-8, nested too deep, an integer too long
        raise ReviewError(f"{path}: not valid JSON ({(str(e).splitlines() or [type(e).__name__])[0][:80]})") from None
    return review_from_dict(d, path)


def review_record(path: str) -> dict:
    """``{"path", "sha256"}`` of a review file, as the manifest records it."""
    from curation.manifest import file_sha256

    return {"path": os.path.abspath(path), "sha256": file_sha256(path)}


def check_pool(review: Review, pool, force: bool = False, path: str = "<review>") -> None:
    """Refuse a review made on another pool (fingerprint mismatch) unless ``force``; refuse clip ids
    the pool lacks unless ``force`` (then :func:`for_pool` drops them)."""
    if review.fingerprint != pool.fingerprint and not force:
        raise ReviewError(f"{path}: field 'pool.fingerprint' is {review.fingerprint[:12]}…, but this pool's is "
                          f"{pool.fingerprint[:12]}… (a review of another pool; --force to use it anyway)")
    if not force:
        known = set(pool.clips.index)
        bad = next((c for c in review.clips if c not in known), None)
        if bad is not None:
            raise ReviewError(f"{path}: field 'clips.{bad}': not a clip of this pool ({len(pool)} clips)")


def for_pool(review: Review, pool) -> Review:
    """The review restricted to ``pool``'s clips."""
    known = set(pool.clips.index)
    return replace(review, clips={k: v for k, v in review.clips.items() if k in known})


def load_review(path: str, pool, force: bool = False) -> Review:
    """Read ``path``, check it against ``pool`` (:func:`check_pool`) and restrict it to the pool."""
    r = read_review(path)
    check_pool(r, pool, force, path)
    return for_pool(r, pool)


def open_or_new(path: str, pool, force: bool = False) -> Review:
    """The review at ``path`` (checked against ``pool``), or an empty one when the file does not exist."""
    return load_review(path, pool, force) if os.path.exists(path) else new_review(pool)


# --------------------------------------------------------------------------- the rule
@dataclass(frozen=True)
class ReviewPlan:
    """What a review does to one selection of ``n`` clips: ``approved`` (taken first, in this order),
    ``rejected`` (never selected), ``n_rest`` (the budget left to the strategy)."""

    approved: list[str]
    rejected: list[str]
    n: int
    n_rest: int

    @property
    def exclude(self) -> list[str]:
        """Clips the strategy must not pick: the approved (already taken) and the rejected."""
        return [*self.approved, *self.rejected]


def plan_review(review: Review | None, candidates: Sequence[str], n: int, path: str = "<review>") -> ReviewPlan:
    """Apply ``review`` to the ``candidates`` (unlabeled clip ids) for a budget of ``n`` clips.

    Approved clips among the candidates are taken first (decision order) and count in ``n``; rejected
    ones leave the candidates; decisions on clips that are not candidates (already labeled) are
    ignored. More approved candidates than ``n`` is an error (raise the budget or defer some).
    """
    if review is None:
        return ReviewPlan(approved=[], rejected=[], n=int(n), n_rest=int(n))
    cand = set(map(str, candidates))
    approved = [c for c in review.approved if c in cand]
    rejected = [c for c in review.rejected if c in cand]
    if len(approved) > n:
        raise SelectionError(f"{path}: field 'clips': {len(approved)} approved candidate clips exceed the "
                             f"budget of {n} (raise the budget or defer some)")
    return ReviewPlan(approved=approved, rejected=rejected, n=int(n), n_rest=int(n) - len(approved))


def merge_selection(plan: ReviewPlan, selection):
    """The Selection of the review: ``plan.approved`` then ``selection``'s ids (made with
    ``plan.exclude`` excluded and ``plan.n_rest`` clips); strategy, params and scores are the strategy's."""
    from curation.select import Selection

    ids = [*plan.approved, *selection.ids]
    return Selection(ids=ids, strategy=selection.strategy, params=dict(selection.params),
                     allocation=selection.allocation, scores=selection.scores)


def apply_review(review: Review | None, candidates: Sequence[str], n: int,
                 run: Callable[[list[str], int], object], path: str = "<review>"):
    """Select ``n`` clips under ``review``: ``run(exclude, n_rest)`` runs the strategy with the
    ``exclude`` clip ids added to the labeled ones and ``n_rest`` clips; returns (Selection, plan)."""
    plan = plan_review(review, candidates, n, path)
    if review is None:
        return run([], n), plan
    return merge_selection(plan, run(plan.exclude, plan.n_rest)), plan


def rerun_reviewed(record: dict, pool, labeled: Sequence[str], n: int, run: Callable[[list[str], int], object]):
    """Re-run a manifest's selection under the review it records (``{"path", "sha256"}``): the file
    must still hash to ``sha256``; returns the Selection of :func:`apply_review`."""
    from curation.manifest import file_sha256
    from curation.select.selection import candidate_ids

    path = record["path"]
    if not os.path.isfile(path):
        raise ReviewError(f"{path}: review file not found (field 'review.path' of the manifest)")
    if file_sha256(path) != record["sha256"]:
        raise ReviewError(f"{path}: changed since the manifest was written (field 'review.sha256' differs)")
    review = for_pool(read_review(path), pool)
    return apply_review(review, candidate_ids(pool, labeled), n, run, path)[0]
