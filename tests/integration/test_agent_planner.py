"""agent-bev and motion-bev end to end: a case only the agents explain (a stopped car ahead), and the CLI's
--device on a machine without CUDA."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from curation.oracle import Oracle
from curation.planner import get_planner
from curation.pool import load_nuscenes
from tests.stopped_car import AMBIGUOUS, build_stopped_car

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def stop_pool(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("stopped-car"))
    kinds = build_stopped_car(root)
    return load_nuscenes(root, "v1.0-test"), kinds


@pytest.fixture(scope="module")
def stop_case(stop_pool):
    """(pool, held-out mask, stop mask, +3 s ground-truth x (m), command index, rows) over the frames
    whose ego state is the same in both kinds of scene."""
    pool, kinds = stop_pool
    fr = pool.frames
    amb = np.flatnonzero(fr["frame_idx"].to_numpy() < AMBIGUOUS)       # same ego state in both kinds
    scene = pool.clips.loc[fr["clip_id"].to_numpy()[amb], "scene_name"].to_numpy()
    stop = np.array([kinds[n] == "stop" for n in scene])
    val = pool.clips.loc[fr["clip_id"].to_numpy()[amb], "split"].to_numpy() == "val"
    return pool, val, stop, pool.ego_fut[amb, 5, 0], pool.command_index[amb], amb


def _x3(case, name, **kw):
    """The planner's x (m) at +3 s on the ambiguous frames, for their command."""
    pool, _, _, _, cmd, amb = case
    o = get_planner(name, **kw).fit(pool, pool.split("train").clip_ids, Oracle(pool), seed=0).predict(pool, pool.clip_ids)
    return o.ego_plan[amb, cmd, 5, 0]


def _held_out_error(case, x3) -> float:
    _, val, _, gt, _, _ = case
    return float(np.abs(x3 - gt)[val].mean())


@pytest.fixture(scope="module")
def ego_mlp_error(stop_case):
    return _held_out_error(stop_case, _x3(stop_case, "ego-mlp"))


STOP_KW = dict(epochs=30, frame_stride=1, batch_size=32, min_steps=0)


def test_agent_bev_stops_for_a_stopped_car_the_ego_mlp_cannot(stop_case, ego_mlp_error):
    _, val, stop, gt, _, _ = stop_case
    x3 = _x3(stop_case, "agent-bev", **STOP_KW)
    # on the held-out scenes: short of the car where it stands, at speed where the lane is clear
    assert (x3[val & stop] < gt[val & stop] + 2.5).all(), (x3[val & stop], gt[val & stop])
    assert (x3[val & ~stop] > 22.0).all(), x3[val & ~stop]
    err = _held_out_error(stop_case, x3)
    assert ego_mlp_error > 3.0 and err < ego_mlp_error / 4, (err, ego_mlp_error)


def test_motion_bevs_plan_head_reads_the_stopped_car(stop_case, ego_mlp_error):
    """motion-bev has no collision loss and does not meet agent-bev's per-frame bound on this case
    (seed 0: 3 of 8 held-out stop frames end 2.6-3.5 m past it). What it must show: its plan head's
    detections explain the stop, so it beats the same planner without them (agent_plan 0) and the
    ego-MLP. Held-out error at +3 s, seeds 0 / 1 / 2 when written: 0.72 / 2.27 / 0.62 m against
    1.05 / 3.66 / 2.42 m without the detections; the ego-MLP 4.69 m."""
    err = _held_out_error(stop_case, _x3(stop_case, "motion-bev", **STOP_KW))
    blind = _held_out_error(stop_case, _x3(stop_case, "motion-bev", agent_plan=0, **STOP_KW))
    assert err < 0.85 * blind and err < ego_mlp_error / 4, (err, blind, ego_mlp_error)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cli_device_cuda_without_cuda_is_one_line(tmp_path, dataset, pool):
    root, version, _ = dataset
    ck = str(tmp_path / "x.pt")
    get_planner("agent-bev", epochs=1, min_steps=1).fit(pool, pool.clip_ids[:1], Oracle(pool), seed=0).save(ck)
    for args in (["train", "--planner", "agent-bev", "--all", "--out", str(tmp_path / "y.pt")],
                 ["predict", "--checkpoint", ck, "--out", str(tmp_path / "o.npz")]):
        p = subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args, "--device", "cuda",
                            "--dataroot", root, "--version", version], capture_output=True, text=True, timeout=300)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and "CUDA is not available" in lines[0], p.stderr
    p = subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", "predict", "--checkpoint", ck,
                        "--out", str(tmp_path / "o.npz"), "--device", "cpu", "--no-progress", "--dataroot", root,
                        "--version", version], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "with agent-bev" in p.stdout, p.stderr
