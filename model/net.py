"""The BEV network, sized for CPU training: a strided stem to stride 4, one stage at stride 4 and
one at stride 8, a dense centre-heatmap head at stride 4, sparse box / motion / mode heads applied
only at agent cells, and the ego planning head on the pooled feature (the embedding)."""

from __future__ import annotations

import math

import torch
from torch import nn

from model.common import TIMES

N_CLASSES = 3
N_BOX = 6      # centre offset (2, cells), log length/width (2), sin/cos yaw (2)


_LUT = ((torch.arange(256)[:, None] >> torch.arange(8)[None, :]) & 1).float()   # byte -> 8 bits


def bev_input(bev: torch.Tensor) -> torch.Tensor:
    """(B, S, S) uint8 bit planes -> (B, 8, S/2, S/2) float32 channels-last: each bit OR-ed over
    2 × 2 cells (in uint8, before any float work), then unpacked with a lookup table."""
    B, S, _ = bev.shape
    q = bev.reshape(B, S // 2, 2, S // 2, 2)
    q = q[:, :, 0, :, 0] | q[:, :, 0, :, 1] | q[:, :, 1, :, 0] | q[:, :, 1, :, 1]
    return torch.nn.functional.embedding(q.long(), _LUT).permute(0, 3, 1, 2)


def _conv(cin, cout, stride=1, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class BEVNet(nn.Module):
    """Input (B, 8, S/2, S/2) from :func:`bev_input` and (B, 6) ego state. ``forward`` returns a dict:
    feat (B, c, S/4, S/4); heat (B, 3, S/4, S/4) logits; plan (B, 3, 6, 2) m (constant velocity
    plus learned residuals from the ego state and from the BEV feature with the ego state); embedding (B, 128), the pooled 4 × 4 feature the plan head reads.
    ``agent_heads(feat at cells)`` gives box (N, 6), motion (N, K, 6, 2) m cumulative from the
    centre and mode logits (N, K)."""

    def __init__(self, width: int = 16, modes: int = 6, in_ch: int = 8, motion_scale: float = 5.0):
        super().__init__()
        c = width
        self.modes, self.motion_scale = modes, motion_scale
        self.stem = _conv(in_ch, c, stride=2, k=2)
        self.s1 = _conv(c, c)
        self.s2 = nn.Sequential(_conv(c, 2 * c, stride=2), _conv(2 * c, 2 * c))
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.fuse = _conv(3 * c, c, k=1)
        self.heat = nn.Conv2d(c, N_CLASSES, 1)
        nn.init.constant_(self.heat.bias, -math.log((1 - 0.1) / 0.1))
        self.agent = nn.Sequential(nn.Linear(c, 64), nn.ReLU(inplace=True), nn.Linear(64, N_BOX + modes * 13))
        self.squeeze = nn.Sequential(nn.Conv2d(2 * c, 8, 1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(4))
        self.plan = nn.Sequential(nn.Linear(8 * 16 + 6, 128), nn.ReLU(inplace=True), nn.Linear(128, 36))
        self.ego_plan = nn.Sequential(nn.Linear(6, 64), nn.ReLU(inplace=True), nn.Linear(64, 64), nn.ReLU(inplace=True),
                                      nn.Linear(64, 36))
        for head in (self.plan, self.ego_plan):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        self.register_buffer("times", torch.as_tensor(TIMES, dtype=torch.float32), persistent=False)

    def forward(self, bev: torch.Tensor, ego: torch.Tensor) -> dict[str, torch.Tensor]:
        f1 = self.s1(self.stem(bev))
        f2 = self.s2(f1)
        emb = self.squeeze(f2).flatten(1)             # (B, 128): 8 channels on a 4 × 4 grid of 16 m cells
        f = self.fuse(torch.cat([f1, self.up(f2)], dim=1))
        cv = (ego[:, 0] * 10.0)[:, None, None] * self.times[None, None, :]
        base = torch.stack([cv, torch.zeros_like(cv)], dim=-1).expand(-1, 3, -1, -1)
        plan = base + (self.ego_plan(ego) + self.plan(torch.cat([emb, ego], dim=1))).view(-1, 3, 6, 2)
        return {"feat": f, "heat": self.heat(f), "plan": plan, "embedding": emb}

    def plan_parameters(self) -> list[nn.Parameter]:
        """The planning heads' parameters (trained with a larger learning rate)."""
        return [*self.plan.parameters(), *self.ego_plan.parameters()]

    def agent_heads(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """feat (..., c) -> box (..., 6), motion (..., K, 6, 2) m, mode (..., K) logits."""
        o = self.agent(feat)
        K = self.modes
        lead = o.shape[:-1]
        return {"box": o[..., :N_BOX], "motion": o[..., N_BOX:N_BOX + 12 * K].reshape(*lead, K, 6, 2) * self.motion_scale,
                "mode": o[..., N_BOX + 12 * K:]}
