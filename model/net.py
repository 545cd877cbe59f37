"""The BEV network, sized for CPU training: a strided stem to stride 4, one stage at stride 4 and
one at stride 8, a dense centre-heatmap head at stride 4, sparse box / motion / mode heads applied
only at agent cells, and the ego planning head on the pooled feature (the embedding)."""

from __future__ import annotations

import math

import torch
from torch import nn

from model.common import STEP_S, TIMES

N_CLASSES = 3
N_BOX = 6      # centre offset (2, cells), log length/width (2), sin/cos yaw (2)


_LUT = ((torch.arange(256)[:, None] >> torch.arange(8)[None, :]) & 1).float()   # byte -> 8 bits


def bev_input(bev: torch.Tensor) -> torch.Tensor:
    """(B, S, S) uint8 bit planes -> (B, 8, S/2, S/2) float32 channels-last: each bit OR-ed over
    2 × 2 cells (in uint8, before any float work), then unpacked with a lookup table."""
    B, S, _ = bev.shape
    q = bev.reshape(B, S // 2, 2, S // 2, 2)
    q = q[:, :, 0, :, 0] | q[:, :, 0, :, 1] | q[:, :, 1, :, 0] | q[:, :, 1, :, 1]
    return torch.nn.functional.embedding(q.long(), _LUT.to(bev.device)).permute(0, 3, 1, 2)


def gather_cells(m: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """(B, C, G, G), (B, A) flat cell indices -> (B, A, C)."""
    B, C = m.shape[:2]
    return torch.gather(m.reshape(B, C, -1), 2, cell[:, None, :].expand(-1, C, -1)).transpose(1, 2)


def heat_peaks(heat_logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The k highest local maxima (3 × 3) over every class map: (B, 3, G, G) logits -> score (B, k) in
    [0, 1], class (B, k) and flat cell index (B, k), best first."""
    heat = torch.sigmoid(heat_logits)
    G = heat.shape[-1]
    peak = heat * (torch.nn.functional.max_pool2d(heat, 3, stride=1, padding=1) == heat)
    score, idx = peak.reshape(heat.shape[0], -1).topk(min(k, peak[0].numel()), dim=1)
    return score, idx // (G * G), idx % (G * G)


def agent_geometry(heads: dict, cell: torch.Tensor, G: int, cell_m: float,
                   half_range: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Agent centres (B, A, 2) m and trajectories (B, A, K, 6, 2) m (cumulative, current ego frame)
    from the agent heads at flat cells of a G × G output grid of ``cell_m`` m cells from -half_range."""
    ci = torch.stack([cell // G, cell % G], -1).float()
    xy = (ci + 0.5 + heads["box"][..., :2]) * cell_m - half_range
    return xy, xy[:, :, None, None, :] + heads["motion"]


def _conv(cin, cout, stride=1, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class BEVNet(nn.Module):
    """Input (B, 8, S/2, S/2) from :func:`bev_input`, (B, 6) ego state and, with ``road_dim`` > 0, (B,
    road_dim) the road ahead (:func:`curation.pool.maps.road_strip`), which the plan head reads
    beside the pooled feature and the ego state. ``forward`` returns a dict:
    feat (B, c, S/4, S/4); heat (B, 3, S/4, S/4) logits; plan (B, 3, 6, 2) m (constant velocity
    plus learned residuals from the ego state and from the BEV feature with the ego state); embedding (B, 128), the pooled 4 × 4 feature the plan head reads.
    ``agent_heads(feat at cells)`` gives box (N, 6), motion (N, K, 6, 2) m cumulative from the
    centre and mode logits (N, K), and with ``velocity`` vel (N, 2) m/s. With ``agent_plan`` = n > 0
    the plan head also reads :meth:`encode_agents` (the n top detections; ``cell_m``, ``half_range``
    place them, m)."""

    def __init__(self, width: int = 16, modes: int = 6, in_ch: int = 8, motion_scale: float = 5.0,
                 velocity: bool = False, agent_plan: int = 0, half_range: float = 32.0, cell_m: float = 2.0,
                 agent_score: float = 0.3, road_dim: int = 0):
        super().__init__()
        c = width
        self.modes, self.motion_scale, self.velocity = modes, motion_scale, velocity
        self.n_plan_agents, self.half_range, self.cell_m, self.agent_score = agent_plan, half_range, cell_m, agent_score
        self.stem = _conv(in_ch, c, stride=2, k=2)
        self.s1 = _conv(c, c)
        self.s2 = nn.Sequential(_conv(c, 2 * c, stride=2), _conv(2 * c, 2 * c))
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.fuse = _conv(3 * c, c, k=1)
        self.heat = nn.Conv2d(c, N_CLASSES, 1)
        nn.init.constant_(self.heat.bias, -math.log((1 - 0.1) / 0.1))
        self.agent = nn.Sequential(nn.Linear(c, 64), nn.ReLU(inplace=True), nn.Linear(64, N_BOX + modes * 13 + 2 * velocity))
        self.squeeze = nn.Sequential(nn.Conv2d(2 * c, 8, 1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(4))
        n_enc = 64 if agent_plan else 0
        if agent_plan:      # DeepSets over the top detections: position, class, score, velocity (detached)
            self.agent_enc = nn.Sequential(nn.Linear(2 + N_CLASSES + 1 + 2 + 6, 64), nn.ReLU(inplace=True),
                                           nn.Linear(64, 64))
        self.road_dim = road_dim
        self.plan = nn.Sequential(nn.Linear(8 * 16 + 6 + n_enc + road_dim, 128), nn.ReLU(inplace=True), nn.Linear(128, 36))
        self.ego_plan = nn.Sequential(nn.Linear(6, 64), nn.ReLU(inplace=True), nn.Linear(64, 64), nn.ReLU(inplace=True),
                                      nn.Linear(64, 36))
        for head in (self.plan, self.ego_plan):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        self.register_buffer("times", torch.as_tensor(TIMES, dtype=torch.float32), persistent=False)

    def forward(self, bev: torch.Tensor, ego: torch.Tensor, road: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if self.road_dim and (road is None or road.shape != (ego.shape[0], self.road_dim)):
            raise ValueError(f"this net's plan head reads the road ahead: expected road ({ego.shape[0]}, "
                             f"{self.road_dim}), got {None if road is None else tuple(road.shape)}")
        f1 = self.s1(self.stem(bev))
        f2 = self.s2(f1)
        emb = self.squeeze(f2).flatten(1)             # (B, 128): 8 channels on a 4 × 4 grid of 16 m cells
        f = self.fuse(torch.cat([f1, self.up(f2)], dim=1))
        heat = self.heat(f)
        cv = (ego[:, 0] * 10.0)[:, None, None] * self.times[None, None, :]
        base = torch.stack([cv, torch.zeros_like(cv)], dim=-1).expand(-1, 3, -1, -1)
        plan_in = [emb, ego]
        if self.n_plan_agents:
            plan_in.append(self.encode_agents(f, heat, ego))
        if self.road_dim:
            plan_in.append(road)
        plan = base + (self.ego_plan(ego) + self.plan(torch.cat(plan_in, dim=1))).view(-1, 3, 6, 2)
        return {"feat": f, "heat": heat, "plan": plan, "embedding": emb}

    def encode_agents(self, f: torch.Tensor, heat: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """The plan head's view of the frame's own detections: the ``n_plan_agents`` top heatmap
        peaks scoring >= ``agent_score`` (centre /30 m, class, score, velocity /10 m/s, all detached),
        each encoded with the ego state, max-pooled -> (B, 64); zero for a frame with none."""
        G = f.shape[-1]
        score, cls, cell = heat_peaks(heat.detach(), self.n_plan_agents)
        ah = self.agent_heads(gather_cells(f, cell))
        xy, _ = agent_geometry(ah, cell, G, self.cell_m, self.half_range)
        vel = ah["vel"] if self.velocity else (ah["motion"][:, :, :, 0] * torch.softmax(ah["mode"], -1)[..., None]).sum(2) / STEP_S
        tok = torch.cat([xy / 30.0, torch.nn.functional.one_hot(cls, N_CLASSES).float(), score[..., None],
                         vel / 10.0, ego[:, None].expand(-1, score.shape[1], -1)], -1).detach()
        h = self.agent_enc(tok)
        keep = score >= self.agent_score
        h = h.masked_fill(~keep[..., None], -1e4).max(1).values
        return torch.where(keep.any(1, keepdim=True), h, torch.zeros_like(h))

    def plan_parameters(self) -> list[nn.Parameter]:
        """The planning heads' parameters (trained with a larger learning rate)."""
        enc = [*self.agent_enc.parameters()] if self.n_plan_agents else []
        return [*self.plan.parameters(), *self.ego_plan.parameters(), *enc]

    def agent_heads(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """feat (..., c) -> box (..., 6), motion (..., K, 6, 2) m, mode (..., K) logits[, vel (..., 2) m/s]."""
        o = self.agent(feat)
        K = self.modes
        lead = o.shape[:-1]
        h = {"box": o[..., :N_BOX], "motion": o[..., N_BOX:N_BOX + 12 * K].reshape(*lead, K, 6, 2) * self.motion_scale,
             "mode": o[..., N_BOX + 12 * K:N_BOX + 13 * K]}
        if self.velocity:
            h["vel"] = o[..., N_BOX + 13 * K:] * self.motion_scale
        return h


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


class AgentBEVNet(BEVNet):
    """:class:`BEVNet` plus an ego–agent interaction plan head (VAD's ego query, kept small).

    The lidar-bev plan is the anchor of each command. For each command an ego query reads the ego
    state, the pooled feature and the BEV feature and heatmap sampled at ``2 × 6`` points along the
    anchor path (every waypoint and the midpoints before it), then attends (``heads`` heads, plus a
    learned "nothing there" token) to the ``n_agents`` top-scored detections of the frame: their
    feature, centre, box, score, class, K modes (absolute and relative to the anchor, with distances
    per step) and mode probabilities; detections scoring below ``score_min`` are masked. The
    attended result gives a residual (B, 3, 6, 2) m on the anchor (zero at initialisation).
    ``forward`` adds ``agents`` {xy (B, N, 2), traj (B, N, K, 6, 2), prob (B, N, K), score (B, N)}
    (detached) to :class:`BEVNet`'s outputs; ``plan`` is the refined plan.
    """

    def __init__(self, width: int = 16, modes: int = 6, n_agents: int = 16, dim: int = 64, heads: int = 4,
                 half_range: float = 32.0, cell_m: float = 2.0, score_min: float = 0.1, road_dim: int = 0):
        super().__init__(width, modes, road_dim=road_dim)
        c, K = width, modes
        self.n_agents, self.dim, self.n_heads = n_agents, dim, heads
        self.half_range, self.cell_m, self.score_min = half_range, cell_m, score_min
        n_path = 12
        self.ego_query = _mlp(n_path * (c + N_CLASSES) + 6 + 3 + 12 + 128, dim, dim)
        self.agent_token = _mlp(c + 2 + N_BOX + 1 + N_CLASSES + K + K * 12 + K * 12 + K * 6, dim, dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.null = nn.Parameter(torch.zeros(1, 1, 1, dim))
        self.refine = _mlp(2 * dim, dim, 12)
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)
        self.register_buffer("cmd_onehot", torch.eye(3), persistent=False)

    def plan_parameters(self) -> list[nn.Parameter]:
        return [*super().plan_parameters(), *self.ego_query.parameters(), *self.agent_token.parameters(),
                *self.q.parameters(), *self.kv.parameters(), self.null, *self.refine.parameters()]

    def sample_path(self, m: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
        """Bilinear samples of (B, C, G, G) at ego-frame points (B, 3, P, 2) m -> (B, 3, P, C); zero
        outside the grid."""
        grid = torch.stack([pts[..., 1], pts[..., 0]], -1) / self.half_range     # (W = y, H = x), in [-1, 1)
        return torch.nn.functional.grid_sample(m, grid, align_corners=False).permute(0, 2, 3, 1)

    def forward(self, bev: torch.Tensor, ego: torch.Tensor, road: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        out = super().forward(bev, ego, road)
        f, heat, anchor = out["feat"], out["heat"], out["plan"]
        B, G, N = f.shape[0], f.shape[-1], self.n_agents
        # --- the anchor path of each command: waypoints and the midpoints before them
        a = anchor.detach()
        prev = torch.cat([torch.zeros_like(a[:, :, :1]), a[:, :, :-1]], 2)
        pts = torch.cat([0.5 * (prev + a), a], 2)                               # (B, 3, 12, 2)
        path = torch.cat([self.sample_path(f, pts), self.sample_path(torch.sigmoid(heat), pts)], -1)
        ego_in = torch.cat([path.flatten(2), ego[:, None].expand(-1, 3, -1), self.cmd_onehot.expand(B, -1, -1),
                            a.flatten(2) / 10.0, out["embedding"][:, None].expand(-1, 3, -1)], -1)
        query = self.ego_query(ego_in)                                            # (B, 3, d)
        # --- the top-scored detections
        score, cls, cell = heat_peaks(heat.detach(), N)
        ah = self.agent_heads(gather_cells(f, cell))
        xy, traj = agent_geometry(ah, cell, G, self.cell_m, self.half_range)
        prob = torch.softmax(ah["mode"], -1)
        xy, traj, prob, box = xy.detach(), traj.detach(), prob.detach(), ah["box"].detach()
        n = score.shape[1]
        static = torch.cat([gather_cells(f, cell), xy / self.half_range, box, score[..., None],
                            torch.nn.functional.one_hot(cls, N_CLASSES).float(), prob,
                            traj.flatten(2) / 10.0], -1)                           # (B, n, .)
        rel = traj[:, None] - a[:, :, None, None]                                 # (B, 3, n, K, 6, 2)
        dist = torch.sqrt((rel ** 2).sum(-1) + 1e-6)                              # (B, 3, n, K, 6)
        tok_in = torch.cat([static[:, None].expand(-1, 3, -1, -1), rel.flatten(3) / 10.0,
                            dist.flatten(3) / 10.0], -1)
        tok = self.agent_token(tok_in)                                            # (B, 3, n, d)
        tok = torch.cat([self.null.expand(B, 3, 1, -1), tok], 2)
        keep = torch.cat([torch.ones_like(score[:, :1], dtype=torch.bool), score >= self.score_min], 1)
        H, dh = self.n_heads, self.dim // self.n_heads
        k, v = self.kv(tok).split(self.dim, -1)
        q = self.q(query).view(B, 3, H, dh)
        k, v = k.view(B, 3, n + 1, H, dh), v.view(B, 3, n + 1, H, dh)
        logit = torch.einsum("bchd,bcnhd->bchn", q, k) / math.sqrt(dh)
        logit = logit.masked_fill(~keep[:, None, None, :], float("-inf"))
        att = torch.einsum("bchn,bcnhd->bchd", torch.softmax(logit, -1), v).reshape(B, 3, self.dim)
        plan = anchor + self.refine(torch.cat([query, att], -1)).view(B, 3, 6, 2)
        return {**out, "plan": plan, "anchor": anchor,
                "agents": {"xy": xy, "traj": traj, "prob": prob, "score": score}}
