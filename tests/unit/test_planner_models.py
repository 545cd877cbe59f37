"""The built-in planners: the outputs contract, seeds, checkpoints, the registry."""

import numpy as np
import pytest
import torch

from curation.oracle import Oracle
from curation.outputs import load_outputs, save_outputs
from curation.planner import FittedPlanner, Planner, get_planner
from curation.pool.maps import STRIP_DIM
from model.common import CheckpointError
from model.lidar_bev import LidarBEVPlanner
from tests.builder import clip_of as _clip


def test_registry_names():
    for name in ("lidar-bev", "lidar-bev-free", "lidar-bev-prior", "map-bev", "map-bev-prior", "agent-bev",
                 "motion-bev", "constant-velocity", "ego-mlp"):
        p = get_planner(name)
        assert isinstance(p, Planner) and p.name == name
    assert get_planner("lidar-bev-free").config.plan_unlabeled and not get_planner("lidar-bev").config.plan_unlabeled
    assert get_planner("lidar-bev-prior").config.ego_prior and not get_planner("lidar-bev").config.ego_prior
    assert get_planner("map-bev").config.map_plan and not get_planner("lidar-bev").config.map_plan
    both = get_planner("map-bev-prior").config
    assert both.map_plan and both.ego_prior and not get_planner("map-bev").config.ego_prior
    off = get_planner("map-bev-prior", ego_prior=False, epochs=3).config   # given options win over a variant's
    assert off.map_plan and not off.ego_prior and off.epochs == 3


@pytest.mark.parametrize("name", ["lidar-bev-prior", "map-bev-prior"])
def test_ego_prior_is_the_ego_mlp_fitted_on_the_same_frames_and_stays_frozen(pool, tmp_path, name):
    """``ego_prior``: the ego branch is the ego-status MLP fitted on the labeled frames (the same
    weights, bit for bit), training leaves it as it was, the BEV branch still trains, and the
    checkpoint reloads to the same plans; map-bev-prior's plan head reads the road besides."""
    train = [_clip(pool, n) for n in ("scene-0001", "scene-0002", "scene-0004")]
    mlp = get_planner("ego-mlp").fit(pool, train, Oracle(pool), seed=5).net.net.state_dict()
    a = get_planner(name, epochs=2).fit(pool, train, Oracle(pool), seed=5)
    assert a.net.road_dim == (STRIP_DIM if name == "map-bev-prior" else 0)
    ego = a.net.ego_plan.state_dict()
    assert set(ego) == set(mlp)
    for k in mlp:
        assert torch.equal(ego[k], mlp[k]), k
    b = LidarBEVPlanner(epochs=2).fit(pool, train, Oracle(pool), seed=5)      # same seed, no prior
    assert not torch.equal(b.net.ego_plan.state_dict()["4.weight"], mlp["4.weight"])
    assert float(a.net.plan[-1].weight.detach().abs().sum()) > 0                       # the BEV branch trained
    clips = [_clip(pool, "scene-0003")]
    path = str(tmp_path / "prior.pt")
    a.save(path)
    np.testing.assert_array_equal(get_planner(name).load(path).predict(pool, clips).ego_plan,
                                  a.predict(pool, clips).ego_plan)
    assert a.name == get_planner(name).load(path).name == name          # the variant's name, saved and loaded
    with pytest.raises(CheckpointError, match=f"field 'planner' is '{name}', expected 'lidar-bev'"):
        LidarBEVPlanner().load(path)
    c = get_planner(name, epochs=2).fit(pool, train, Oracle(pool), seed=5)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, c.net.state_dict()[k]), k


def test_lidar_bev_contract_seed_and_checkpoint(pool, tmp_path):
    train = [_clip(pool, "scene-0001"), _clip(pool, "scene-0004")]
    oracle = Oracle(pool)
    planner = LidarBEVPlanner(epochs=2)
    a = planner.fit(pool, train, oracle, seed=3)
    assert oracle.revealed == set(train)
    assert isinstance(a, FittedPlanner)
    b = LidarBEVPlanner(epochs=2).fit(pool, train, Oracle(pool), seed=3)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    clips = [_clip(pool, "scene-0003"), _clip(pool, "scene-0005")]
    out = a.predict(pool, clips)
    rows = pool.frame_rows(clips)
    assert out.sample_token.tolist() == pool.frames["sample_token"].iloc[rows].tolist()
    assert out.ego_plan.shape == (45, 3, 6, 2) and out.n_modes == 6
    assert out.embedding is not None and out.embedding.shape[0] == 45
    assert int(out.agent_offsets[-1]) > 0
    np.testing.assert_allclose(out.agent_mode_prob.sum(1), 1.0, atol=1e-4)
    assert ((out.agent_score >= a.config.score_min) & (out.agent_score <= 1)).all()
    np.testing.assert_allclose(out.agent_traj.shape[1:], (6, 6, 2))
    path = str(tmp_path / "ck.pt")
    a.save(path)
    c = LidarBEVPlanner().load(path)
    out2 = c.predict(pool, clips)
    np.testing.assert_array_equal(out.ego_plan, out2.ego_plan)
    np.testing.assert_array_equal(out.agent_xy, out2.agent_xy)
    save_outputs(str(tmp_path / "o.npz"), out2)
    assert load_outputs(str(tmp_path / "o.npz")).n_frames == 45
    with pytest.raises(CheckpointError, match="planner"):
        get_planner("ego-mlp").load(path)


