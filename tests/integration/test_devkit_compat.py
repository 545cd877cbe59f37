"""The official nuscenes-devkit opens our datasets, and our reader agrees with it."""

import numpy as np
import pytest

from curation.pool import load_pool

nuscenes = pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit is installed by scripts/bootstrap.sh --dev")
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def both(dataset):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    root, version, _ = dataset
    nusc = nuscenes.NuScenes(version=version, dataroot=root, verbose=False)
    return nusc, NuScenesCanBus(dataroot=root), load_pool(root, version)


def _chain(nusc, scene):
    toks, t = [], scene["first_sample_token"]
    while t:
        toks.append(t)
        t = nusc.get("sample", t)["next"]
    return toks


def test_devkit_opens_the_dataset(both):
    nusc, _, pool = both
    assert len(nusc.scene) == len(pool)
    assert {s["token"] for s in nusc.scene} == set(pool.clips.index)
    for s in nusc.scene:
        assert len(_chain(nusc, s)) == int(pool.clips.loc[s["token"], "n_frames"])


def test_speeds_agree_with_can_bus(both):
    nusc, canbus, pool = both
    checked = 0
    for s in nusc.scene:
        if not pool.clips.loc[s["token"], "has_can"]:
            continue
        msgs = canbus.get_messages(s["name"], "pose")
        utime = np.array([m["utime"] for m in msgs])
        vel = np.array([m["vel"][0] for m in msgs])
        for row, tok in zip(pool.frame_rows([s["token"]]), _chain(nusc, s)):
            ts = nusc.get("sample", tok)["timestamp"]
            expect = vel[np.argmin(np.abs(utime - ts))]
            assert pool.frames.speed.iloc[row] == pytest.approx(expect, abs=1e-9)
            checked += 1
    assert checked > 100


def test_futures_agree_with_devkit_poses(both):
    from pyquaternion import Quaternion
    nusc, _, pool = both
    for s in nusc.scene:
        toks = _chain(nusc, s)
        poses = [nusc.get("ego_pose", nusc.get("sample_data", nusc.get("sample", t)["data"]["LIDAR_TOP"])
                          ["ego_pose_token"]) for t in toks]
        rows = pool.frame_rows([s["token"]])
        for i, row in enumerate(rows):
            assert pool.frames.sample_token.iloc[row] == toks[i]
            cur = poses[i]
            inv = Quaternion(cur["rotation"]).inverse
            for k in range(6):
                j = min(i + k + 1, len(poses) - 1)
                p = inv.rotate(np.array(poses[j]["translation"]) - np.array(cur["translation"]))
                np.testing.assert_allclose(pool.ego_fut[row, k], p[:2], atol=1e-6)
                assert pool.ego_fut_mask[row, k] == (i + k + 1 < len(poses))


def test_official_split_lists_match_the_devkit():
    from nuscenes.utils import splits as s

    from curation.pool.splits import official_splits
    assert official_splits("v1.0-trainval") == {"train": list(s.train), "val": list(s.val)}
    assert official_splits("v1.0-mini") == {"train": list(s.mini_train), "val": list(s.mini_val)}
    assert official_splits("v1.0-test") == {"test": list(s.test)}


def test_a_dataset_without_its_own_splits_uses_the_official_lists(dataset, tmp_path):
    import os
    import shutil
    root, version, _ = dataset
    dst = tmp_path / "ds"
    shutil.copytree(os.path.join(root, version), dst / "v1.0-mini")
    os.remove(dst / "v1.0-mini" / "splits.json")
    pool = load_pool(str(dst), "v1.0-mini")
    # none of the builder's scene names is in the official mini lists: no scene has a split
    assert pool.clips["split"].isna().all()
    scene = pool.clips.index[0]
    import json
    recs = json.load(open(dst / "v1.0-mini" / "scene.json"))
    for r in recs:
        if r["token"] == scene:
            r["name"] = "scene-0061"  # in mini_train
    json.dump(recs, open(dst / "v1.0-mini" / "scene.json", "w"))
    assert load_pool(str(dst), "v1.0-mini").clips.loc[scene, "split"] == "train"
