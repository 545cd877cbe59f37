"""The VAD adapter on pickles built the way VAD's are, and the restricted unpickler."""

import math
import os
import pickle
import sys
import types

import numpy as np
import pytest
import torch

from curation.vad import BoxHolder, VADError, infos_subset, load_pickle, vad_to_outputs, write_pickle

LIDAR_T = [0.943713, 0.0, 1.84023]
LIDAR_Q = [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)]   # lidar x right, y forward


@pytest.fixture
def fake_mmdet3d():
    """mmdet3d's LiDARInstance3DBoxes as VAD pickles it; removed again before loading."""
    names = ["mmdet3d", "mmdet3d.core", "mmdet3d.core.bbox", "mmdet3d.core.bbox.structures",
             "mmdet3d.core.bbox.structures.lidar_box3d"]
    mods = {n: types.ModuleType(n) for n in names}

    class LiDARInstance3DBoxes:
        def __init__(self, tensor, box_dim=9):
            self.tensor, self.box_dim, self.with_yaw, self.origin = tensor, box_dim, True, (0.5, 0.5, 0)

    LiDARInstance3DBoxes.__module__ = names[-1]
    LiDARInstance3DBoxes.__qualname__ = "LiDARInstance3DBoxes"
    mods[names[-1]].LiDARInstance3DBoxes = LiDARInstance3DBoxes
    sys.modules.update(mods)
    yield LiDARInstance3DBoxes
    for n in names:
        sys.modules.pop(n, None)


def _sample(cls, ts, n_box=2, traj_scores=None):
    boxes = torch.tensor([[3.0, 10.0, -1.0, 1.9, 4.6, 1.6, 0.0, 0.0, 0.0],
                          [-2.0, 5.0, -1.0, 0.7, 0.7, 1.7, 0.0, 0.0, 0.0]][:n_box])
    trajs = torch.zeros(n_box, 6, 12)
    trajs[:, :, 1::2] = 1.0                                             # 1 m forward per step (lidar y)
    pb = {"boxes_3d": cls(boxes), "scores_3d": torch.tensor([0.9, 0.4][:n_box]),
          "labels_3d": torch.tensor([0, 8][:n_box]), "trajs_3d": trajs,
          "ego_fut_preds": torch.tensor([[0.0, 2.0]]).repeat(3, 6, 1),
          "map_pts_3d": torch.zeros(0, 20, 2)}
    if traj_scores is not None:
        pb["traj_scores"] = traj_scores
    return {"pts_bbox": pb, "metric_results": {"plan_L2_1s": 0.1, "fut_valid_flag": True}}


def _infos(n):
    return {"infos": [{"token": f"tok{i}", "scene_token": f"scene{i % 2}", "timestamp": 1000 + i,
                       "lidar2ego_translation": LIDAR_T, "lidar2ego_rotation": LIDAR_Q,
                       "gt_boxes": np.zeros((1, 7)), "gt_names": np.array(["car"]),
                       "fut_valid_flag": np.bool_(True), "cams": {"CAM_FRONT": {"data_path": "x.jpg"}}}
                      for i in range(n)], "metadata": {"version": "v1.0-trainval"}}


def test_adapter_on_a_vad_pickle(tmp_path, fake_mmdet3d):
    res_path, inf_path = str(tmp_path / "results.pkl"), str(tmp_path / "infos.pkl")
    results = [_sample(fake_mmdet3d, i) for i in range(3)]
    results[2] = _sample(fake_mmdet3d, 2, traj_scores=torch.tensor([[0.6, 0.2, 0.2, 0, 0, 0]] * 2))
    with open(res_path, "wb") as f:
        pickle.dump(results, f, protocol=2)                          # mmcv.dump's default protocol
    with open(inf_path, "wb") as f:
        pickle.dump(_infos(3), f)
    for n in list(sys.modules):
        if n.startswith("mmdet3d"):
            sys.modules.pop(n)
    res = load_pickle(res_path)
    assert isinstance(res[0]["pts_bbox"]["boxes_3d"], BoxHolder)
    out, had = vad_to_outputs(res, load_pickle(inf_path))
    assert not had
    assert out.sample_token.tolist() == ["tok0", "tok1", "tok2"]
    np.testing.assert_allclose(out.ego_plan[0, 2], np.stack([2.0 * np.arange(1, 7), np.zeros(6)], -1), atol=1e-5)
    np.testing.assert_allclose(out.agent_xy[:2], [[10.0 + LIDAR_T[0], -3.0], [5.0 + LIDAR_T[0], 2.0]], atol=1e-5)
    assert out.agent_class[:2].tolist() == [0, 1]
    np.testing.assert_allclose(out.agent_traj[0, 0, :, 0], 10.0 + LIDAR_T[0] + np.arange(1, 7), atol=1e-5)
    np.testing.assert_allclose(out.agent_mode_prob[0], 1 / 6, atol=1e-6)
    np.testing.assert_allclose(out.agent_mode_prob[-1], [0.6, 0.2, 0.2, 0, 0, 0], atol=1e-6)
    assert out.agent_offsets.tolist() == [0, 2, 4, 6]