def test_constant_velocity_is_exact_on_a_straight_road(pool):
    cid = _clip(pool, "scene-0001")                       # 8 m/s straight, CAN speed
    out = get_planner("constant-velocity").fit(pool, [], None, 0).predict(pool, [cid])
    np.testing.assert_allclose(out.ego_plan[:33], np.repeat(pool.ego_fut[:33, None], 3, 1), atol=1e-3)
    assert int(out.agent_offsets[-1]) == 0


def test_ego_mlp_learns_and_reloads(pool, tmp_path):
    train = [_clip(pool, n) for n in ("scene-0001", "scene-0002", "scene-0004")]
    p = get_planner("ego-mlp", epochs=200)
    f = p.fit(pool, train, Oracle(pool), seed=0)
    out = f.predict(pool, train)
    rows = pool.frame_rows(train)
    cmd = pool.command_index[rows]
    err = np.abs(out.ego_plan[np.arange(len(rows)), cmd] - pool.ego_fut[rows]).mean()
    cv = get_planner("constant-velocity").fit(pool, [], None, 0).predict(pool, train)
    err_cv = np.abs(cv.ego_plan[np.arange(len(rows)), cmd] - pool.ego_fut[rows]).mean()
    assert err < err_cv
    f.save(str(tmp_path / "m.pt"))
    g = p.load(str(tmp_path / "m.pt"))
    np.testing.assert_array_equal(g.predict(pool, train).ego_plan, out.ego_plan)


def test_lidar_bev_on_a_split_pool_with_the_full_pools_oracle(pool):
    """As the loop calls it: the train split as the pool, the Oracle over the full pool."""
    train = pool.split("train")
    oracle = Oracle(pool, free_splits=("val",))
    fitted = LidarBEVPlanner(epochs=1).fit(train, train.clip_ids[::-1], oracle, seed=0)
    assert oracle.cost == len(train)
    val = pool.split("val")
    assert fitted.predict(val, val.clip_ids).n_frames == len(val.frames)


def test_plan_unlabeled_trains_on_free_trajectories_of_the_same_split_only(pool):
    """``plan_unlabeled``: the unlabeled clips of the labeled clips' split feed the plan loss (more
    samples per epoch, a different net), nothing more is revealed, and no val clip is read."""
    from model.lidar_bev import losses, unlabeled_same_split
    train_ids = list(pool.split("train").clip_ids)
    labeled = train_ids[:1]
    free = unlabeled_same_split(pool, labeled)
    assert free == train_ids[1:] and not set(free) & set(pool.split("val").clip_ids)
    assert unlabeled_same_split(pool, []) == []
    oracle = Oracle(pool)
    a = LidarBEVPlanner(epochs=1, frame_stride=1, plan_unlabeled=True).fit(pool, labeled, oracle, seed=0)
    assert oracle.revealed == set(labeled)
    b = LidarBEVPlanner(epochs=1, frame_stride=1).fit(pool, labeled, Oracle(pool), seed=0)
    n_all = int(pool.clips.loc[train_ids, "n_frames"].sum())
    assert a.history[0]["samples"] == n_all > b.history[0]["samples"]
    # the heatmap loss ignores unlabeled frames: a batch of one labeled and one unlabeled frame
    # gives the heat loss of the labeled frame alone
    torch.manual_seed(0)
    out = {"heat": torch.randn(2, 3, 4, 4), "feat": torch.randn(2, 16, 4, 4), "plan": torch.zeros(2, 3, 6, 2)}
    heat = torch.zeros(2, 3, 4, 4, dtype=torch.uint8)
    heat[0, 0, 1, 1] = 255
    heat[1, 1, 2, 2] = 255
    batch = {"heat": heat, "cls": torch.full((2, 4), -1), "cell": torch.zeros(2, 4, dtype=torch.int64),
             "off": torch.zeros(2, 4, 2), "size": torch.zeros(2, 4, 2), "yaw": torch.zeros(2, 4, 2),
             "mot": torch.zeros(2, 4, 6, 2), "mmask": torch.zeros(2, 4, 6), "cmd": torch.zeros(2, dtype=torch.int64),
             "ego_fut": torch.zeros(2, 6, 2), "ego_mask": torch.ones(2, 6), "labeled": torch.tensor([1.0, 0.0])}
    net = LidarBEVPlanner().make_net(LidarBEVPlanner().config)
    both = losses(out, batch, 6, net.agent_heads)["heat"]
    one = {k: v[:1] for k, v in batch.items() if k != "labeled"}
    alone = losses({k: v[:1] for k, v in out.items()}, one, 6, net.agent_heads)["heat"]
    torch.testing.assert_close(both, alone)
