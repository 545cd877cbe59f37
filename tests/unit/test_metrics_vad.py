"""metric="vad": VAD's planning metric, its cv2 rasterisation, its frames, and where it differs from
the geometric metric (hand-computed cases)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation import metrics, metrics_vad
from curation.errors import ActiveADError
from curation.oracle import Labels, Oracle
from curation.outputs import PlannerOutputs
from curation.raster import fill_poly_cells, line_cells
from curation.vad import ego_plan_to_lidar, lidar_plan_to_ego, vad_to_outputs
from tests.builder import LIDAR_Q, LIDAR_T

cv2 = pytest.importorskip("cv2", reason="opencv-python-headless is installed by scripts/bootstrap.sh --dev")


# ----------------------------------------------------------------------------- cv2.fillPoly port
def _cv2_fill(pts, w=200, h=200):
    img = np.zeros((h, w), np.uint8)
    cv2.fillPoly(img, [np.asarray(pts, np.int32)], 1)
    return img


def _ours(pts, w=200, h=200):
    img = np.zeros((h, w), np.uint8)
    _, r, c = fill_poly_cells(np.asarray(pts)[None], w, h)
    img[r, c] = 1
    return img


@settings(max_examples=300, deadline=None)
@given(pts=st.lists(st.tuples(st.integers(-40, 240), st.integers(-40, 240)), min_size=4, max_size=4))
def test_fill_poly_matches_cv2_on_any_quad(pts):
    np.testing.assert_array_equal(_ours(pts), _cv2_fill(pts))


@settings(max_examples=300, deadline=None)
@given(cx=st.floats(-30, 230), cy=st.floats(-30, 230), length=st.floats(0.2, 40), width=st.floats(0.2, 8),
       yaw=st.floats(-math.pi, math.pi))
def test_fill_poly_matches_cv2_on_rounded_rectangles(cx, cy, length, width, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                        [length / 2, -width / 2]]) @ np.array([[c, s], [-s, c]]) + [cx, cy]
    pts = np.round(corners).astype(np.int64)
    np.testing.assert_array_equal(_ours(pts), _cv2_fill(pts))


@settings(max_examples=200, deadline=None)
@given(a=st.lists(st.integers(-50, 250), min_size=4, max_size=4))
def test_line_cells_match_cv2_line(a):
    img = np.zeros((200, 200), np.uint8)
    cv2.line(img, (a[0], a[1]), (a[2], a[3]), 1, lineType=8)
    _, r, c = line_cells(np.array(a[:1]), np.array(a[1:2]), np.array(a[2:3]), np.array(a[3:4]), 200, 200)
    mine = np.zeros_like(img)
    mine[r, c] = 1
    np.testing.assert_array_equal(mine, img)


def test_fill_includes_edges_beyond_cell_centres():
    # a 1 x 1 cell square with rounded corners (2, 2)-(3, 3): cv2 fills all 4 lattice points it touches
    assert _ours([[2, 2], [3, 2], [3, 3], [2, 3]]).sum() == 4


# ----------------------------------------------------------------------------- ego footprint
def test_ego_cells_are_vads():
    rc = metrics_vad.ego_cells()
    assert len(rc) == 32
    assert (rc[:, 0].min(), rc[:, 0].max(), rc[:, 1].min(), rc[:, 1].max()) == (97, 104, 98, 101)
    skimage = pytest.importorskip("skimage.draw")
    H, W = metrics_vad.EGO_LENGTH, metrics_vad.EGO_WIDTH
    pts = np.array([[-H / 2 + 0.5, W / 2], [H / 2 + 0.5, W / 2], [H / 2 + 0.5, -W / 2], [-H / 2 + 0.5, -W / 2]])
    pts = (pts - (-49.75)) / 0.5
    pts[:, [0, 1]] = pts[:, [1, 0]]
    rr, cc = skimage.polygon(pts[:, 1], pts[:, 0])
    assert {tuple(x) for x in rc} == set(zip(rr.tolist(), cc.tolist(), strict=True))


def test_ego_footprint_lattice_points():
    # at the origin the ego covers image rows 96..103 and columns 98..101: lattice points forward
    # -1.5 .. 2.0 m and right -1.0 .. 0.5 m of the LiDAR, i.e. 0.25 m further left than the box
    r, c = metrics_vad.ego_grid_index(np.zeros((1, 1, 2), np.float32))
    fwd = 50 - 0.5 * r[0, 0]
    right = 0.5 * c[0, 0] - 50
    assert (fwd.min(), fwd.max(), right.min(), right.max()) == (-1.5, 2.0, -1.0, 0.5)


# ----------------------------------------------------------------------------- where vad and geometric differ
def _vad_hits(x, y, dx, dy):
    """Does an axis-aligned box (LiDAR frame: centre x right, y forward; extents dx, dy) at step 0
    hit VAD's ego box when the plan stays at the origin?"""
    agents = {"frame": np.zeros(1, np.int64), "xy": np.array([[x, y]], np.float32),
              "yaw": np.zeros(1, np.float32), "wl": np.array([[dy, dx]], np.float32),
              "fut_step": np.zeros((1, 6, 2), np.float32), "fut_yaw_step": np.zeros((1, 6), np.float32),
              "fut_mask": np.eye(6, dtype=np.float32)[:1]}
    occ = metrics_vad.occupancy(agents, 1)
    return bool(metrics_vad.collide(np.zeros((1, 6, 2), np.float32), occ)[0, 0])