def test_adapter_rejects_a_mismatch(fake_mmdet3d):
    with pytest.raises(VADError, match="2 samples"):
        vad_to_outputs([_sample(fake_mmdet3d, 0), _sample(fake_mmdet3d, 1)], _infos(3))


@pytest.mark.parametrize("key, index, value", [("ego_fut_preds", (1, 2, 0), float("nan")),
                                               ("boxes_3d", (0, 3), float("inf")), ("scores_3d", (1,), float("nan")),
                                               ("trajs_3d", (1, 4, 7), float("-inf")),
                                               ("traj_scores", (0, 2), float("nan"))])
def test_adapter_names_the_file_sample_and_field_of_a_non_finite_value(tmp_path, fake_mmdet3d, key, index, value):
    def pickled(results):  # as VAD writes it and import-vad reads it (the boxes as BoxHolder)
        with open(tmp_path / "r.pkl", "wb") as f:
            pickle.dump(results, f, protocol=2)
        return load_pickle(str(tmp_path / "r.pkl"))

    results = [_sample(fake_mmdet3d, i, traj_scores=torch.full((2, 6), 1 / 6)) for i in range(2)]
    pb = results[1]["pts_bbox"]
    a = pb[key].tensor if key == "boxes_3d" else pb[key]
    a[index] = value
    bad = pickled(results)
    a[index] = 0.0  # the velocity columns of a box may be NaN: no velocities are imported then
    pb["boxes_3d"].tensor[0, 7] = float("nan")
    good = pickled(results)
    for n in [n for n in sys.modules if n.startswith("mmdet3d")]:
        sys.modules.pop(n)
    with pytest.raises(VADError, match=rf"^r\.pkl: sample 1 \('tok1'\) 'pts_bbox\.{key}' holds {value} at "
                                       rf"\({', '.join(map(str, index))},?\), not a finite number within ±1e\+06$"):
        vad_to_outputs(bad, _infos(2), "r.pkl", "i.pkl")
    assert vad_to_outputs(good, _infos(2), "r.pkl", "i.pkl")[0].agent_velocity is None


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_restricted_unpickler_refuses_os_system(tmp_path):
    marker = tmp_path / "pwned"
    evil = _Evil()
    evil.marker = str(marker)
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps([{"pts_bbox": evil}]))
    with pytest.raises(VADError, match="system"):
        load_pickle(str(p))
    assert not marker.exists()


class _NestedEvil:
    def __init__(self, payload):
        self.payload = payload

    def __reduce__(self):
        return (torch.storage._load_from_bytes, (self.payload,))


def test_nested_torch_load_is_weights_only(tmp_path):
    marker = tmp_path / "pwned2"
    evil = _Evil()
    evil.marker = str(marker)
    p = tmp_path / "nested.pkl"
    p.write_bytes(pickle.dumps({"x": _NestedEvil(pickle.dumps(evil, protocol=2))}))
    with pytest.raises(VADError):
        load_pickle(str(p))
    assert not marker.exists()
    # a real tensor passes through the same path
    q = tmp_path / "ok.pkl"
    q.write_bytes(pickle.dumps({"t": torch.arange(4.0), "a": np.arange(3), "s": np.float32(2)}, protocol=2))
    got = load_pickle(str(q))
    assert torch.equal(got["t"], torch.arange(4.0)) and got["a"].tolist() == [0, 1, 2]


