"""The Oracle: the only path to labels, and its guard."""

import numpy as np
import pytest

from curation.errors import LabelAccessError, PoolError
from curation.oracle import Oracle, class_of
from curation.pool.rules import to_ego_frame
from tests.builder import clip_of as _clip


def test_guard_and_cost(pool):
    o = Oracle(pool)
    train = _clip(pool, "scene-0001")
    with pytest.raises(LabelAccessError, match="scene-0001"):
        o.labels([train])
    assert o.cost == 0
    o.labels([_clip(pool, "scene-0003")])                # val is free
    assert o.cost == 0
    o.reveal([train, _clip(pool, "scene-0003")])
    assert o.revealed == {train} and o.cost == 1
    assert o.labels([train]).n_frames == 40
    with pytest.raises(LabelAccessError):
        o.labels([train, _clip(pool, "scene-0002")])
    with pytest.raises(PoolError):
        o.reveal(["no-such-clip"])


def test_labels_match_the_truth(pool, dataset):
    _, _, truth = dataset
    o = Oracle(pool)
    cid = _clip(pool, "scene-0001")
    lab = o.reveal([cid])
    rows = pool.frame_rows([cid])
    assert list(lab.sample_token) == list(pool.frames["sample_token"].iloc[rows])
    assert list(lab.sample_token) == list(truth.sample_tokens["scene-0001"])
    assert np.diff(lab.offsets).tolist() == [4] * 40
    ego_xy = pool.frames[["x", "y"]].to_numpy()[rows]
    ego_yaw = pool.frames["yaw"].to_numpy()[rows]
    for cat, gxy in truth.agents["scene-0001"]:
        sel = lab.category == cat
        assert sel.sum() == 40
        want = to_ego_frame(gxy[:, None], ego_xy, ego_yaw)[:, 0]
        np.testing.assert_allclose(lab.xy[sel], want, atol=1e-6)
        # future of frame 0 = the agent at frames 1..6 in frame 0's ego frame
        fut0 = to_ego_frame(gxy[None, 1:7], ego_xy[:1], ego_yaw[:1])[0]
        np.testing.assert_allclose(lab.fut[sel][0], fut0, atol=1e-6)
    lead = lab.category == "vehicle.car"
    np.testing.assert_allclose(lab.size[lead][0], [4.6, 1.9])
    np.testing.assert_allclose(lab.xy[lead][:, 0], 15.0, atol=1e-6)
    np.testing.assert_allclose(lab.yaw[lead], 0.0, atol=1e-6)
    assert lab.fut_mask[lab.frame_of_agent() == 39].sum() == 0
    assert lab.fut_mask[lab.frame_of_agent() == 33].all(axis=1).all()
    assert lab.fut_mask[lab.frame_of_agent() == 34].sum(axis=1).tolist() == [5] * 4
    assert sorted(set(lab.cls.tolist())) == [0, 1, 2]


def test_only_asked_clips_are_loaded(pool):
    o = Oracle(pool)
    cid = _clip(pool, "scene-0005")
    lab = o.labels([cid])
    assert set(lab.sample_token) == set(pool.frames["sample_token"].iloc[pool.frame_rows([cid])])
    assert lab.n_frames == 5 and int(lab.offsets[-1]) == 20
    assert lab.take([4, 0]).sample_token.tolist() == [lab.sample_token[4], lab.sample_token[0]]


def test_class_mapping():
    got = class_of(["vehicle.car", "vehicle.bicycle", "vehicle.motorcycle", "human.pedestrian.child",
                    "movable_object.barrier", "animal", "vehicle.truck"])
    assert got.tolist() == [0, 2, 2, 1, -1, -1, 0]
