"""Detection AP, TP errors and motion metrics (curation.metrics_perception) on hand-computed cases."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.metrics_perception import (
    average_precision,
    cummean,
    greedy_match,
    motion_errors,
    perception_metrics,
    precision_recall,
    scale_error,
    score_order,
    tp_error,
    wrap_angle,
)
from curation.oracle import Labels
from curation.outputs import PlannerOutputs

R = np.linspace(0, 1, 101)


def ap_of(p_xy, p_score, g_xy, th, p_frame=None, g_frame=None):
    p_frame = np.zeros(len(p_xy), int) if p_frame is None else p_frame
    g_frame = np.zeros(len(g_xy), int) if g_frame is None else g_frame
    m, _ = greedy_match(p_frame, p_xy, p_score, g_frame, g_xy, th)
    o = score_order(np.asarray(p_score))
    _, prec, conf = precision_recall(m[o] >= 0, np.asarray(p_score)[o], len(g_xy))
    return average_precision(prec), prec, conf, m


def expected_ap(prec_at):
    """nuScenes AP by its definition from a precision function of recall r."""
    return sum(max(prec_at(r) - 0.1, 0.0) for r in R[11:]) / 90 / 0.9


def test_ap_two_hits_then_a_false_positive():
    # 3 labels; two detections hit (recall 1/3, 2/3), the third misses: precision 1 up to recall 2/3, then 0
    g = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    p = np.array([[0.3, 0.0], [10.0, 0.4], [40.0, 0.0]])
    ap, prec, *_ = ap_of(p, [0.9, 0.8, 0.7], g, 2.0)
    np.testing.assert_allclose(prec[:67], 1.0)
    np.testing.assert_allclose(prec[67:], 0.0)
    assert ap == pytest.approx(56 / 90)                     # recall points 0.11 .. 0.66 at precision 1
    assert ap == pytest.approx(expected_ap(lambda r: 1.0 if r <= 2 / 3 else 0.0))


def test_ap_a_false_positive_first():
    g = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    p = np.array([[40.0, 0.0], [0.0, 0.3], [10.0, 0.3]])
    ap, prec, *_ = ap_of(p, [0.95, 0.9, 0.8], g, 1.0)
    # (recall, precision) = (0, 0), (1/3, 1/2), (2/3, 2/3), linear between, 0 beyond 2/3

    def curve(r):
        if r <= 1 / 3:
            return 0.5 * r * 3
        return 0.5 + (2 / 3 - 0.5) * (r - 1 / 3) * 3 if r <= 2 / 3 + 1e-12 else 0.0
    np.testing.assert_allclose(prec, [curve(r) for r in R], atol=1e-12)
    assert ap == pytest.approx(expected_ap(curve))


def test_ap_thresholds_are_strict_centre_distances():
    g = np.array([[0.0, 0.0]])
    p = np.array([[0.0, 0.7]])                             # 0.7 m from the label
    assert ap_of(p, [0.5], g, 0.5)[0] == 0.0
    for th in (1.0, 2.0, 4.0):
        assert ap_of(p, [0.5], g, th)[0] == pytest.approx(1.0)
    assert ap_of(np.array([[0.0, 1.0]]), [0.5], g, 1.0)[0] == 0.0    # exactly at the threshold: no match


def test_greedy_matching_order_and_nearest_untaken():
    g = np.array([[0.0, 0.0], [1.5, 0.0]])
    # the best-scored detection takes its nearest label (b, 0.6 m) even though a is within reach
    m, d = greedy_match([0, 0], np.array([[0.9, 0.0], [0.2, 0.0]]), [0.9, 0.8], [0, 0], g, 2.0)
    assert m.tolist() == [1, 0] and d == pytest.approx([0.6, 0.2])
    # two detections on one label: the higher score wins, the other is a false positive though closer
    m, _ = greedy_match([0, 0], np.array([[0.0, 0.0], [0.5, 0.0]]), [0.4, 0.6], [0], g[:1], 2.0)
    assert m.tolist() == [-1, 0]
    # equal scores: the later detection goes first (the devkit's sorted(...)[::-1])
    m, _ = greedy_match([0, 0], np.array([[0.0, 0.0], [0.5, 0.0]]), [0.5, 0.5], [0], g[:1], 2.0)
    assert m.tolist() == [-1, 0]
    # labels of another frame are never matched
    m, _ = greedy_match([1], np.array([[0.0, 0.0]]), [0.5], [0], g[:1], 2.0, n_frames=2)
    assert m.tolist() == [-1]


@given(st.integers(0, 10 ** 6), st.integers(1, 6), st.integers(0, 25), st.integers(0, 25))
@settings(max_examples=60, deadline=None)
def test_vectorised_matching_equals_a_per_prediction_loop(seed, n_frames, n_pred, n_gt):
    rng = np.random.default_rng(seed)
    pf, gf = rng.integers(0, n_frames, n_pred), rng.integers(0, n_frames, n_gt)
    pxy, gxy = rng.integers(0, 6, (n_pred, 2)) * 0.5, rng.integers(0, 6, (n_gt, 2)) * 0.5   # many ties
    score = rng.integers(0, 4, n_pred) / 4
    th = float(rng.choice([0.5, 1.0, 2.0]))
    m, _ = greedy_match(pf, pxy, score, gf, gxy, th, n_frames)
    want = np.full(n_pred, -1)
    taken = set()
    for i in sorted(range(n_pred), key=lambda i: (score[i], i), reverse=True):
        best, bd = None, np.inf
        for j in range(n_gt):
            if gf[j] == pf[i] and j not in taken:
                dd = np.linalg.norm(pxy[i] - gxy[j])
                if dd < bd:
                    best, bd = j, dd
        if bd < th:
            taken.add(best)
            want[i] = best
    np.testing.assert_array_equal(m, want)


def test_translation_error_by_hand():
    # two labels, both hit at 0.3 m (score 0.9) and 0.6 m (score 0.8)
    g = np.array([[0.0, 0.0], [10.0, 0.0]])
    p = np.array([[0.3, 0.0], [10.6, 0.0]])
    _, _, conf, m = ap_of(p, [0.9, 0.8], g, 2.0)
    # recall 0.5 at score 0.9, 1 at 0.8; the confidence falls linearly from 0.9 to 0.8 between them
    np.testing.assert_allclose(conf[:51], 0.9)
    np.testing.assert_allclose(conf[100], 0.8)
    ate = tp_error(np.array([0.3, 0.6]), np.array([0.9, 0.8]), conf)
    # error at a confidence c: the cumulative mean 0.3 at 0.9, 0.45 at 0.8, linear between
    want = np.mean([0.3 if r <= 0.5 else 0.3 + 0.15 * (r - 0.5) / 0.5 for r in R[11:]])
    assert ate == pytest.approx(want)


def test_tp_error_when_recall_stays_below_the_minimum():
    conf = np.zeros(101)
    conf[:6] = 0.5                                           # max recall 0.05 < 0.1
    assert tp_error(np.array([0.2]), np.array([0.5]), conf) == 1.0
    assert tp_error(np.zeros(0), np.zeros(0), np.zeros(101)) == 1.0


def test_cummean_scale_and_angle_kernels():
    np.testing.assert_allclose(cummean(np.array([1.0, np.nan, 3.0])), [1.0, 1.0, 2.0])
    np.testing.assert_array_equal(cummean(np.array([np.nan, np.nan])), [1.0, 1.0])
    # a 4 × 2 label and a 2 × 2 prediction: intersection 4, union 8
    assert scale_error(np.array([[4.0, 2.0]]), np.array([[2.0, 2.0]]))[0] == pytest.approx(0.5)
    assert scale_error(np.array([[4.0, 2.0]]), np.array([[4.0, 2.0, 1.5]]))[0] == pytest.approx(0.0)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, 2 * np.pi - 0.1, np.pi, -3 * np.pi / 2])),
                               [0.1, 0.1, np.pi, np.pi / 2])


def test_motion_errors_by_hand():
    fut = np.stack([np.arange(1, 7) * 1.0, np.zeros(6)], -1)[None]             # (1, 6, 2)
    m0 = fut[0] + [0.0, 1.0]                                                    # 1 m off everywhere
    m1 = fut[0].copy()
    m1[3:, 1] += 3.0                                                            # exact, then 3 m off
    traj = np.stack([m0, m1])[None]                                             # (1, 2, 6, 2)
    ade, fde = motion_errors(traj, fut, np.ones((1, 6), bool))
    assert ade[0] == pytest.approx(1.0) and fde[0] == pytest.approx(1.0)        # minima over modes
    mask = np.array([[True, True, True, False, False, False]])
    ade, fde = motion_errors(traj, fut, mask)                                  # last valid step 3
    assert ade[0] == pytest.approx(0.0) and fde[0] == pytest.approx(0.0)


def labels_of(frames):
    """Labels from per-frame lists of (cls, x, y, fut (6, 2) or None, lidar points)."""
    rows = [r for f in frames for r in f]
    A = len(rows)
    fut = np.zeros((A, 6, 2))
    mask = np.zeros((A, 6), bool)
    for i, r in enumerate(rows):
        if r[3] is not None:
            fut[i], mask[i] = r[3], True
    return Labels(sample_token=[f"t{i}" for i in range(len(frames))],
                  offsets=np.concatenate([[0], np.cumsum([len(f) for f in frames])]),
                  cls=[r[0] for r in rows], category=["x"] * A, instance=[f"i{i}" for i in range(A)],
                  xy=[[r[1], r[2]] for r in rows], size=np.tile([4.0, 2.0], (A, 1)), yaw=np.zeros(A),
                  fut=fut, fut_mask=mask, fut_yaw=np.zeros((A, 6)), num_lidar_pts=[r[4] for r in rows])


def outputs_of(tokens, frames, K=2):
    """Outputs from per-frame lists of (cls, x, y, score, traj (K, 6, 2))."""
    rows = [r for f in frames for r in f]
    A = len(rows)
    return PlannerOutputs(sample_token=tokens, ego_plan=np.zeros((len(tokens), 3, 6, 2)),
                          agent_offsets=np.concatenate([[0], np.cumsum([len(f) for f in frames])]),
                          agent_xy=np.array([[r[1], r[2]] for r in rows]).reshape(A, 2),
                          agent_score=[r[3] for r in rows], agent_class=[r[0] for r in rows],
                          agent_traj=np.array([r[4] for r in rows]).reshape(A, K, 6, 2),
                          agent_mode_prob=np.full((A, K), 1.0 / K))


def line(x0, y0, vx):
    return np.stack([x0 + vx * 0.5 * np.arange(1, 7), np.full(6, y0)], -1)


def test_perception_metrics_end_to_end():
    lab = labels_of([
        [(0, 10.0, 0.0, line(10, 0, 2.0), 50), (1, 5.0, 3.0, line(5, 3, 1.0), 10),
         (1, 45.0, 0.0, None, 10),                                   # pedestrian beyond 40 m: not counted
         (0, 20.0, 0.0, None, 0)],                                   # no LiDAR point: not counted
        [(0, -8.0, 2.0, line(-8, 2, -1.0), 30)],
    ])
    exact = np.stack([line(10, 0, 2.0), line(10, 0, 2.0) + [0.0, 3.0]])         # mode 0 exact
    out = outputs_of(["t1", "t0", "other"], [
        [(0, -8.3, 2.0, 0.7, np.stack([line(-8, 2, -1.0) + [0.0, 2.5]] * 2))],   # 0.3 m off; FDE 2.5: a miss
        [(0, 10.0, 0.0, 0.9, exact), (1, 5.0, 3.0, 0.8, np.stack([line(5, 3, 1.0) + [1.0, 0.0]] * 2)),
         (1, 45.0, 0.0, 0.99, np.zeros((2, 6, 2))), (0, 30.0, 0.0, 0.1, np.zeros((2, 6, 2)))],
        [(0, 0.0, 0.0, 1.0, np.zeros((2, 6, 2)))],                   # a frame without labels: ignored
    ])
    res = perception_metrics(out, lab)
    det, mo = res["detection"], res["motion"]
    assert res["frames"] == 2
    assert det["labels"] == {"vehicle": 2, "pedestrian": 1, "cyclist": 0}
    assert det["predictions"] == {"vehicle": 3, "pedestrian": 1, "cyclist": 0}
    # vehicles: hits at scores 0.9 and 0.7 (recall 1/2, 1), then the 0.1 one misses: precision 1, and
    # 2/3 at recall exactly 1 (the last point there, as np.interp takes it)
    ap_vehicle = expected_ap(lambda r: 1.0 if r < 1 else 2 / 3)
    assert ap_vehicle == pytest.approx((89 * 0.9 + 2 / 3 - 0.1) / 81)
    for th in ("0.5", "1.0", "2.0", "4.0"):
        assert det["AP"]["vehicle"][th] == pytest.approx(ap_vehicle)
        assert det["AP"]["pedestrian"][th] == pytest.approx(1.0)
    assert det["AP"]["cyclist"] == {"0.5": None, "1.0": None, "2.0": None, "4.0": None, "mean": None}
    assert det["mAP"] == pytest.approx((ap_vehicle + 1.0) / 2)
    want_ate = np.mean([0.0 if r <= 0.5 else 0.15 * (r - 0.5) / 0.5 for r in R[11:]])
    assert det["TP"]["vehicle"]["ATE"] == pytest.approx(want_ate)        # 0 m at 0.9, 0.3 m at 0.7
    assert det["TP"]["pedestrian"]["ATE"] == pytest.approx(0.0)
    assert det["TP"]["cyclist"]["ATE"] is None
    assert set(det["TP"]["vehicle"]) == {"ATE"}                          # the outputs carry no sizes
    assert mo["vehicle"] == {"minADE": pytest.approx(1.25), "minFDE": pytest.approx(1.25), "MR": 0.5, "agents": 2}
    assert mo["pedestrian"] == {"minADE": pytest.approx(1.0), "minFDE": pytest.approx(1.0), "MR": 0.0, "agents": 1}
    assert mo["cyclist"]["agents"] == 0 and mo["cyclist"]["minADE"] is None
    assert mo["all"]["agents"] == 3 and mo["all"]["MR"] == pytest.approx(1 / 3)
    assert mo["modes"] == 2


@dataclass(frozen=True)
class WithBoxes(PlannerOutputs):
    """Outputs that also carry sizes and headings (as a detector's would; velocities are a field of
    PlannerOutputs itself)."""

    agent_size: np.ndarray | None = None
    agent_yaw: np.ndarray | None = None


def test_tp_errors_where_the_outputs_carry_the_fields():
    lab = labels_of([[(0, 10.0, 0.0, line(10, 0, 2.0), 5)]])      # size 4 × 2, yaw 0, velocity (2, 0)
    base = outputs_of(["t0"], [[(0, 10.0, 0.0, 0.9, np.zeros((2, 6, 2)))]])
    kw = {f: getattr(base, f) for f in PlannerOutputs.__dataclass_fields__ if f != "agent_velocity"}
    out = WithBoxes(**kw, agent_size=np.array([[2.0, 2.0]]), agent_yaw=np.array([0.5]),
                    agent_velocity=np.array([[2.0, 1.0]]))
    tp = perception_metrics(out, lab)["detection"]["TP"]["vehicle"]
    assert tp == {"ATE": pytest.approx(0.0), "ASE": pytest.approx(0.5), "AOE": pytest.approx(0.5),
                  "AVE": pytest.approx(1.0)}


def test_no_common_frame_is_an_error():
    from curation.errors import ActiveADError
    lab = labels_of([[(0, 1.0, 0.0, None, 1)]])
    with pytest.raises(ActiveADError, match="none of the 1 output frames has labels"):
        perception_metrics(outputs_of(["zz"], [[]]), lab)


def test_evaluate_reports_perception_for_a_perfect_detector(pool, dataset, tmp_path, capsys, monkeypatch):
    """`activead evaluate` on outputs that repeat the Oracle's val labels: AP 1, ATE 0, minADE 0."""
    import json

    from curation.oracle import Oracle
    from curation.outputs import save_outputs
    from tests.integration.test_select_cli import run

    val = pool.split("val")
    lab = Oracle(pool).labels(val.clip_ids)
    rows = pool.rows_for_tokens(lab.sample_token)
    out = PlannerOutputs(sample_token=lab.sample_token, ego_plan=np.repeat(pool.ego_fut[rows][:, None], 3, 1),
                         agent_offsets=lab.offsets, agent_xy=lab.xy, agent_score=np.ones(lab.cls.size),
                         agent_class=lab.cls, agent_traj=lab.fut[:, None], agent_mode_prob=np.ones((lab.cls.size, 1)))
    path = str(tmp_path / "perfect.npz")
    save_outputs(path, out)
    root, version, _ = dataset
    code, stdout, err = run(["evaluate", "--outputs", path, "--dataroot", root, "--version", version, "--json"],
                            capsys, monkeypatch)
    assert code == 0, err
    p = json.loads(stdout)["perception"]
    assert p["frames"] == lab.n_frames and p["motion"]["modes"] == 1
    for name in ("vehicle", "pedestrian", "cyclist"):
        assert p["detection"]["labels"][name] > 0
        assert p["detection"]["AP"][name]["mean"] == pytest.approx(1.0)
        assert p["detection"]["TP"][name]["ATE"] == pytest.approx(0.0, abs=1e-6)
        assert p["motion"][name]["minADE"] == pytest.approx(0.0, abs=1e-6) and p["motion"][name]["MR"] == 0.0
    assert p["detection"]["mAP"] == pytest.approx(1.0)
    code, stdout, err = run(["evaluate", "--outputs", path, "--dataroot", root, "--version", version],
                            capsys, monkeypatch)
    assert code == 0, err
    assert "detection AP (nuScenes centre distance)" in stdout and "mean (mAP)" in stdout
    assert "motion over K = 1 modes" in stdout
