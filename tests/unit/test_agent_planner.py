"""agent-bev (the ego–agent interaction planner), the optimiser-step floor, label-free training,
devices and device-independent checkpoints."""

import numpy as np
import pytest
import torch

from curation.oracle import Oracle
from curation.planner import FittedPlanner, get_planner
from model.agent_bev import AgentBEVPlanner, collision_loss
from model.common import DeviceError
from model.lidar_bev import LidarBEVPlanner
from model.net import AgentBEVNet, bev_input
from tests.builder import clip_of as _clip

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


def test_agent_bev_contract_seed_checkpoint_and_cpu_weights(pool, tmp_path):
    train = [_clip(pool, "scene-0001"), _clip(pool, "scene-0004")]
    oracle = Oracle(pool)
    a = AgentBEVPlanner(epochs=1, min_steps=3).fit(pool, train, oracle, seed=5)
    assert isinstance(a, FittedPlanner) and oracle.revealed == set(train)
    assert a.history[-1]["steps"] == 3                     # max(1 epoch × 1 batch, min_steps 3)
    b = AgentBEVPlanner(epochs=1, min_steps=3).fit(pool, train, Oracle(pool), seed=5)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    clips = [_clip(pool, "scene-0003"), _clip(pool, "scene-0005")]
    out = a.predict(pool, clips)
    assert out.ego_plan.shape == (45, 3, 6, 2) and out.embedding.shape == (45, 128)
    np.testing.assert_allclose(out.agent_mode_prob.sum(1), 1.0, atol=1e-4)
    path = str(tmp_path / "agent.pt")
    a.save(path)
    raw = torch.load(path, weights_only=True)              # no map_location: as saved
    assert raw["planner"] == "agent-bev" and "device" not in raw["config"]
    assert '"min_steps": 3' in raw["config"]
    assert all(v.device.type == "cpu" for v in raw["state"].values())
    c = get_planner("agent-bev", device="cpu").load(path)
    np.testing.assert_array_equal(c.predict(pool, clips).ego_plan, out.ego_plan)
    with pytest.raises(Exception, match="planner"):
        LidarBEVPlanner().load(path)


def test_step_floor_extends_short_trainings_and_zero_keeps_epochs(pool):
    cid = _clip(pool, "scene-0001")                       # 40 frames: 10 per epoch at stride 4
    f = LidarBEVPlanner(epochs=2, batch_size=4, min_steps=0).fit(pool, [cid], Oracle(pool), seed=0)
    assert [h["steps"] for h in f.history] == [3, 6]      # ceil(10 / 4) per epoch
    g = LidarBEVPlanner(epochs=2, batch_size=4, min_steps=8).fit(pool, [cid], Oracle(pool), seed=0)
    assert [h["steps"] for h in g.history] == [3, 6, 8]   # a third epoch, cut at the floor


def test_label_free_training_reveals_nothing(pool):
    train = [_clip(pool, "scene-0001")]
    oracle = Oracle(pool)
    f = AgentBEVPlanner(epochs=1, min_steps=0, labels=False).fit(pool, train, oracle, seed=0)
    assert oracle.cost == 0 and not oracle.revealed
    assert f.predict(pool, train).ego_plan.shape == (40, 3, 6, 2)


def test_interaction_head_starts_at_the_lidar_bev_plan_and_sees_agents():
    torch.manual_seed(0)
    net = AgentBEVNet(width=8, modes=6, n_agents=4).eval()
    bev = torch.zeros(2, 128, 128, dtype=torch.uint8)
    ego = torch.tensor([[0.8, 0, 0, 0, 0, 1], [0.8, 0, 0, 0, 0, 1]], dtype=torch.float32)
    out = net(bev_input(bev), ego)
    torch.testing.assert_close(out["plan"], out["anchor"])     # zero-initialised residual
    assert out["agents"]["traj"].shape == (2, 4, 6, 6, 2)
    torch.nn.init.normal_(net.refine[-1].weight)               # a trained head reads the agent tokens
    p0 = net(bev_input(bev), ego)["plan"]
    bev[:, 80:84, 62:66] = 0xFF                                # an object 8 m ahead
    assert not torch.allclose(net(bev_input(bev), ego)["plan"], p0)


def test_collision_loss_hinges_on_the_margin():
    plan = torch.zeros(1, 6, 2)
    traj = torch.zeros(1, 2, 2, 6, 2)
    traj[0, 0, 1, :, 0] = 1.0        # agent 0: its likely mode 1 m ahead of every waypoint
    traj[0, 1, :, :, 0] = 10.0       # agent 1: 10 m away
    agents = {"traj": traj, "prob": torch.tensor([[[0.2, 0.8], [0.5, 0.5]]]), "score": torch.tensor([[0.9, 0.9]])}
    assert float(collision_loss(plan, agents, margin=3.0, score_min=0.3)) == pytest.approx(6 * 2.0, rel=1e-3)
    agents["score"] = torch.tensor([[0.1, 0.9]])                # below the score threshold: ignored
    assert float(collision_loss(plan, agents, margin=3.0, score_min=0.3)) == 0.0


@no_cuda
@pytest.mark.parametrize("name", ["lidar-bev", "agent-bev", "motion-bev", "ego-mlp", "constant-velocity"])
def test_cuda_without_cuda_is_a_one_line_error(name):
    with pytest.raises(DeviceError, match="CUDA is not available") as e:
        get_planner(name, device="cuda")
    assert "\n" not in str(e.value)
    with pytest.raises(DeviceError, match="not one of auto, cpu, cuda"):
        get_planner(name, device="tpu")
