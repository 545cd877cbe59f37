"""Manifests activead.manifest/v1: round trip, CSV twin, validation, fingerprint, reproduction."""

from __future__ import annotations

import csv
import json
import os
import shutil

import pytest

import curation
from curation.errors import ManifestError
from curation.manifest import (
    SCHEMA,
    csv_path,
    labeled_from,
    manifest_from_selection,
    read_manifest,
    verify_manifest,
    write_manifest,
)
from curation.outputs import save_outputs
from curation.pool import load_pool
from curation.select import activead_selection, coreset_selection, ego_diversity, random_selection
from tests.builder import random_outputs


@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version, progress=False)


def _outputs(pool, seed=0):
    return random_outputs(pool, seed)


def test_round_trip_and_csv_twin(pool, tmp_path):
    sel = ego_diversity(pool, 3, gamma=0.7, seed=5)
    m = manifest_from_selection(pool, sel, labeled=[], round=0)
    p = str(tmp_path / "m.json")
    write_manifest(p, m)
    back = read_manifest(p)
    assert back == m
    d = json.load(open(p))
    assert d["schema"] == SCHEMA and d["tool_version"] == curation.__version__
    assert d["pool"]["fingerprint"] == pool.fingerprint and d["pool"]["source"] == pool.source.to_dict()
    assert d["strategy"] == "ego_diversity" and d["params"]["gamma"] == 0.7 and d["seed"] == 5
    assert d["budget"] == 3 and d["labeled"] == [] and d["round"] == 0
    rec = d["selected"][0]
    assert set(rec) == {"id", "scene_name", "rank", "scores", "subset", "category", "avg_speed"}
    assert rec["id"] == sel.ids[0] and rec["rank"] == 1 and rec["scores"] is None
    assert rec["scene_name"] == pool.clips.at[sel.ids[0], "scene_name"]
    assert rec["avg_speed"] == pytest.approx(pool.clips.at[sel.ids[0], "avg_speed"])
    rows = list(csv.DictReader(open(tmp_path / "m.csv")))
    assert [r["id"] for r in rows] == sel.ids and rows[0]["rank"] == "1"
    # byte-identical when written again
    first = open(p, "rb").read()
    write_manifest(p, manifest_from_selection(pool, ego_diversity(pool, 3, gamma=0.7, seed=5)))
    assert open(p, "rb").read() == first
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_scores_recorded_for_activead(pool, tmp_path):
    o = _outputs(pool)
    op = str(tmp_path / "o.npz")
    save_outputs(op, o)
    sel = activead_selection(pool, o, 2)
    m = manifest_from_selection(pool, sel, outputs_path=op)
    assert m.outputs["path"] == os.path.abspath(op) and len(m.outputs["sha256"]) == 64
    s = m.selected[0]["scores"]
    assert set(s) == {"DE", "SC", "AU", "DE_norm", "SC_norm", "AU_norm", "score", "rank"} and s["rank"] == 1
    write_manifest(str(tmp_path / "a.json"), m)
    assert read_manifest(str(tmp_path / "a.json")) == m


@pytest.mark.parametrize("strategy", ["ego_diversity", "random", "activead", "coreset"])
def test_verify_reproduces(pool, tmp_path, strategy):
    o = _outputs(pool, seed=1)
    op = str(tmp_path / "o.npz")
    save_outputs(op, o)
    lab = pool.clip_ids[:1]
    sel = {"ego_diversity": lambda: ego_diversity(pool.with_tau_c(2), 3, gamma=0.2, labeled=lab, seed=1),
           "random": lambda: random_selection(pool, 3, labeled=lab, seed=9),
           "activead": lambda: activead_selection(pool, o, 3, labeled=lab, alpha=0.5, use=("DE", "SC")),
           "coreset": lambda: coreset_selection(pool, o, 3, labeled=lab, seed=4)}[strategy]()
    p0 = pool.with_tau_c(2) if strategy == "ego_diversity" else pool
    m = manifest_from_selection(p0, sel, labeled=lab, round=1, outputs_path=None if strategy in
                                ("ego_diversity", "random") else op)
    path = str(tmp_path / "m.json")
    write_manifest(path, m)
    ok, msg = verify_manifest(read_manifest(path))             # opens the pool from the manifest
    assert ok, msg
    # a tampered manifest is caught
    d = json.load(open(path))
    d["selected"][0]["id"], d["selected"][1]["id"] = d["selected"][1]["id"], d["selected"][0]["id"]
    json.dump(d, open(path, "w"))
    ok, msg = verify_manifest(read_manifest(path), pool)
    assert not ok and "position 1" in msg


