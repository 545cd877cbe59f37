"""The agent-aware BEV planner ``agent-bev``: lidar-bev's perception with VAD-style ego–agent
interaction in the plan head (:class:`model.net.AgentBEVNet`).

Training is lidar-bev's (same targets, losses, optimiser loop; labels only through the Oracle),
plus VAD's ego–agent collision constraint on the recorded command's plan: for every detection
scoring at least ``col_score``, a hinge ``max(0, col_margin - d_t)`` on the distance d_t (m) from
the planned waypoint to the agent's most likely predicted position at the same step (the agent
futures detached), weighted by ``col_weight``; not with ``labels=False`` (plan loss only). The
defaults are first choices, not tuned; ``min_steps`` is not yet chosen by a learning curve
(docs/BENCHMARKS.md, "Planners", has what was measured).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.lidar_bev import STRIDE, FittedLidarBEV, LidarBEVConfig, LidarBEVPlanner, losses, road_dim
from model.net import AgentBEVNet


@dataclass
class AgentBEVConfig(LidarBEVConfig):
    min_steps: int = 1500          # a 10 % round trains as long as this (provisional, see docs/BENCHMARKS.md)
    n_agents: int = 16             # top-scored detections the ego query attends to
    dim: int = 64                  # ego query / agent token width
    heads: int = 4
    col_weight: float = 0.5        # the ego–agent collision loss (0: off)
    col_margin: float = 3.0        # m, centre distance below which a waypoint is penalised
    col_score: float = 0.3         # detections at least this confident count for the collision loss

    #: what a checkpoint's config may hold (curation.planner.checked_config), inclusive
    BOUNDS = {**LidarBEVConfig.BOUNDS, "n_agents": (1, 1024), "dim": (1, 4096), "heads": (1, 64),
              "col_weight": (0, 1000), "col_margin": (0, 100), "col_score": (0, 1),
              "dim modulo heads (the heads split the width)": (lambda c: c["dim"] % c["heads"], 0, 0, ("dim", "heads"))}


def collision_loss(plan: torch.Tensor, agents: dict, margin: float, score_min: float) -> torch.Tensor:
    """VAD's ego–agent constraint: plan (B, 6, 2) m against the agents' most likely mode (B, N, 6, 2)
    -> mean over frames of the sum over agents and steps of max(0, margin - distance)."""
    top = agents["prob"].argmax(-1)                                               # (B, N)
    traj = agents["traj"].gather(2, top[..., None, None, None].expand(-1, -1, 1, 6, 2))[:, :, 0]
    d = torch.sqrt(((plan[:, None] - traj) ** 2).sum(-1) + 1e-6)                # (B, N, 6)
    w = (agents["score"] >= score_min).to(plan.dtype)[..., None]
    return (torch.relu(margin - d) * w).sum() / max(plan.shape[0], 1)


class FittedAgentBEV(FittedLidarBEV):
    name = "agent-bev"


class AgentBEVPlanner(LidarBEVPlanner):
    """lidar-bev plus the ego–agent interaction plan head; parameters in :class:`AgentBEVConfig`."""

    name = "agent-bev"
    config_cls = AgentBEVConfig
    fitted_cls = FittedAgentBEV

    def make_net(self, cfg: AgentBEVConfig) -> AgentBEVNet:
        return AgentBEVNet(cfg.width, cfg.modes, n_agents=cfg.n_agents, dim=cfg.dim, heads=cfg.heads,
                           half_range=cfg.half_range, cell_m=cfg.resolution * STRIDE, score_min=cfg.score_min,
                           road_dim=road_dim(cfg))

    def loss_fn(self, cfg: AgentBEVConfig, net: AgentBEVNet):
        def fn(out, batch):
            ls = losses(out, batch, cfg.modes, net.agent_heads, cfg.labels)
            if cfg.labels and cfg.col_weight > 0:
                B = batch["cmd"].shape[0]
                plan = out["plan"][torch.arange(B, device=batch["cmd"].device), batch["cmd"]]
                ls["collision"] = collision_loss(plan, out["agents"], cfg.col_margin, cfg.col_score)
                ls["total"] = ls["total"] + cfg.col_weight * ls["collision"]
            return ls
        return fn
