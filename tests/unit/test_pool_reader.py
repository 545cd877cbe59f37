"""The nuScenes-format reader on the known-answer dataset."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from curation.pool import load_pool
from curation.pool.contract import CLIP_COLUMNS


@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version)


def by_name(pool, name):
    return pool.clips.index[pool.clips.scene_name == name][0]


def test_clip_table_has_the_contract(pool):
    assert list(pool.clips.index.name for _ in [0]) == ["clip_id"]
    assert set(CLIP_COLUMNS) <= set(pool.clips.columns)
    assert list(pool.clips.scene_name) == sorted(pool.clips.scene_name)
    assert len(pool.frames) == int(pool.clips.n_frames.sum()) == 5 * 40 + 5


def test_conditions_splits_locations(pool):
    c = pool.clips.set_index("scene_name")
    assert c.loc["scene-0001", ["weather", "lighting", "subset"]].tolist() == ["sunny", "day", "DS"]
    assert c.loc["scene-0002", "subset"] == "NS"
    assert c.loc["scene-0003", "subset"] == "DR"
    assert c.loc["scene-0004", "subset"] == "NR"  # "Night, after rain"
    assert c.loc["scene-0005", "subset"] == "NR"
    assert c.loc["scene-0001", "split"] == "train" and c.loc["scene-0003", "split"] == "val"
    assert pd.isna(c.loc["scene-0006", "split"])
    assert c.loc["scene-0001", "location"] == "boston-seaport"
    assert c.loc["scene-0002", "location"] == "singapore-onenorth"


def test_commands_and_categories(pool):
    c = pool.clips.set_index("scene_name")
    assert c.loc["scene-0001", ["n_left", "n_right", "n_straight"]].tolist() == [0, 0, 40]
    assert c.loc["scene-0002", "n_left"] > 0 and c.loc["scene-0002", "n_right"] == 0
    assert c.loc["scene-0003", "n_right"] > 0 and c.loc["scene-0003", "n_left"] == 0
    assert c.loc["scene-0004", "n_left"] >= 4 and c.loc["scene-0004", "n_right"] >= 4
    assert c.loc["scene-0004", "category"] == "O"
    assert c.loc["scene-0002", "category"] == "L" and c.loc["scene-0003", "category"] == "R"
    assert c.loc["scene-0001", "category"] == "S"
    strict = pool.with_tau_c(100)
    assert set(strict.clips.category) == {"S"}


def test_futures_match_the_path(pool, dataset):
    _, _, truth = dataset
    for name in ("scene-0001", "scene-0002", "scene-0004"):
        rows = pool.frame_rows([by_name(pool, name)])
        xy, yaw = truth.xy[name], truth.yaw[name]
        i = 10
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        d = xy[i + 1:i + 7] - xy[i]
        expect = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
        np.testing.assert_allclose(pool.ego_fut[rows[i]], expect, atol=1e-6)
        assert pool.ego_fut_mask[rows[i]].all()
        np.testing.assert_allclose(pool.frames.x.to_numpy()[rows], xy[:, 0], atol=1e-6)


def test_short_scene_is_kept_with_masked_future(pool):
    rows = pool.frame_rows([by_name(pool, "scene-0005")])
    assert len(rows) == 5
    assert pool.ego_fut_mask[rows].sum(axis=1).tolist() == [4, 3, 2, 1, 0]
    # padding repeats the last pose
    np.testing.assert_allclose(pool.ego_fut[rows[2], 2:], np.repeat(pool.ego_fut[rows[2], 1:2], 4, 0))


def test_speed_from_can_and_from_finite_differences(pool, dataset):
    _, _, truth = dataset
    for name in ("scene-0001", "scene-0003", "scene-0002", "scene-0006"):
        rows = pool.frame_rows([by_name(pool, name)])
        got = pool.frames.speed.to_numpy()[rows]
        tol = 1e-6 if truth.can[name] else 0.35  # finite differences cut corners on the arc
        np.testing.assert_allclose(got, truth.speed[name], atol=tol)
    c = pool.clips.set_index("scene_name")
    assert bool(c.loc["scene-0001", "has_can"]) and not bool(c.loc["scene-0002", "has_can"])
    assert c.loc["scene-0006", "avg_speed"] == pytest.approx(14.0, abs=1e-6)


def test_split_and_subset_views(pool):
    train = pool.split("train")
    assert set(train.clips.split) == {"train"} and len(train) == 3
    assert train.frames.clip_id.isin(train.clips.index).all()
    sub = pool.subset(list(pool.clips.index[:2]))
    assert len(sub) == 2 and len(sub.frames) == 80
    rows = sub.rows_for_tokens(list(pool.frames.sample_token[:3]) + ["nope"])
    assert rows.tolist() == [0, 1, 2, -1]
    with pytest.raises(Exception, match="no clip has split 'nope'"):
        pool.split("nope")


def test_clips_covered_counts_each_clips_key_frames_among_the_tokens(pool):
    ids = list(pool.clips.index)
    tok = pool.frames.sample_token.to_numpy()
    a, b = (pool.clip_slices[c] for c in ids[:2])
    some = [*tok[a], *tok[b.start:b.start + 5], tok[b.start], "not-a-token"]  # a repeat counts once
    got = pool.clips_covered(some, ids)
    assert got.tolist() == [a.stop - a.start, 5] + [0] * (len(ids) - 2)
    assert pool.clips_covered(tok, ids).tolist() == pool.clips["n_frames"].tolist()
    assert pool.clips_covered(tok, []).tolist() == []


def test_fingerprint_is_stable_and_sensitive(pool, dataset):
    root, version, _ = dataset
    again = load_pool(root, version)
    assert again.fingerprint == pool.fingerprint
    assert pool.with_tau_c(1).fingerprint == pool.fingerprint
    assert pool.split("train").fingerprint != pool.fingerprint


def test_user_splits_file_overrides(dataset, tmp_path):
    root, version, _ = dataset
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"train": ["scene-0006"], "val": ["scene-0001"]}))
    p = load_pool(root, version, splits=str(f))
    c = p.clips.set_index("scene_name")
    assert c.loc["scene-0006", "split"] == "train" and c.loc["scene-0001", "split"] == "val"
    assert pd.isna(c.loc["scene-0002", "split"])


def run_cli(*args):
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args],
                          capture_output=True, text=True)


def test_cli_pool_info_table_and_json(dataset):
    root, version, _ = dataset
    r = run_cli("pool", "info", "--dataroot", root, "--version", version)
    assert r.returncode == 0, r.stderr
    assert "6 clips" in r.stdout and "NR" in r.stdout and "v_q50" in r.stdout
    r = run_cli("pool", "info", "--dataroot", root, "--version", version, "--json", "--split", "train",
                "--tau-c", "4")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert list(data) == ["clips"] and len(data["clips"]) == 3
    assert list(data["clips"][0]) == ["clip_id", "scene_name", "split", "weather", "lighting", "subset",
                                      "category", "n_frames", "n_left", "n_right", "n_straight", "avg_speed"]
    assert all(c["split"] == "train" for c in data["clips"])


def test_cli_reports_errors_in_one_line(tmp_path):
    r = run_cli("pool", "info", "--dataroot", str(tmp_path), "--version", "v1.0-mini")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "v1.0-mini" in r.stderr