def test_verify_detects_changed_outputs(pool, tmp_path):
    op = str(tmp_path / "o.npz")
    save_outputs(op, _outputs(pool))
    m = manifest_from_selection(pool, activead_selection(pool, op, 2), outputs_path=op)
    save_outputs(op, _outputs(pool, seed=7))
    ok, msg = verify_manifest(m, pool)
    assert not ok and "sha256" in msg


def test_split_manifest_fits_its_whole_pool(pool, dataset, tmp_path):
    root, version, _ = dataset
    train = load_pool(root, version, split="train", progress=False)
    m = manifest_from_selection(train, random_selection(train, 2, seed=0))
    path = str(tmp_path / "m.json")
    write_manifest(path, m)
    assert labeled_from(path, pool) == m.ids == labeled_from(path, train)


def test_fingerprint_refused_unless_forced(pool, dataset, tmp_path):
    other = pool.subset(pool.clip_ids[:-1])  # another pool: one clip fewer
    m = manifest_from_selection(other, random_selection(other, 2, seed=0))
    path = str(tmp_path / "m.json")
    write_manifest(path, m)
    with pytest.raises(ManifestError, match=r"m\.json: field 'pool.fingerprint'.*--force"):
        labeled_from(path, pool)
    assert labeled_from(path, pool, force=True) == m.ids
    assert labeled_from(path, other) == m.ids
    ok, msg = verify_manifest(m, pool)
    assert not ok and "fingerprint" in msg


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(schema="other/v9"), "field 'schema' is 'other/v9'"),
    (lambda d: d.pop("params"), "field 'params' is missing"),
    (lambda d: d["selected"][0].update(id=5), "field 'selected[0].id': expected str, got 5"),
    (lambda d: d["selected"][1].update(rank=7), "field 'selected[1].rank' is 7, expected 2"),
    (lambda d: d.update(strategy=""), "field 'strategy' is empty"),
    (lambda d: d["pool"].pop("fingerprint"), "field 'pool.fingerprint' is missing"),
    (lambda d: d.update(labeled=[d["selected"][0]["id"]]), "already labeled"),
    (lambda d: d.update(round=-1), "must be >= 0"),
    (lambda d: d["params"].update(n="x"), "field 'params.n': expected an int >= 0, got \"x\""),
    (lambda d: d["params"].update(tau_c="x"), "field 'params.tau_c': expected a number >= 0, got \"x\""),
    (lambda d: d.update(strategy="activead", params={"n": 2, "gamma": "x"}),
     "field 'params': params.gamma: expected float, got 'x'"),
    (lambda d: d.update(strategy="activead", params={"n": 2, "gamma": -1}), "field 'params': --gamma must be"),
])
def test_validation_names_file_field_value(pool, tmp_path, edit, message):
    path = str(tmp_path / "m.json")
    write_manifest(path, manifest_from_selection(pool, random_selection(pool, 2, seed=0)))
    d = json.load(open(path))
    edit(d)
    json.dump(d, open(path, "w"))
    with pytest.raises(ManifestError) as e:
        read_manifest(path)
    assert str(e.value).startswith(path) and message in str(e.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(ManifestError, match="not found"):
        read_manifest(str(tmp_path / "none.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ManifestError, match="malformed JSON at line 1"):
        read_manifest(str(bad))
    deep = tmp_path / "deep.json"  # nested past the parser's recursion limit: one line, no traceback
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ManifestError) as e:
        read_manifest(str(deep))
    assert str(e.value) == f"{deep}: malformed JSON: nested too deeply to read"
    nan = tmp_path / "nan.json"
    nan.write_text('{"schema": NaN}')
    with pytest.raises(ManifestError, match="non-standard JSON constant NaN"):
        read_manifest(str(nan))
    with pytest.raises(ManifestError, match="must not end in .csv"):
        csv_path(str(tmp_path / "x.csv"))


def test_verify_from_a_moved_copy_of_the_manifest(pool, tmp_path):
    m = manifest_from_selection(pool, random_selection(pool, 4, seed=3))
    a = str(tmp_path / "a.json")
    write_manifest(a, m)
    os.makedirs(tmp_path / "sub")
    shutil.copy(a, tmp_path / "sub" / "b.json")
    assert verify_manifest(read_manifest(str(tmp_path / "sub" / "b.json")))[0]


def test_unknown_strategy_reads_but_does_not_verify(pool, tmp_path):
    from curation.select import Selection

    m = manifest_from_selection(pool, Selection(ids=pool.clip_ids[:2], strategy="vaal", params={"n": 2}))
    path = str(tmp_path / "v.json")
    write_manifest(path, m)
    assert read_manifest(path).strategy == "vaal"
    ok, msg = verify_manifest(read_manifest(path), pool)
    assert not ok and "cannot be re-run" in msg


def test_vaal_manifest_with_embeddings_is_reported_not_re_runnable(pool, tmp_path):
    """A loop's VAAL round records label-free embeddings, but VAAL reads raw sensor rasters: verify
    says it cannot be re-run (a MISMATCH verdict), and does not escape as a selection error."""
    import numpy as np

    from curation.select import Selection

    np.save(tmp_path / "embeddings.npy", np.zeros((len(pool.clip_ids), 4), dtype=np.float32))
    sel = Selection(ids=pool.clip_ids[:2], strategy="vaal", params={"n": 2})
    m = manifest_from_selection(pool, sel, embeddings_path=str(tmp_path / "embeddings.npy"), base_dir=str(tmp_path))
    path = str(tmp_path / "v.json")
    write_manifest(path, m)
    ok, msg = verify_manifest(read_manifest(path), pool, path=path)
    assert not ok and msg == "cannot be re-run: strategy vaal needs sensors, which a manifest does not carry", msg


def test_a_folder_or_a_missing_file_given_as_a_manifest_is_named_for_what_it_is(tmp_path):
    from curation.manifest import read_manifest
    with pytest.raises(ManifestError, match=r": is a directory, not a manifest file$"):
        read_manifest(str(tmp_path))          # `--labeled /tmp` used to say "manifest file not found"
    with pytest.raises(ManifestError, match=r": manifest file not found$"):
        read_manifest(str(tmp_path / "none.json"))


def test_planted_embeddings_are_one_line_not_an_allocation(pool, tmp_path):
    """A manifest's embeddings file is read through curation.io.read_npy: a header that claims 4 GB
    in a few bytes, or an object array (a pickle), is a verdict naming the file, never an allocation,
    an unpickling or a MemoryError."""
    from curation.select import Selection
    from tests.builder import npy_header

    for descr, shape in (("<f4", (10**9, 1)), ("|O", (len(pool.clip_ids), 4))):
        emb = tmp_path / "embeddings.npy"
        emb.write_bytes(npy_header(shape, descr) + b"\0" * 64)
        sel = Selection(ids=pool.clip_ids[:2], strategy="activeft", params={"n": 2})
        m = manifest_from_selection(pool, sel, embeddings_path=str(emb), base_dir=str(tmp_path))
        path = str(tmp_path / "a.json")
        write_manifest(path, m)
        try:
            ok, msg = verify_manifest(read_manifest(path), pool, path=path)
        except ManifestError as e:
            ok, msg = False, str(e)
        assert not ok and "embeddings.npy: the clip embeddings file" in msg and "\n" not in msg, msg
        assert ("claims shape (1000000000, 1)" if descr == "<f4" else "dtype object") in msg, msg
