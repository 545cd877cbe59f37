"""`activead select ... --budget-unit boxes|frames|cost`, `activead loop --budget-unit` and
`manifest verify` of what they write, on a fixture pool (docs/DESIGN.md §11)."""

from __future__ import annotations

import json

import pytest

from curation.outputs import save_outputs
from curation.pool import load_pool
from tests.builder import VERSION, build_dataset, random_outputs
from tests.integration.test_select_cli import run

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("costcli"))
    build_dataset(root, extra_scenes=16, seed=7)
    pool = load_pool(root, VERSION, progress=False)
    out = str(tmp_path_factory.mktemp("costcli-o") / "o.npz")
    save_outputs(out, random_outputs(pool, 1))
    return root, pool, out


def test_select_in_boxes_writes_a_manifest_that_verifies(fixture, tmp_path, capsys, monkeypatch):
    root, pool, o = fixture
    pool_args = ["--dataroot", root, "--version", VERSION]
    r0, r1 = str(tmp_path / "r0.json"), str(tmp_path / "r1.json")
    code, out, err = run(["select", "ed", *pool_args, "--budget-unit", "boxes", "--budget", "150", "--outputs", o,
                          "--out", r0], capsys, monkeypatch)
    assert code == 0, err
    assert "estimated cost" in out and "of the budget 150 boxes" in out
    m0 = json.load(open(r0))
    assert m0["cost"]["unit"] == "boxes" and m0["cost"]["total"] <= 150
    assert m0["cost"]["total"] == sum(r["cost"] for r in m0["selected"])
    code, out, err = run(["select", "activead", *pool_args, "--budget-unit", "boxes", "--budget", "120",
                          "--outputs", o, "--labeled", r0, "--cost-fill", "score", "--out", r1], capsys, monkeypatch)
    assert code == 0, err
    m1 = json.load(open(r1))
    assert m1["cost"]["fill"] == "score" and not set(m1["labeled"]) ^ {r["id"] for r in m0["selected"]}
    for path in (r0, r1):
        code, out, err = run(["manifest", "verify", path], capsys, monkeypatch)
        assert code == 0 and out.startswith("OK: reproduced"), (out, err)
    # an edited cost is caught by verify
    m1["selected"][0]["cost"] += 1
    m1["cost"]["total"] += 1
    json.dump(m1, open(r1, "w"), indent=1)
    code, out, _ = run(["manifest", "verify", r1], capsys, monkeypatch)
    assert code == 1 and "MISMATCH" in out


def test_select_in_cost_from_a_csv(fixture, tmp_path, capsys, monkeypatch):
    root, pool, _ = fixture
    costs = tmp_path / "costs.csv"
    costs.write_text("clip_id,cost\n" + "".join(f"{c},{2 + i % 3}.25\n" for i, c in enumerate(pool.clip_ids)))
    out_m = str(tmp_path / "c.json")
    code, out, err = run(["select", "random", "--dataroot", root, "--version", VERSION, "--budget-unit", "cost",
                          "--cost-csv", str(costs), "--budget", "12", "--seed", "4", "--out", out_m], capsys, monkeypatch)
    assert code == 0, err
    m = json.load(open(out_m))
    assert m["cost"]["model"]["csv"]["path"] == str(costs) and m["cost"]["total"] <= 12
    code, out, _ = run(["manifest", "verify", out_m], capsys, monkeypatch)
    assert code == 0, out


def test_loop_in_frames_records_realised_cost_and_verifies(fixture, tmp_path, capsys, monkeypatch):
    root, pool, _ = fixture
    monkeypatch.setenv("ACTIVEAD_TORCH_THREADS", "1")
    run_dir = tmp_path / "run"
    code, out, err = run(["loop", "--out", str(run_dir), "--strategy", "ego-diversity", "--planner", "ego-mlp",
                          "--epochs", "1", "--schedule", "0.3,0.6", "--budget-unit", "frames",
                          "--dataroot", root, "--version", VERSION], capsys, monkeypatch)
    assert code == 0, err
    train = pool.split("train")
    total = int(train.clips["n_frames"].sum())
    st0 = json.load(open(run_dir / "rounds" / "00" / "state.json"))
    st1 = json.load(open(run_dir / "rounds" / "01" / "state.json"))
    for st in (st0, st1):
        r = st["realised"]
        ids = [x["id"] for x in st["labeled"]]
        assert r["clips"] == len(ids) and r["frames"] == int(train.clips.loc[ids, "n_frames"].sum())
        assert r["boxes"] == 4 * r["frames"]  # the fixture has four labeled agents a key frame
    assert st0["realised"]["frames"] <= round(0.3 * total)
    m = json.load(open(run_dir / "rounds" / "00" / "manifest.json"))
    assert m["cost"]["unit"] == "frames"
    code, out, _ = run(["manifest", "verify", str(run_dir / "rounds" / "00" / "manifest.json")], capsys, monkeypatch)
    assert code == 0, out
