"""Detection AP and TP errors of curation.metrics_perception agree with the official nuscenes-devkit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from curation.metrics_perception import CLASS_RANGE, perception_metrics
from tests.unit.test_metrics_perception import WithBoxes, labels_of, outputs_of

algo = pytest.importorskip("nuscenes.eval.detection.algo", reason="nuscenes-devkit is installed by scripts/bootstrap.sh --dev")
pytestmark = pytest.mark.integration

DEVKIT_NAME = {0: "car", 1: "pedestrian", 2: "bicycle"}


def scenario(seed):
    """Random frames of labels and detections (positions on a 0.25 m lattice: many distance ties)."""
    rng = np.random.default_rng(seed)
    lab_frames, out_frames, extra = [], [], {"size": [], "yaw": [], "vel": []}
    for _ in range(int(rng.integers(1, 6))):
        gts = []
        for _ in range(int(rng.integers(0, 8))):
            x, y = rng.integers(-80, 80, 2) * 0.25
            v = rng.normal(0, 2, 2)
            fut = np.stack([x + v[0] * 0.5 * np.arange(1, 7), y + v[1] * 0.5 * np.arange(1, 7)], -1)
            gts.append((int(rng.integers(0, 3)), float(x), float(y), fut, 5))
        preds = []
        for g in gts:                                   # a noisy detection of most labels
            if rng.random() < 0.8:
                preds.append((g[0], g[1] + float(rng.integers(-8, 9)) * 0.25, g[2] + float(rng.integers(-8, 9)) * 0.25,
                              float(rng.integers(1, 20) / 20), np.zeros((2, 6, 2))))
        for _ in range(int(rng.integers(0, 5))):        # and false positives
            x, y = rng.integers(-80, 80, 2) * 0.25
            preds.append((int(rng.integers(0, 3)), float(x), float(y), float(rng.integers(1, 20) / 20),
                          np.zeros((2, 6, 2))))
        for _ in preds:
            extra["size"].append(rng.uniform(0.5, 5, 2))
            extra["yaw"].append(rng.uniform(-math.pi, math.pi))
            extra["vel"].append(rng.normal(0, 2, 2))
        lab_frames.append(gts)
        out_frames.append(preds)
    lab = labels_of(lab_frames)
    lab = type(lab)(**{**{f: getattr(lab, f) for f in lab.__dataclass_fields__},
                       "size": rng.uniform(0.5, 5, (len(lab.cls), 2)), "yaw": rng.uniform(-3, 3, len(lab.cls))})
    base = outputs_of(list(lab.sample_token), out_frames)
    kw = {f: getattr(base, f) for f in base.__dataclass_fields__ if f in WithBoxes.__dataclass_fields__ and f != "agent_velocity"}
    A = int(base.agent_offsets[-1])
    out = WithBoxes(**kw, agent_size=np.array(extra["size"]).reshape(A, 2), agent_yaw=np.array(extra["yaw"]),
                    agent_velocity=np.array(extra["vel"]).reshape(A, 2))
    return lab, out


def devkit_boxes(lab, out):
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox

    def quat(yaw):
        return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    gt, pr = EvalBoxes(), EvalBoxes()
    for f, tok in enumerate(map(str, lab.sample_token)):
        a, b = lab.offsets[f], lab.offsets[f + 1]
        gt.add_boxes(tok, [DetectionBox(tok, (float(lab.xy[i, 0]), float(lab.xy[i, 1]), 0.0),
                                        (float(lab.size[i, 1]), float(lab.size[i, 0]), 1.0), quat(lab.yaw[i]),
                                        tuple((lab.fut[i, 0] - lab.xy[i]) / 0.5), detection_name=DEVKIT_NAME[int(lab.cls[i])])
                           for i in range(a, b)])
        a, b = out.agent_offsets[f], out.agent_offsets[f + 1]
        pr.add_boxes(tok, [DetectionBox(tok, (float(out.agent_xy[i, 0]), float(out.agent_xy[i, 1]), 0.0),
                                        (float(out.agent_size[i, 1]), float(out.agent_size[i, 0]), 1.0),
                                        quat(out.agent_yaw[i]), tuple(out.agent_velocity[i]),
                                        detection_name=DEVKIT_NAME[int(out.agent_class[i])],
                                        detection_score=float(out.agent_score[i]))
                           for i in range(a, b)])
    return gt, pr


@pytest.mark.parametrize("seed", range(12))
def test_ap_and_tp_errors_equal_the_devkit(seed):
    from nuscenes.eval.common.utils import center_distance
    lab, out = scenario(seed)
    assert np.abs(lab.xy).max() < min(CLASS_RANGE.values()) / math.sqrt(2)      # no range filtering here
    res = perception_metrics(out, lab)["detection"]
    gt, pr = devkit_boxes(lab, out)
    for c, name in enumerate(("vehicle", "pedestrian", "cyclist")):
        if res["labels"][name] == 0:
            assert res["AP"][name]["mean"] is None
            continue
        for th in (0.5, 1.0, 2.0, 4.0):
            md = algo.accumulate(gt, pr, DEVKIT_NAME[c], center_distance, th)
            assert res["AP"][name][str(th)] == pytest.approx(algo.calc_ap(md, 0.1, 0.1), abs=1e-9), (name, th)
        md = algo.accumulate(gt, pr, DEVKIT_NAME[c], center_distance, 2.0)
        for ours, theirs in (("ATE", "trans_err"), ("ASE", "scale_err"), ("AOE", "orient_err"), ("AVE", "vel_err")):
            assert res["TP"][name][ours] == pytest.approx(algo.calc_tp(md, 0.1, theirs), abs=1e-9), (name, ours)
