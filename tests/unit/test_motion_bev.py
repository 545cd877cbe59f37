"""motion-bev: the velocity head, its loss, the plan head that reads the detections, and lidar-bev
checkpoints written before these options existed."""

import json

import numpy as np
import pytest
import torch

from curation.oracle import Oracle
from curation.planner import get_planner
from model.common import CheckpointError
from model.lidar_bev import LidarBEVPlanner, losses
from model.motion_bev import MotionBEVPlanner
from model.net import N_BOX, BEVNet, bev_input, gather_cells
from tests.builder import clip_of as _clip


def _moving_blobs(n: int, rng: np.random.Generator, size: int = 64):
    """(n, S, S) uint8 BEV bit planes with one 4 × 2-cell object each: the current sweep (bit 1) at a
    random place, the previous sweeps (bits 6, 7) where it was 0.5 s and 1 s earlier; its velocity
    (n, 2) m/s at 0.5 m cells (x rows, y columns) and its flat cell on the stride-4 output grid."""
    bev = np.zeros((n, size, size), np.uint8)
    vel = rng.uniform(-4.0, 4.0, (n, 2)).round()            # m/s: a whole cell per 0.5 s
    pos = rng.integers(16, size - 20, (n, 2))
    for i in range(n):
        for bit, back in ((1, 0), (6, 1), (7, 2)):
            x, y = (pos[i] - back * vel[i]).astype(int)        # 0.5 m per cell: v · 0.5 s / 0.5 m
            bev[i, x:x + 4, y:y + 2] |= np.uint8(1 << bit)
    G = size // 4
    cell = ((pos[:, 0] + 2) // 4) * G + (pos[:, 1] + 1) // 4
    return torch.from_numpy(bev), torch.from_numpy(vel.astype(np.float32)), torch.from_numpy(cell)


def test_the_velocity_head_learns_motion_from_the_previous_sweeps():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = BEVNet(width=16, velocity=True)
    opt = torch.optim.AdamW(net.parameters(), 3e-3)
    ego = torch.zeros(64, 6)
    for _ in range(300):
        bev, vel, cell = _moving_blobs(64, rng)
        out = net(bev_input(bev), ego)
        v = net.agent_heads(gather_cells(out["feat"], cell[:, None]))["vel"][:, 0]
        loss = (v - vel).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    bev, vel, cell = _moving_blobs(256, np.random.default_rng(1))
    with torch.no_grad():
        v = net.agent_heads(gather_cells(net(bev_input(bev), torch.zeros(256, 6))["feat"], cell[:, None]))["vel"][:, 0]
    err, zero = float((v - vel).norm(dim=-1).mean()), float(vel.norm(dim=-1).mean())
    assert err < 0.35 * zero, (err, zero)                # a still-object guess is off by `zero`


def test_velocity_loss_is_l1_on_the_next_key_frame_displacement():
    net = BEVNet(width=8, velocity=True)
    feat = torch.zeros(1, 8, 4, 4)
    with torch.no_grad():
        heads = net.agent_heads(gather_cells(feat, torch.zeros(1, 2, dtype=torch.int64)))
    assert heads["vel"].shape == (1, 2, 2) and heads["box"].shape == (1, 2, N_BOX)
    batch = {"heat": torch.zeros(1, 3, 4, 4, dtype=torch.uint8), "cls": torch.tensor([[0, -1]]),
             "cell": torch.zeros(1, 2, dtype=torch.int64), "off": torch.zeros(1, 2, 2), "size": torch.zeros(1, 2, 2),
             "yaw": torch.zeros(1, 2, 2), "mot": torch.zeros(1, 2, 6, 2), "mmask": torch.zeros(1, 2, 6),
             "cmd": torch.zeros(1, dtype=torch.int64), "ego_fut": torch.zeros(1, 6, 2), "ego_mask": torch.ones(1, 6)}
    batch["mot"][0, :, 0] = torch.tensor([[1.0, -0.5], [9.0, 9.0]])      # agent 1 is padding
    batch["mmask"][0, :, 0] = 1.0
    out = {"heat": torch.zeros(1, 3, 4, 4), "feat": feat, "plan": torch.zeros(1, 3, 6, 2)}
    with torch.no_grad():
        ls = losses(out, batch, 6, net.agent_heads, vel_weight=2.0)
    expect = float((heads["vel"][0, 0] - torch.tensor([2.0, -1.0])).abs().sum())
    assert float(ls["vel"]) == pytest.approx(expect, rel=1e-5)
    no_vel = losses(out, batch, 6, BEVNet(width=8).agent_heads)
    assert "vel" not in no_vel
    parts = ("heat", "box", "motion", "mode", "plan")
    base = sum(float(w) * float(ls[k]) for k, w in zip(parts, (1, 1, 0.2, 0.5, 1)))
    assert float(ls["total"]) == pytest.approx(base + 2.0 * expect, rel=1e-5)


def test_the_plan_head_starts_at_constant_velocity_and_reads_the_detections():
    torch.manual_seed(0)
    net = BEVNet(width=8, velocity=True, agent_plan=4, agent_score=0.0).eval()
    bev = torch.zeros(1, 128, 128, dtype=torch.uint8)
    ego = torch.tensor([[0.8, 0, 0, 0, 0, 1]])
    p0 = net(bev_input(bev), ego)["plan"]
    torch.testing.assert_close(p0[0, 0, :, 0], 8.0 * torch.arange(0.5, 3.01, 0.5))   # zero-initialised heads
    torch.nn.init.normal_(net.plan[-1].weight)
    p0 = net(bev_input(bev), ego)["plan"]
    with torch.no_grad():
        net.agent_enc[-1].bias += 1.0                       # the agent encoding reaches the plan
    assert not torch.allclose(net(bev_input(bev), ego)["plan"], p0)
    net = BEVNet(width=8, velocity=True, agent_plan=4, agent_score=1.1).eval()       # nothing scores that high
    torch.nn.init.normal_(net.plan[-1].weight)
    p1 = net(bev_input(bev), ego)["plan"]
    with torch.no_grad():
        net.agent_enc[-1].bias += 1.0
    torch.testing.assert_close(net(bev_input(bev), ego)["plan"], p1)  # no detection: a zero encoding


def test_motion_bev_contract_seed_and_checkpoint(pool, tmp_path):
    train = [_clip(pool, "scene-0001"), _clip(pool, "scene-0004")]
    a = MotionBEVPlanner(epochs=1, width=8).fit(pool, train, Oracle(pool), seed=3)
    b = get_planner("motion-bev", epochs=1, width=8).fit(pool, train, Oracle(pool), seed=3)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    clips = [_clip(pool, "scene-0003")]
    out = a.predict(pool, clips)
    assert out.ego_plan.shape[1:] == (3, 6, 2) and np.isfinite(out.ego_plan).all()
    # the velocity head's m/s travel in the outputs (the perception metrics' AVE reads them)
    assert out.agent_velocity is not None and out.agent_velocity.shape == (int(out.agent_offsets[-1]), 2)
    assert LidarBEVPlanner(epochs=1, width=8).fit(pool, train, Oracle(pool), seed=3).predict(pool, clips) \
        .agent_velocity is None
    path = str(tmp_path / "m.pt")
    a.save(path)
    raw = torch.load(path, weights_only=True)
    assert raw["planner"] == "motion-bev"
    cfg = json.loads(raw["config"])
    assert cfg["velocity"] is True and cfg["agent_plan"] == 16
    np.testing.assert_array_equal(get_planner("motion-bev").load(path).predict(pool, clips).ego_plan, out.ego_plan)


def test_a_lidar_bev_checkpoint_without_the_new_fields_loads_as_before(pool, tmp_path):
    f = LidarBEVPlanner(epochs=1, width=8).fit(pool, [_clip(pool, "scene-0001")], Oracle(pool), seed=0)
    path = str(tmp_path / "old.pt")
    f.save(path)
    raw = torch.load(path, weights_only=True)
    cfg = json.loads(raw["config"])
    for k in ("velocity", "vel_weight", "agent_plan", "plan_score"):
        cfg.pop(k)                                          # what a checkpoint of 2026-12-16 holds
    raw["config"] = json.dumps(cfg)
    torch.save(raw, path)
    clips = [_clip(pool, "scene-0003")]
    np.testing.assert_array_equal(LidarBEVPlanner().load(path).predict(pool, clips).ego_plan,
                                  f.predict(pool, clips).ego_plan)


def test_a_checkpoint_keeps_the_bev_history_apart_from_the_training_history(pool, tmp_path):
    """The BEV's ``history`` (previous sweeps) and the per-epoch training records are two keys: a
    planner trained on one previous sweep predicts from one previous sweep after loading."""
    clips = [_clip(pool, "scene-0003")]
    f = LidarBEVPlanner(epochs=2, width=8, history=1).fit(pool, [_clip(pool, "scene-0001")], Oracle(pool), seed=0)
    path = str(tmp_path / "h1.pt")
    f.save(path)
    g = LidarBEVPlanner().load(path)
    assert g.config.history == 1 and [h["epoch"] for h in g.history] == [0, 1]
    np.testing.assert_array_equal(g.predict(pool, clips).ego_plan, f.predict(pool, clips).ego_plan)
    raw = torch.load(path, weights_only=True)
    cfg = json.loads(raw["config"])
    cfg["history"] = cfg.pop("train_history")              # how a checkpoint before 2026-12-21 was written
    raw["config"] = json.dumps(cfg)
    torch.save(raw, path)
    old = LidarBEVPlanner().load(path)
    assert old.config.history == 2 and len(old.history) == 2
    cfg["history"], cfg["train_history"] = 1, "not a list"
    raw["config"] = json.dumps(cfg)
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="field 'train_history'") as e:
        LidarBEVPlanner().load(path)
    assert "\n" not in str(e.value)
