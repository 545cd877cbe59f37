"""curation.workspace: what the home page lists (rounds, manifests, reviews), unreadable files skipped."""

from __future__ import annotations

import json

from curation import review as R
from curation import workspace as W
from curation.manifest import manifest_from_selection, write_manifest
from curation.select import random_selection


def test_scan_lists_rounds_manifests_and_reviews(pool, tmp_path, monkeypatch):
    monkeypatch.setenv("ACTIVEAD_HOME", str(tmp_path / "home"))
    app = W.app_dir()
    sel = random_selection(pool, 2, seed=0)
    write_manifest(str(app / "rounds" / "k1" / "round0.json"), manifest_from_selection(pool, sel, round=0))
    (app / "rounds" / "k1" / "outputs.npz").write_bytes(b"x")
    rp = W.default_review_path(pool)
    R.write_review(rp, R.decide(R.decide(R.new_review(pool), pool.clip_ids[0], "reject", reviewer="a"),
                                pool.clip_ids[1], "approve", reviewer="a"))
    sel2 = random_selection(pool, 1, labeled=sel.ids, seed=1)
    write_manifest(str(tmp_path / "work" / "m1.json"),
                   manifest_from_selection(pool, sel2, sel.ids, round=1, review_path=rp))
    (tmp_path / "work" / "junk.json").write_text("{not json")
    (tmp_path / "work" / "other.json").write_text(json.dumps({"schema": "something/else"}))
    (app / "reviews" / "bad.json").write_text(json.dumps({"schema": "activead.review/v1"}))

    ws = W.scan(manifest_dirs=[tmp_path / "work"])
    assert [(r.round, r.labeled, r.strategy) for r in ws.rounds] == [(0, 2, sel.strategy)]
    assert ws.rounds[0].outputs.endswith("outputs.npz") and ws.rounds[0].checkpoint is None
    assert [(m.round, m.selected, m.review) for m in ws.manifests] == [(1, 1, rp)]
    assert [(r.path, r.approve, r.reject, r.defer) for r in ws.reviews] == [(rp, 1, 1, 0)]
    assert rp.startswith(str(app / "reviews")) and pool.fingerprint[:16] in rp


def test_scan_of_an_empty_home_is_empty(tmp_path):
    ws = W.scan(home=tmp_path / "nothing")
    assert ws.rounds == [] and ws.manifests == [] and ws.reviews == []


def test_the_home_page_lists_the_manifests_the_notebooks_export(pool, tmp_path, monkeypatch):
    """The notebooks write under the exports folder ($ACTIVEAD_HOME/exports, or $ACTIVEAD_EXPORTS);
    the default scan lists what they wrote there."""
    from curation.viz.exports import export_path

    monkeypatch.setenv("ACTIVEAD_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("ACTIVEAD_EXPORTS", raising=False)
    assert W.exports_dir() == str(tmp_path / "home" / "exports")
    path = export_path("labels.json", anywhere=False)
    write_manifest(path, manifest_from_selection(pool, random_selection(pool, 2, seed=0)))
    assert [m.path for m in W.scan().manifests] == [path]
    monkeypatch.setenv("ACTIVEAD_EXPORTS", str(tmp_path / "elsewhere"))
    assert W.scan().manifests == []