def _geometric_hits(fwd, left, dfwd, dleft):
    """The same for the geometric metric (ego frame, x forward, y left, the plan at the origin)."""
    occ = metrics.occupancy(np.array([[[fwd, left]] * 6]), np.eye(6, dtype=bool)[:1],
                            np.array([[dfwd, dleft]]), np.zeros((1, 6)), np.zeros(1, np.int64), 1)
    return bool(metrics.collide_translated(np.zeros((1, 6, 2)), occ)[0, 0])


LEVER = LIDAR_T[0]     # the fixture's (and the simulated pool's) LiDAR: 0.944 m ahead of the ego origin


def _both(fwd, left, size=0.6, side=0.3):
    """One physical 0.3 m (sideways) x 0.6 m box at (fwd, left) of the ego origin, in both metrics."""
    return (_vad_hits(x=-left, y=fwd - LEVER, dx=side, dy=size),
            _geometric_hits(fwd=fwd, left=left, dfwd=size, dleft=side))


def test_vad_ego_footprint_sits_left():
    # VAD's footprint covers the lattice columns 1.0 m left .. 0.5 m right of the LiDAR; the box
    # is 1.85 m wide (0.925 m each side)
    assert _both(fwd=1.444, left=1.05) == (True, False)     # left of the box: VAD collides
    assert _both(fwd=1.444, left=-1.05) == (False, False)   # the mirror image on the right: neither


def test_vad_ego_box_is_ahead_by_the_lever_arm():
    # VAD's box is 0.5 m ahead of the LiDAR (lattice rows -1.5 .. 2.0 m of it), the geometric box
    # 0.5 m ahead of the ego origin (-1.542 .. 2.542 m): 0.944 m apart
    assert _both(fwd=3.0, left=0.25) == (True, False)
    assert _both(fwd=-1.4, left=0.25) == (False, True)


def test_fill_poly_covers_more_than_cell_centres():
    # cv2 fills between corners rounded to the lattice, edges included: a car covers ~1.4x the
    # cells whose centre lies inside it
    rng = np.random.default_rng(0)
    ratio = []
    for _ in range(50):
        x, y, yaw = rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-np.pi, np.pi)
        corners = metrics_vad.agent_corners([x], [y], [yaw], [4.6], [1.9])
        _, r, c = fill_poly_cells(corners, 200, 200)
        n_vad = len(set(zip(r.tolist(), c.tolist(), strict=True)))
        n_geo = len(metrics.rect_cells(np.array([[x, y]]), np.array([[4.6, 1.9]]), np.array([yaw]))[0])
        ratio.append(n_vad / n_geo)
    assert 1.2 < np.mean(ratio) < 1.7
    # a box 2.2 .. 2.4 m ahead of the LiDAR holds no lattice point of VAD's footprint (front row
    # 2.0 m), but its corners round onto that row
    assert _vad_hits(x=0.0, y=2.3, dx=0.6, dy=0.2)
    assert not _vad_hits(x=0.0, y=2.6, dx=0.6, dy=0.2)


# ----------------------------------------------------------------------------- frames, filters, chains
def test_lidar_future_is_the_sensor_path(pool):
    val = pool.split("val")
    rows = np.flatnonzero(val.ego_fut_mask.all(1))
    fut, cmd = metrics_vad.lidar_future(val, rows)
    # the fixture's LiDAR is 0.944 m ahead of the ego origin and yaw -90°: on a straight path the
    # LiDAR path equals the ego path, rotated (x right = -left, y = forward)
    yaw = val.frames["yaw"].to_numpy()
    straight = np.abs(np.diff(yaw)).max() < 1e-9
    if straight:
        np.testing.assert_allclose(fut[..., 1], val.ego_fut[rows, :, 0], atol=1e-5)
    assert fut.dtype == np.float32 and cmd.shape == (len(rows),)


