"""Reference planners that keep the built-in one honest: constant velocity and the ego-status MLP
("ego status is all you need"). Neither looks at agents: their agent heads are empty."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from curation.outputs import PlannerOutputs
from curation.planner import check_config, checked_config, load_weights
from curation.pool import Pool
from model.common import (
    TIMES,
    check_device,
    command_l1,
    constant_velocity_plan,
    ego_state,
    load_checkpoint,
    outputs_for_rows,
    resolve_device,
    save_checkpoint,
    saved_config,
    seed_everything,
)


class FittedConstantVelocity:
    name = "constant-velocity"

    def predict(self, pool: Pool, clip_ids) -> PlannerOutputs:
        rows = pool.frame_rows(clip_ids)
        return outputs_for_rows(pool, rows, constant_velocity_plan(pool.frames["speed"].to_numpy()[rows]))

    def save(self, path: str) -> None:
        save_checkpoint(path, self.name, {})


class ConstantVelocity:
    """Straight ahead at the current speed for every command. No learning, no labels. ``device`` is
    accepted (and checked) like every planner's, and unused."""

    name = "constant-velocity"

    def __init__(self, device: str = "auto"):
        self.device = check_device(device)

    def get_params(self) -> dict:
        return {}

    def fit(self, pool, labeled_ids, oracle, seed: int) -> FittedConstantVelocity:
        return FittedConstantVelocity()

    def load(self, path: str) -> FittedConstantVelocity:
        load_checkpoint(path, self.name)
        return FittedConstantVelocity()


class _MLP(nn.Module):
    def __init__(self, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(6, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 36))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, x):
        """x (B, 6) ego state -> (B, 3, 6, 2) plan: constant velocity plus a learned residual (m)."""
        return self.plan(x, self.net[:-1](x))

    def plan(self, x, feature):
        cv = (x[:, 0] * 10.0)[:, None, None] * torch.as_tensor(TIMES, dtype=x.dtype, device=x.device)[None, None, :]
        base = torch.stack([cv, torch.zeros_like(cv)], dim=-1).expand(-1, 3, -1, -1)
        return base + self.net[-1](feature).view(-1, 3, 6, 2)


@dataclass
class EgoMLPConfig:
    hidden: int = 64
    epochs: int = 300
    lr: float = 3e-3
    weight_decay: float = 0.01
    batch_size: int = 1024
    device: str = "auto"           # auto | cpu | cuda (run time only; not saved in checkpoints)

    #: what a checkpoint's config may hold (curation.planner.checked_config), inclusive
    BOUNDS = {"hidden": (1, 4096), "epochs": (1, 100_000), "lr": (0, 10), "weight_decay": (0, 10),
              "batch_size": (1, 1 << 20)}

    def __post_init__(self):
        check_device(self.device)
        check_config(self)


class FittedEgoMLP:
    name = "ego-mlp"

    def __init__(self, config: EgoMLPConfig, net: _MLP):
        self.config, self.net = config, net.eval()

    def predict(self, pool: Pool, clip_ids) -> PlannerOutputs:
        rows = pool.frame_rows(clip_ids)
        device = resolve_device(self.config.device)
        with torch.no_grad():
            net = self.net.to(device)
            x = torch.from_numpy(ego_state(pool, rows)).to(device)
            feature = net.net[:-1](x)  # the embedding: the feature before the planning head
            plan = net.plan(x, feature).cpu().numpy()
            embedding = feature.cpu().numpy()
        return outputs_for_rows(pool, rows, plan, embedding=embedding)

    def save(self, path: str) -> None:
        save_checkpoint(path, self.name, saved_config(self.config), self.net.state_dict())


def fit_ego_net(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, cmd: torch.Tensor, cfg: EgoMLPConfig,
                seed: int, progress: bool = False) -> _MLP:
    """The ego-status MLP's training: x (F, 6) ego state (:func:`ego_state`), y (F, 6, 2) m recorded
    future, mask (F, 6), cmd (F,) recorded command index; L1 on the recorded command's plan, AdamW,
    cosine over ``cfg.epochs`` epochs of ``cfg.batch_size`` frames. The net is initialised from
    ``torch.manual_seed(seed)`` inside a forked RNG and the batches drawn from a generator seeded
    ``seed``, so the caller's RNG state neither matters nor changes. Returns the net on ``cfg.device``."""
    device = resolve_device(cfg.device)
    x, y, mask, cmd = (t.to(device) for t in (x, y, mask, cmd))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        net = _MLP(cfg.hidden).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(cfg.epochs, 1))
    g = torch.Generator().manual_seed(int(seed))
    n = len(x)
    bar = tqdm(range(cfg.epochs), desc="train", unit="epoch", disable=not progress)
    for _ in bar:
        perm = torch.randperm(n, generator=g).to(device)
        for s in range(0, n, cfg.batch_size):
            b = perm[s:s + cfg.batch_size]
            loss = command_l1(net(x[b]), cmd[b], y[b], mask[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
        if progress and n:
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
    bar.close()
    return net


class EgoMLP:
    """Speed, acceleration, yaw rate and command -> a plan per command (L1 on the recorded command's)."""

    name = "ego-mlp"

    def __init__(self, hidden: int = 64, epochs: int = 300, lr: float = 3e-3, weight_decay: float = 0.01,
                 batch_size: int = 1024, device: str = "auto"):
        self.config = EgoMLPConfig(hidden, epochs, lr, weight_decay, batch_size, device)

    def get_params(self) -> dict:
        return asdict(self.config)

    def fit(self, pool: Pool, labeled_ids, oracle, seed: int, epochs: int | None = None,
            progress: bool = False) -> FittedEgoMLP:
        cfg = self.config if epochs is None else EgoMLPConfig(**{**asdict(self.config), "epochs": int(epochs)})
        seed_everything(seed)
        rows = pool.frame_rows(list(labeled_ids))
        net = fit_ego_net(torch.from_numpy(ego_state(pool, rows)), torch.from_numpy(pool.ego_fut[rows].astype(np.float32)),
                          torch.from_numpy(pool.ego_fut_mask[rows].astype(np.float32)),
                          torch.from_numpy(pool.command_index[rows].astype(np.int64)), cfg, seed, progress)
        return FittedEgoMLP(cfg, net)

    def load(self, path: str) -> FittedEgoMLP:
        _, config, state = load_checkpoint(path, self.name)
        cfg = EgoMLPConfig(**{**checked_config(path, config, EgoMLPConfig), "device": self.config.device})
        net = _MLP(cfg.hidden)
        load_weights(path, net, state)
        return FittedEgoMLP(cfg, net)
