"""The loop's and curate's manifests verify: each round keeps the outputs (or embeddings) its
selection read, `activead manifest verify` re-runs it, and a tampered round fails."""

from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np
import pytest

from curation.cli import main
from curation.loop import LoopConfig, curate, run_loop
from curation.manifest import read_manifest, verify_manifest
from curation.pool import load_pool
from tests.builder import VERSION, build_dataset
from tests.integration.test_loop import bev_inputs

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("verifypool"))
    build_dataset(root, extra_scenes=34)
    return load_pool(root, VERSION)


def ego_mlp():
    from model.reference import EgoMLP
    return EgoMLP(epochs=10)


def verify_cli(*paths, capsys, monkeypatch) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["activead", "manifest", "verify", *paths])
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out + out.err


def test_activead_rounds_verify_and_a_tampered_one_fails(pool, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    run_loop(pool, ego_mlp(), LoopConfig("activead", schedule=(0.2, 0.4, 0.6), seed=1, planner="ego-mlp"),
             str(run), progress=False)
    paths = [str(run / "rounds" / r / "manifest.json") for r in ("00", "01")]
    for p in paths:
        m = read_manifest(p)
        assert m.strategy == "activead" and m.step == "query" and m.outputs["path"] == "outputs.npz"
        code, out = verify_cli(p, capsys=capsys, monkeypatch=monkeypatch)
        assert code == 0 and out.startswith("OK"), out
    # both rounds in one call: one line each, naming its file, the pool opened once for both
    import curation.pool as pool_module
    opened = []
    real = pool_module.open_source
    monkeypatch.setattr(pool_module, "open_source", lambda *a, **k: opened.append(a) or real(*a, **k))
    code, out = verify_cli(*paths, capsys=capsys, monkeypatch=monkeypatch)
    lines = out.splitlines()
    assert code == 0 and len(opened) == 1, out
    assert [ln.split(": ")[:2] for ln in lines[:2]] == [["OK", p] for p in paths]
    assert lines[2] == "2 of 2 manifests verified"
    monkeypatch.setattr(pool_module, "open_source", real)
    # a manifest whose pool is gone is an ERROR line; the others are still checked; exit 2
    gone = tmp_path / "gone.json"
    d = json.load(open(paths[1]))
    d["pool"]["source"]["dataroot"] = str(tmp_path / "no-such-pool")
    gone.write_text(json.dumps(d))
    code, out = verify_cli(str(gone), paths[0], capsys=capsys, monkeypatch=monkeypatch)
    lines = out.splitlines()
    assert code == 2 and lines[0].startswith(f"ERROR: {gone}: ") and lines[1].startswith(f"OK: {paths[0]}: "), out
    assert lines[2] == "1 of 2 manifests verified, 1 could not be checked"
    # a file that is not a manifest stops the call before any re-run: one line naming it, exit 2
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    code, out = verify_cli(paths[0], str(bad), capsys=capsys, monkeypatch=monkeypatch)
    assert code == 2 and str(bad) in out and "OK" not in out and len(out.strip().splitlines()) == 1, out
    # the run folder moves: the round's inputs travel with it
    moved = tmp_path / "moved"
    shutil.move(str(run), str(moved))
    assert verify_manifest(read_manifest(str(moved / "rounds" / "01" / "manifest.json")),
                           path=str(moved / "rounds" / "01" / "manifest.json"))[0]
    # tamper with round 1's outputs: verify names the file
    o = moved / "rounds" / "01" / "outputs.npz"
    data = dict(np.load(o))
    data["ego_plan"] = data["ego_plan"] + 0.5
    with open(o, "wb") as f:
        np.savez(f, **data)
    code, out = verify_cli(str(moved / "rounds" / "01" / "manifest.json"), capsys=capsys, monkeypatch=monkeypatch)
    assert code == 1 and "outputs file" in out and "sha256" in out, out
    # with the untouched round 0 beside it: exit 1, each line its own verdict
    both = [str(moved / "rounds" / r / "manifest.json") for r in ("00", "01")]
    code, out = verify_cli(*both, "--json", capsys=capsys, monkeypatch=monkeypatch)
    rows = [json.loads(ln) for ln in out.splitlines()]
    assert code == 1 and [(r["manifest"], r["ok"]) for r in rows] == [(both[0], True), (both[1], False)], out
    assert "outputs file" in rows[1]["message"]
    # and a hand-edited pick in round 0's manifest fails too
    p0 = str(moved / "rounds" / "00" / "manifest.json")
    d = json.load(open(p0))
    d["selected"][0]["category"] = "O" if d["selected"][0]["category"] != "O" else "S"
    json.dump(d, open(p0, "w"), indent=1)
    code, out = verify_cli(p0, capsys=capsys, monkeypatch=monkeypatch)
    assert code == 1 and "MISMATCH" in out, out


def test_activeft_round_keeps_its_label_free_embeddings(pool, tmp_path):
    run = tmp_path / "ft"
    run_loop(pool, ego_mlp(), LoopConfig("activeft", schedule=(0.2, 0.4), seed=0, planner="ego-mlp"), str(run),
             sensor_inputs=bev_inputs, progress=False)
    p = str(run / "rounds" / "00" / "manifest.json")
    m = read_manifest(p)
    assert m.outputs is None and m.embeddings["path"] == "embeddings.npy"
    ok, msg = verify_manifest(m, path=p)
    assert ok, msg


def test_curate_manifest_verifies_through_its_rounds(pool, tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "labels.json")
    rounds, _ = curate(pool, ego_mlp(), LoopConfig("activead", schedule=(0.2, 0.4), seed=2, planner="ego-mlp"),
                       str(tmp_path / "labels.run"), out, progress=False)
    m = read_manifest(out)
    assert m.strategy == "loop:activead" and len(m.parts) == 1 and m.ids == rounds[-1].labeled
    code, text = verify_cli(out, capsys=capsys, monkeypatch=monkeypatch)
    assert code == 0 and text.startswith("OK"), text
    os.remove(str(tmp_path / "labels.run" / "rounds" / "00" / "outputs.npz"))
    code, text = verify_cli(out, capsys=capsys, monkeypatch=monkeypatch)
    assert code == 1 and "outputs file" in text, text