def test_next_chain_is_followed_across_a_gap():
    # one agent at frame 0, its next annotation two key frames later (a gap), then nothing
    A = 1
    lab = Labels(sample_token=["f0"], offsets=[0, A], cls=[0], category=["vehicle.car"], instance=["i"],
                 xy=[[5.0, 0.0]], size=[[4.0, 2.0]], yaw=[0.0], fut=np.zeros((A, 6, 2)), fut_mask=np.zeros((A, 6)),
                 fut_yaw=np.zeros((A, 6)), num_lidar_pts=[5], translation=[[5.0, 0.0, 0.0]],
                 rotation=[[1.0, 0, 0, 0]], wlh=[[2.0, 4.0, 1.5]],
                 chain_translation=np.tile([[[7.0, 0.0, 0.0]]], (1, 6, 1)), chain_rotation=np.tile([[[1.0, 0, 0, 0]]], (1, 6, 1)),
                 chain_mask=[[True, False, True, True, True, True]])

    class _P:   # a pool of one frame at the origin with the fixture's LiDAR
        import pandas as pd
        frames = pd.DataFrame({"x": [0.0], "y": [0.0], "z": [0.0]})
        ego_rotation = np.array([[1.0, 0, 0, 0]])
        lidar2ego_translation = np.array([LIDAR_T])
        lidar2ego_rotation = np.array([LIDAR_Q])

    ag = metrics_vad.vad_agents(_P, lab, np.zeros(1, np.int64))
    # the box in the LiDAR frame: 5 - 0.944 m forward; the chain's one step (to 7 m) then stops
    np.testing.assert_allclose(ag["xy"][0], [0.0, 5 - 0.943713], atol=1e-6)
    np.testing.assert_allclose(ag["fut_step"][0, 0], [0.0, 2.0], atol=1e-6)
    np.testing.assert_array_equal(ag["fut_mask"][0], [1, 0, 0, 0, 0, 0])
    assert abs(float(ag["yaw"][0]) - math.pi / 2) < 1e-6          # facing forward = +y in the LiDAR frame


def test_vad_needs_raw_boxes(pool):
    val = pool.split("val")
    lab = Oracle(pool).labels(val.clip_ids)
    bare = Labels(**{k: getattr(lab, k) for k in ("sample_token", "offsets", "cls", "category", "instance", "xy",
                                                     "size", "yaw", "fut", "fut_mask", "fut_yaw", "num_lidar_pts")})
    out = _outputs(val, np.repeat(val.ego_fut[:, None], 3, 1))
    with pytest.raises(Exception, match="raw boxes"):
        metrics.evaluate(val, out, bare, metric="vad")
    with pytest.raises(Exception, match="unknown metric"):
        metrics.evaluate(val, out, lab, metric="exact")


# ----------------------------------------------------------------------------- plan frames
def _vad_like_paths(rng, n):
    out = []
    for _ in range(n):
        v, w = rng.choice([0.0, 0.02, 0.5, 3.0, 9.0, 16.0]), rng.uniform(-0.6, 0.6)
        th = w * 0.5 * np.arange(1, 7)
        step = v * 0.5 * np.stack([np.cos(th), np.sin(th)], -1)
        out.append(np.cumsum(step, 0))
    return np.array(out)


def test_ego_lidar_plan_round_trip():
    rng = np.random.default_rng(0)
    o = _vad_like_paths(rng, 300)
    q = ego_plan_to_lidar(o, LIDAR_T, LIDAR_Q)
    np.testing.assert_allclose(lidar_plan_to_ego(q, LIDAR_T, LIDAR_Q), o, atol=1e-9)
    # straight ahead: the LiDAR path is the ego path in LiDAR axes (no lever-arm term)
    line = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], -1)[None]
    np.testing.assert_allclose(ego_plan_to_lidar(line, LIDAR_T, LIDAR_Q), line[..., ::-1] * [[1, 1]], atol=1e-12)
    # a turn: the lever arm turns with the car, so the LiDAR path is not the rotated ego path
    turn = o[np.argmax(np.abs(o[:, -1, 1]))][None]
    rotated_only = np.stack([-turn[..., 1], turn[..., 0]], -1)
    assert np.abs(ego_plan_to_lidar(turn, LIDAR_T, LIDAR_Q) - rotated_only).max() > 0.05


def test_import_vad_plan_round_trip():
    """A VAD plan converted in (import-vad) and back (what metric 'vad' scores) is unchanged."""
    rng = np.random.default_rng(1)
    q_cum = ego_plan_to_lidar(_vad_like_paths(rng, 3 * 8).reshape(8, 3, 6, 2), LIDAR_T, LIDAR_Q)
    steps = np.diff(np.concatenate([np.zeros((8, 3, 1, 2)), q_cum], 2), axis=2)
    results = [{"pts_bbox": {"boxes_3d": np.zeros((0, 9)), "scores_3d": np.zeros(0), "labels_3d": np.zeros(0, int),
                             "trajs_3d": np.zeros((0, 6, 12)), "ego_fut_preds": s}} for s in steps]
    infos = [{"token": f"t{i}", "timestamp": i, "lidar2ego_translation": list(LIDAR_T),
              "lidar2ego_rotation": list(LIDAR_Q)} for i in range(8)]
    out, _ = vad_to_outputs(results, infos)
    back = ego_plan_to_lidar(out.ego_plan.astype(np.float64), LIDAR_T, LIDAR_Q)
    np.testing.assert_allclose(back, np.cumsum(steps, 2), atol=1e-5)      # outputs hold float32


