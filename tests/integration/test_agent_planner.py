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


@pytest.mark.parametrize("planner", ["agent-bev", "motion-bev"])
def test_agent_aware_planners_stop_for_a_stopped_car_the_ego_mlp_cannot(stop_pool, planner):
    pool, kinds = stop_pool
    fr = pool.frames
    amb = np.flatnonzero(fr["frame_idx"].to_numpy() < AMBIGUOUS)       # same ego state in both kinds
    scene = pool.clips.loc[fr["clip_id"].to_numpy()[amb], "scene_name"].to_numpy()
    stop = np.array([kinds[n] == "stop" for n in scene])
    val = pool.clips.loc[fr["clip_id"].to_numpy()[amb], "split"].to_numpy() == "val"
    train = pool.split("train").clip_ids
    gt = pool.ego_fut[amb, 5, 0]                                          # x at +3 s
    cmd = pool.command_index[amb]
    errs = {}
    for name, kw in (("ego-mlp", {}), (planner, dict(epochs=30, frame_stride=1, batch_size=32, min_steps=0))):
        o = get_planner(name, **kw).fit(pool, train, Oracle(pool), seed=0).predict(pool, pool.clip_ids)
        x3 = o.ego_plan[amb, cmd, 5, 0]
        errs[name] = float(np.abs(x3 - gt)[val].mean())
        if name == planner:
            # on the held-out scenes: short of the car where it stands, at speed where the lane is clear
            assert (x3[val & stop] < gt[val & stop] + 2.5).all(), (x3[val & stop], gt[val & stop])
            assert (x3[val & ~stop] > 22.0).all(), x3[val & ~stop]
    assert errs["ego-mlp"] > 3.0 and errs[planner] < errs["ego-mlp"] / 4, errs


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