def test_infos_subset_keeps_structure(tmp_path):
    infos = _infos(6)
    sub = infos_subset(infos, ["scene1"])
    assert [r["token"] for r in sub["infos"]] == ["tok1", "tok3", "tok5"]
    assert sub["metadata"] == infos["metadata"]
    path = str(tmp_path / "sub.pkl")
    write_pickle(path, sub)
    back = load_pickle(path)
    assert [r["token"] for r in back["infos"]] == ["tok1", "tok3", "tok5"]
    with pytest.raises(VADError, match="no sample"):
        infos_subset(infos, ["scene1", "scene9"])


def _plain(n=2):
    """Two VAD samples as plain arrays (what _np reads besides tensors and boxes)."""
    return [{"pts_bbox": {"boxes_3d": np.zeros((n, 9)), "scores_3d": np.full(n, 0.5), "labels_3d": np.zeros(n),
                          "trajs_3d": np.zeros((n, 6, 12)), "ego_fut_preds": np.zeros((3, 6, 2))}} for _ in range(2)]


@pytest.mark.parametrize("where,key,value,message", [
    ("pts_bbox", "trajs_3d", np.zeros((2, 0)), r"sample 1 \('tok1'\) field 'pts_bbox\.trajs_3d' holds no modes"),
    ("pts_bbox", "trajs_3d", np.zeros(26), r"sample 1 \('tok1'\) field 'pts_bbox\.trajs_3d' \(shape \(26,\)\) does not fit"),
    ("pts_bbox", "traj_scores", np.zeros(10), r"field 'pts_bbox\.traj_scores' \(shape \(10,\)\) does not fit"),
    ("pts_bbox", "boxes_3d", np.zeros((2, 2)), r"field 'pts_bbox\.boxes_3d' has 2 columns, expected 7 or 9"),
    ("pts_bbox", "labels_3d", np.array([0.0, np.nan]), r"sample 1 'labels_3d' holds nan, not a class 0\.\.9"),
    ("pts_bbox", "labels_3d", np.array([0.0, 2.5]), r"'labels_3d' holds 2\.5, not a class"),
    ("pts_bbox", "scores_3d", np.array(["a", "b"]), r"field 'pts_bbox\.scores_3d' .*does not fit"),
    ("pts_bbox", "ego_fut_preds", np.full((3, 6, 2), 1e300), r"'pts_bbox\.ego_fut_preds' holds 1e\+300 at \(0, 0, 0\)"),
    ("info", "lidar2ego_rotation", "abcd", r"^i\.pkl: infos record 1 \('tok1'\) field 'lidar2ego_rotation' is not a unit"),
    ("info", "lidar2ego_rotation", [1.0, 0.0, 0.0], r"infos record 1 \('tok1'\) field 'lidar2ego_rotation' is not a unit"),
    ("info", "lidar2ego_rotation", [1e308, 1e308, 0.0, 0.0], r"field 'lidar2ego_rotation' is not a unit quaternion"),
    ("info", "lidar2ego_translation", [0.0, "x", 1.0], r"field 'lidar2ego_translation' is not 3 finite numbers"),
    ("info", "timestamp", "1001", r"^i\.pkl: infos record 1 \('tok1'\) field 'timestamp' is '1001', not a finite number"),
    ("info", "token", "tok0", r"^i\.pkl: infos records 0 and 1 share the token 'tok0'$"),
])
def test_import_vad_names_the_file_sample_and_field_of_a_bad_value(where, key, value, message):
    """Each of these used to be a traceback (ZeroDivisionError, TypeError), a message naming nothing
    (numpy's reshape or unpack error), numpy warnings, or a silent acceptance (duplicate tokens)."""
    import warnings
    results, infos = _plain(), _infos(2)
    (results[1]["pts_bbox"] if where == "pts_bbox" else infos["infos"][1])[key] = value
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no numpy warning on the way to the error
        with pytest.raises(VADError, match=message) as e:
            vad_to_outputs(results, infos, "r.pkl", "i.pkl")
    assert "\n" not in str(e.value)
    vad_to_outputs(_plain(), _infos(2), "r.pkl", "i.pkl")   # the same samples, unchanged, import