def test_import_vad_keeps_box_velocities_in_ego_axes():
    """boxes_3d's vx, vy (m/s, LiDAR frame) come in rotated by lidar2ego (not shifted); 7-dim boxes or a
    NaN velocity import none."""
    from curation.vad import quat_matrix
    box = np.array([[5.0, 1.0, 0.0, 2.0, 4.0, 1.5, 0.0, 3.0, -1.0]])

    def one(boxes):
        res = [{"pts_bbox": {"boxes_3d": boxes, "scores_3d": np.array([0.9]), "labels_3d": np.array([0]),
                             "trajs_3d": np.zeros((1, 6, 12)), "ego_fut_preds": np.zeros((3, 6, 2))}}]
        inf = [{"token": "t0", "timestamp": 0, "lidar2ego_translation": list(LIDAR_T),
                "lidar2ego_rotation": list(LIDAR_Q)}]
        return vad_to_outputs(res, inf)[0]
    out = one(box)
    want = (quat_matrix(np.asarray(LIDAR_Q, np.float64)) @ np.array([3.0, -1.0, 0.0]))[:2]
    np.testing.assert_allclose(out.agent_velocity, want[None], atol=1e-6)
    assert np.hypot(*out.agent_velocity[0]) == pytest.approx(np.hypot(3.0, -1.0), rel=1e-6)
    assert abs(out.agent_velocity[0, 0] - 3.0) > 0.5  # the fixture's LiDAR is turned: the axes differ
    assert one(box[:, :7]).agent_velocity is None
    assert one(np.where(np.arange(9) == 7, np.nan, box)).agent_velocity is None


# ----------------------------------------------------------------------------- against VAD's own recipe
def _outputs(pool, plans):
    F = len(pool.frames)
    return PlannerOutputs(sample_token=pool.frames["sample_token"].to_numpy().astype(str), ego_plan=plans,
                          agent_offsets=np.zeros(F + 1), agent_xy=np.zeros((0, 2)), agent_score=np.zeros(0),
                          agent_class=np.zeros(0), agent_traj=np.zeros((0, 6, 6, 2)), agent_mode_prob=np.zeros((0, 6)))


# ----------------------------------------------------------------------------- the CLI
def test_cli_evaluate_metric(dataset, pool, tmp_path):
    import json

    from typer.testing import CliRunner

    import curation.cli  # noqa: F401  (registers the commands)
    from curation.cli.app import app
    from curation.outputs import save_outputs

    root, version, _ = dataset
    val = pool.split("val")
    path = str(tmp_path / "o.npz")
    save_outputs(path, _outputs(val, np.repeat(val.ego_fut[:, None], 3, 1).astype(np.float32)))
    args = ["evaluate", "--outputs", path, "--dataroot", root, "--version", version]
    runner = CliRunner()
    got = {}
    for m in ("vad", "geometric"):
        r = runner.invoke(app, [*args, "--json", "--metric", m])
        assert r.exit_code == 0, r.output
        got[m] = json.loads(r.output)
        assert got[m]["metric"] == m and got[m]["frames"] == 34
    # the recorded ego path is exact in our frame; in VAD's it is off by the plan-heading estimate
    assert got["geometric"]["L2"]["avg"] < 1e-5 < got["vad"]["L2"]["avg"] < 0.05
    with pytest.raises(ActiveADError, match="--metric must be one of vad, geometric, got 'exact'"):
        runner.invoke(app, [*args, "--metric", "exact"], catch_exceptions=False)
    assert "metric vad" in runner.invoke(app, args).output     # the default


def test_evaluate_on_the_train_split_says_why_it_refuses(dataset, pool, tmp_path):
    """It used to end in the Oracle's 'call Oracle.reveal first', which a command line cannot do."""
    from typer.testing import CliRunner

    import curation.cli  # noqa: F401  (registers the commands)
    from curation.cli.app import app
    from curation.outputs import save_outputs

    root, version, _ = dataset
    train = pool.split("train")
    path = str(tmp_path / "o.npz")
    save_outputs(path, _outputs(train, np.repeat(train.ego_fut[:, None], 3, 1).astype(np.float32)))
    r = CliRunner().invoke(app, ["evaluate", "--outputs", path, "--dataroot", root, "--version", version,
                                 "--split", "train"])
    assert r.exit_code != 0
    assert "--split train: evaluate reads the labels of a held-out split (test, val)" in str(r.exception)
