"""curation.review: the activead.review/v1 store and the selection rule (rejected out, approved first)."""

from __future__ import annotations

import json
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation import review as R
from curation.errors import ActiveADError, SelectionError


def _review(pool, decisions):
    r = R.new_review(pool)
    for i, (cid, dec) in enumerate(decisions):
        r = R.decide(r, cid, dec, note=f"note {i}", reviewer="tester", time=f"2026-12-16T15:00:{i:02d}Z")
    return r


def test_decide_write_read_round_trip_is_byte_identical(pool, tmp_path):
    ids = pool.clip_ids
    r = _review(pool, [(ids[2], "approve"), (ids[0], "reject"), (ids[1], "defer")])
    r = R.decide(r, ids[0], "reject", note="hidden pedestrian — ünïcode", reviewer="tester", time="2026-12-16T16:00:00Z")
    p = str(tmp_path / "r.json")
    R.write_review(p, r)
    back = R.read_review(p)
    assert back == r and R.review_json(back) == open(p, "rb").read()
    d = json.load(open(p))
    assert d["schema"] == "activead.review/v1" and d["pool"]["fingerprint"] == pool.fingerprint
    assert d["clips"][ids[0]] == {"decision": "reject", "note": "hidden pedestrian — ünïcode",
                                  "time": "2026-12-16T16:00:00Z", "reviewer": "tester"}
    assert list(d["clips"]) == [ids[2], ids[0], ids[1]]  # a changed decision keeps its place
    assert back.counts() == {"approve": 1, "reject": 1, "defer": 1}
    assert not [f for f in os.listdir(tmp_path) if ".tmp-" in f]


def test_reviewer_defaults_to_user(pool, monkeypatch):
    monkeypatch.setenv("USER", "data-lead")
    r = R.decide(R.new_review(pool), pool.clip_ids[0], "approve")
    d = r.clips[pool.clip_ids[0]]
    assert d.reviewer == "data-lead" and d.time.endswith("Z")


def test_plan_takes_approved_first_in_decision_order_and_drops_rejected(pool):
    ids = pool.clip_ids
    r = _review(pool, [(ids[3], "approve"), (ids[1], "reject"), (ids[0], "approve"), (ids[4], "defer")])
    plan = R.plan_review(r, ids, 4)
    assert plan.approved == [ids[3], ids[0]] and plan.rejected == [ids[1]] and plan.n_rest == 2
    seen = {}

    def run(exclude, n):
        from curation.select import random_selection

        seen["exclude"], seen["n"] = exclude, n
        return random_selection(pool, n, exclude, seed=0)

    sel, _ = R.apply_review(r, ids, 4, run)
    assert seen == {"exclude": [ids[3], ids[0], ids[1]], "n": 2}
    assert sel.ids[:2] == [ids[3], ids[0]] and ids[1] not in sel.ids and len(sel.ids) == 4


def test_decisions_on_labeled_clips_are_ignored_and_too_many_approved_is_an_error(pool):
    ids = pool.clip_ids
    r = _review(pool, [(ids[0], "approve"), (ids[1], "approve"), (ids[2], "reject")])
    plan = R.plan_review(r, ids[1:], 3)  # ids[0] is labeled already
    assert plan.approved == [ids[1]] and plan.rejected == [ids[2]] and plan.n_rest == 2
    with pytest.raises(SelectionError, match="r.json: field 'clips': 2 approved"):
        R.plan_review(r, ids, 1, path="r.json")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from(R.DECISIONS), min_size=6, max_size=6), st.integers(0, 6))
def test_plan_never_selects_a_rejected_clip_and_fills_the_budget(pool, decisions, n):
    ids = pool.clip_ids[:6]
    r = _review(pool, list(zip(ids, decisions, strict=True)))
    approved = [c for c, d in zip(ids, decisions, strict=True) if d == "approve"]
    rejected = {c for c, d in zip(ids, decisions, strict=True) if d == "reject"}
    if len(approved) > n:
        with pytest.raises(SelectionError):
            R.plan_review(r, ids, n)
        return
    plan = R.plan_review(r, ids, n)
    assert plan.approved == approved and set(plan.rejected) == rejected
    assert plan.n_rest == n - len(approved)
    assert not set(plan.exclude) - set(ids)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(schema="activead.review/v0"), "'schema'"),
    (lambda d: d["pool"].pop("fingerprint"), "'pool.fingerprint'"),
    (lambda d: d.update(clips=[]), "'clips'"),
    (lambda d: d["clips"][next(iter(d["clips"]))].update(decision="maybe"), ".decision'"),
    (lambda d: d["clips"][next(iter(d["clips"]))].update(time="yesterday"), ".time'"),
    (lambda d: d["clips"][next(iter(d["clips"]))].pop("reviewer"), ".reviewer'"),
    (lambda d: d["clips"][next(iter(d["clips"]))].update(note=3), ".note'"),
])
def test_a_tampered_review_is_one_line_naming_file_and_field(pool, tmp_path, edit, field):
    p = str(tmp_path / "r.json")
    R.write_review(p, _review(pool, [(pool.clip_ids[0], "approve")]))
    d = json.load(open(p))
    edit(d)
    open(p, "w").write(json.dumps(d))
    with pytest.raises(R.ReviewError) as e:
        R.read_review(p)
    msg = str(e.value)
    assert isinstance(e.value, ActiveADError) and "\n" not in msg
    assert msg.startswith(p) and field in msg


@pytest.mark.parametrize("blob", [b"{not json", b"\xff\xfe", b"[" * 100000, b"null"])
def test_garbage_is_one_line(tmp_path, blob):
    p = str(tmp_path / "r.json")
    open(p, "wb").write(blob)
    with pytest.raises(R.ReviewError) as e:
        R.read_review(p)
    assert "\n" not in str(e.value) and str(e.value).startswith(p)


def test_a_review_of_another_pool_is_refused_unless_forced(pool, tmp_path):
    p = str(tmp_path / "r.json")
    r = _review(pool, [(pool.clip_ids[0], "reject")])
    R.write_review(p, R.Review(source=r.source, fingerprint="0" * 64, clips={**r.clips, "not-a-clip": r.clips[pool.clip_ids[0]]}))
    with pytest.raises(R.ReviewError, match="field 'pool.fingerprint'.*--force"):
        R.load_review(p, pool)
    forced = R.load_review(p, pool, force=True)
    assert list(forced.clips) == [pool.clip_ids[0]]  # unknown ids dropped


def test_an_unknown_clip_with_the_right_fingerprint_is_refused(pool, tmp_path):
    p = str(tmp_path / "r.json")
    r = _review(pool, [(pool.clip_ids[0], "reject")])
    R.write_review(p, R.decide(r, "no-such-clip", "approve", reviewer="x"))
    with pytest.raises(R.ReviewError, match="field 'clips.no-such-clip'"):
        R.load_review(p, pool)


@pytest.mark.parametrize("text,needle", [
    ('{"decisions": ' + "9" * 5000 + "}", "Exceeds the limit"),   # used to name no file
    ("[" * 100_000, "maximum recursion depth"),
    ("{", "Expecting property name"),
])
def test_a_review_file_that_is_not_json_is_one_line_naming_it(tmp_path, text, needle):
    from curation.review import ReviewError, read_review
    p = tmp_path / "review.json"
    p.write_text(text)
    with pytest.raises(ReviewError) as e:
        read_review(str(p))
    assert str(e.value).startswith(f"{p}: not valid JSON") and needle in str(e.value) and "\n" not in str(e.value)
