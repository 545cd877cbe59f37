"""`activead train / predict / evaluate / import-vad / manifest to-vad-infos` end to end."""

import json
import pickle

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import curation.cli  # noqa: F401  (registers the commands)
from curation.cli.app import app
from curation.errors import ActiveADError
from curation.manifest import Manifest, write_manifest
from curation.metrics_vad import lidar_future
from curation.outputs import load_outputs
from curation.pool import load_nuscenes
from curation.vad import load_pickle
from tests.builder import LIDAR_Q, LIDAR_T

pytestmark = pytest.mark.integration
runner = CliRunner()


def _ok(args):
    r = runner.invoke(app, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r.output


def _pool_args(dataset):
    root, version, _ = dataset
    return ["--dataroot", root, "--version", version]


def test_train_predict_evaluate(dataset, tmp_path):
    pa = _pool_args(dataset)
    ck, o = str(tmp_path / "mlp.pt"), str(tmp_path / "o.npz")
    _ok(["train", "--planner", "ego-mlp", "--all", "--epochs", "50", "--out", ck, "--no-progress", *pa])
    _ok(["predict", "--checkpoint", ck, "--split", "val", "--out", o, "--no-progress", *pa])
    assert load_outputs(o).n_frames == 45
    res = json.loads(_ok(["evaluate", "--outputs", o, "--json", *pa]))
    assert res["frames"] == 34 and res["L2"]["avg"] > 0
    assert set(res["collision"]) == {"1s", "2s", "3s", "avg"}
    text = _ok(["evaluate", "--outputs", o, *pa])
    assert "cat S" in text and "night" in text
    # the built-in planner, one epoch, on a manifest's labeled set
    root, version, _ = dataset
    pool = load_nuscenes(root, version)
    train = pool.split("train")
    m = Manifest(pool_source=pool.source.to_dict(), pool_fingerprint=pool.fingerprint, strategy="random",
                 params={}, selected=[{"id": train.clip_ids[0], "scene_name": "scene-0001", "rank": 1, "scores": None,
                                       "subset": "DS", "category": "S", "avg_speed": 8.0}],
                 labeled=[train.clip_ids[1]], budget=1)
    mpath = str(tmp_path / "m.json")
    write_manifest(mpath, m)
    ck2, o2 = str(tmp_path / "bev.pt"), str(tmp_path / "o2.npz")
    out = _ok(["train", "--labeled", mpath, "--epochs", "1", "--out", ck2, "--no-progress", *pa])
    assert "2 clips" in out and "2 clips paid" in out
    _ok(["predict", "--checkpoint", ck2, "--split", "val", "--out", o2, "--no-progress", *pa])
    o2v = load_outputs(o2)
    assert o2v.embedding is not None and o2v.n_modes == 6
    with pytest.raises(ActiveADError, match="exactly one"):
        runner.invoke(app, ["train", "--out", ck2, *pa], catch_exceptions=False)
    # train labels are not free
    o3 = str(tmp_path / "o3.npz")
    _ok(["predict", "--checkpoint", ck, "--split", "train", "--out", o3, "--no-progress", *pa])
    with pytest.raises(ActiveADError, match="--split train: evaluate reads the labels of a held-out split"):
        runner.invoke(app, ["evaluate", "--outputs", o3, "--split", "train", *pa], catch_exceptions=False)


def test_import_vad_and_to_vad_infos(dataset, tmp_path):
    root, version, _ = dataset
    pool = load_nuscenes(root, version)
    val = pool.split("val")
    # VAD's plans: the recorded LiDAR path (VAD's own ground truth), per-step offsets, LIDAR_TOP frame
    infos = {"infos": [{"token": t, "scene_token": c, "timestamp": int(ts), "lidar2ego_translation": list(LIDAR_T),
                        "lidar2ego_rotation": list(LIDAR_Q)} for t, c, ts in
                       zip(val.frames["sample_token"], val.frames["clip_id"], val.frames["timestamp_us"])],
             "metadata": {"version": "v1.0-trainval"}}
    fut, _ = lidar_future(val, np.arange(len(val.frames)))
    steps = np.diff(np.concatenate([np.zeros_like(fut[:, :1]), fut], 1), axis=1)
    results = [{"pts_bbox": {"boxes_3d": torch.zeros(0, 9), "scores_3d": torch.zeros(0), "labels_3d": torch.zeros(0, dtype=torch.long),
                             "trajs_3d": torch.zeros(0, 6, 12), "ego_fut_preds": torch.from_numpy(np.repeat(s[None], 3, 0)).float()}}
               for s in steps]
    rp, ip, op = tmp_path / "r.pkl", tmp_path / "i.pkl", str(tmp_path / "vad.npz")
    rp.write_bytes(pickle.dumps(results, protocol=2))
    ip.write_bytes(pickle.dumps(infos))
    r = runner.invoke(app, ["import-vad", "--results", str(rp), "--infos", str(ip), "--out", op], catch_exceptions=False)
    assert r.exit_code == 0 and "uninformative" in r.output
    # scored the way VAD scores it, VAD's recorded path is exact; converted with the lever arm into
    # our ego frame it is the recorded ego path up to the plan-heading estimate
    res = json.loads(_ok(["evaluate", "--outputs", op, "--json", *_pool_args(dataset)]))
    assert res["metric"] == "vad" and res["frames"] == 34 and res["L2"]["avg"] == pytest.approx(0.0, abs=1e-4)
    geo = json.loads(_ok(["evaluate", "--outputs", op, "--json", "--metric", "geometric", *_pool_args(dataset)]))
    assert geo["metric"] == "geometric" and geo["L2"]["avg"] < 0.05
    m = Manifest(pool_source=pool.source.to_dict(), pool_fingerprint=pool.fingerprint, strategy="random", params={},
                 selected=[{"id": val.clip_ids[1], "scene_name": "scene-0005", "rank": 1, "scores": None,
                            "subset": "NR", "category": "S", "avg_speed": 0.4}], budget=1)
    mpath = str(tmp_path / "m.json")
    write_manifest(mpath, m)
    sp = str(tmp_path / "sub.pkl")
    _ok(["manifest", "to-vad-infos", "--manifest", mpath, "--infos", str(ip), "--out", sp])
    sub = load_pickle(sp)
    assert len(sub["infos"]) == 5 and sub["metadata"] == infos["metadata"]
