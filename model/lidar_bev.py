"""The built-in LiDAR BEV planner (DESIGN.md §5).

Training reads boxes and agent futures only through the Oracle (``reveal``) and the recorded ego
trajectory from the Pool. Losses: CenterNet focal loss on per-class centre heatmaps, L1 on box
offset / log size / yaw, winner-takes-all L1 + cross-entropy over K motion modes, L1 on the plan
of the recorded command (VAD's convention), and with ``velocity`` L1 on each agent's velocity (its
next key frame's displacement / 0.5 s, m/s); with ``labels=False`` only the plan loss (nothing is
revealed). With ``plan_unlabeled=True`` the plan loss also reads every unlabeled clip of the pool
given to ``fit`` that shares a split with the labeled ones: a recorded ego trajectory costs no
annotation, so only the perception losses are limited to the labeled clips (DESIGN.md §5). With
``ego_prior=True`` the plan head's ego branch is first fitted as the ego-status MLP and frozen
(:func:`fit_ego_prior`; ``lidar-bev-prior``). With ``map_plan=True`` the plan head also reads the
map's drivable area along the path ahead (:func:`curation.pool.maps.road_strip`; ``map-bev``; with
both, ``map-bev-prior``). AdamW, cosine schedule over max(epochs × batches, min_steps) optimiser steps, lr 2e-3,
weight decay 0.01. ``device`` auto | cpu | cuda (auto: CUDA when present); checkpoints hold CPU
tensors and no device.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from curation.errors import ActiveADError
from curation.outputs import PlannerOutputs
from curation.planner import check_config, checked_config, load_weights
from curation.pool import Pool
from curation.pool.maps import STRIP_DIM, road_strip
from model.bev import BEVConfig, load_bev
from model.common import (
    STEP_S,
    CheckpointError,
    check_device,
    command_l1,
    ego_state,
    load_checkpoint,
    outputs_for_rows,
    resolve_device,
    save_checkpoint,
    saved_config,
    seed_everything,
    set_threads,
)
from model.net import BEVNet, agent_geometry, bev_input, gather_cells, heat_peaks

STRIDE = 4
MAX_GRID = 512                     # BEV cells per side a checkpoint may ask for (the default is 128)
SIGMA_CELLS = np.array([1.0, 0.6, 0.6])      # heatmap Gaussian per class, in output cells


@dataclass
class LidarBEVConfig:
    epochs: int = 20
    batch_size: int = 64
    lr: float = 2e-3               # the paper's 2e-4 is for ~200k steps; we take ~2k (see bench/planner.py)
    weight_decay: float = 0.01
    plan_lr_mult: float = 5.0      # the planning heads learn at lr × this
    width: int = 16
    modes: int = 6
    max_agents: int = 48
    frame_stride: int = 4          # train on every n-th frame of a clip per epoch (rotating offset)
    score_min: float = 0.1         # detections kept in the outputs
    top_k: int = 40
    half_range: float = 32.0
    resolution: float = 0.5
    history: int = 2
    history_step_s: float = 0.0    # > 0: the BEV's history planes hold the sweeps nearest to t - k × this (s)
    min_steps: int = 0             # optimiser steps at least (steps = max(epochs × batches, min_steps))
    labels: bool = True            # False: the plan loss only, no boxes or agent futures revealed
    plan_unlabeled: bool = False   # True: the plan loss on the unlabeled clips too (their trajectories are free)
    velocity: bool = False         # a velocity head (m/s) on the agents, L1 on their next-key-frame displacement / 0.5 s
    vel_weight: float = 0.2        # the velocity loss's weight
    agent_plan: int = 0            # > 0: the plan head also reads this many top detections (centre, class, score, velocity)
    plan_score: float = 0.3        # ... those scoring at least this
    ego_prior: bool = False        # True: the ego branch is fitted first as the ego-status MLP, then frozen
    map_plan: bool = False         # True: the plan head also reads the map's drivable area ahead (road_strip)
    device: str = "auto"           # auto | cpu | cuda (run time only; not saved in checkpoints)

    #: what a checkpoint's config may hold (curation.planner.checked_config), inclusive
    BOUNDS = {"epochs": (1, 100_000), "batch_size": (1, 65_536), "lr": (0, 10), "weight_decay": (0, 10),
              "plan_lr_mult": (0, 10_000), "width": (1, 256), "modes": (1, 64), "max_agents": (1, 4096),
              "frame_stride": (1, 10_000), "score_min": (0, 1), "top_k": (1, 4096), "half_range": (1, 500),
              "resolution": (0.01, 10), "history": (0, 16), "history_step_s": (0, 10), "min_steps": (0, 10_000_000), "agent_plan": (0, 256), "vel_weight": (0, 100),
              "plan_score": (0, 1),
              "BEV grid cells per side (2·half_range/resolution)":
                  (lambda c: 2 * c["half_range"] / c["resolution"], STRIDE, MAX_GRID, ("half_range", "resolution"))}

    def __post_init__(self):
        check_device(self.device)
        check_config(self)

    @property
    def bev(self) -> BEVConfig:
        return BEVConfig(self.half_range, self.resolution, self.history, self.history_step_s)


def road_dim(cfg: LidarBEVConfig) -> int:
    """The width of the road-ahead input the plan head reads: ``STRIP_DIM`` with ``map_plan``, else 0."""
    return STRIP_DIM if cfg.map_plan else 0


def road_input(pool: Pool, rows: np.ndarray, cfg: LidarBEVConfig) -> np.ndarray | None:
    """(F, STRIP_DIM) float32, the road ahead of the frame ``rows`` with ``map_plan``; else None."""
    return road_strip(pool, rows) if cfg.map_plan else None


# ----------------------------------------------------------------------------- targets
def build_targets(labels, cfg: LidarBEVConfig) -> dict[str, np.ndarray]:
    """Per-frame padded agent targets and heatmaps from Labels (frames in the Labels' order)."""
    G = cfg.bev.size // STRIDE
    cell_m = cfg.resolution * STRIDE
    Fn, Am = labels.n_frames, cfg.max_agents
    frame = labels.frame_of_agent()
    u = (labels.xy + cfg.half_range) / cell_m                       # (A, 2) in output cells
    inside = (u >= 0).all(1) & (u < G).all(1)
    d = np.hypot(labels.xy[:, 0], labels.xy[:, 1])
    order = np.lexsort((d, frame))
    order = order[inside[order]]
    f_o = frame[order]
    first = np.searchsorted(f_o, f_o, side="left")
    slot = np.arange(len(order)) - first
    ok = slot < Am
    a, f, s = order[ok], f_o[ok], slot[ok]
    ci = np.floor(u[a]).astype(np.int64)
    t = empty_targets(Fn, cfg)
    t["cls"][f, s] = labels.cls[a]
    t["cell"][f, s] = ci[:, 0] * G + ci[:, 1]
    t["off"][f, s] = u[a] - ci - 0.5
    t["size"][f, s] = np.log(np.maximum(labels.size[a], 0.1))
    t["yaw"][f, s] = np.stack([np.sin(labels.yaw[a]), np.cos(labels.yaw[a])], -1)
    t["mot"][f, s] = (labels.fut[a] - labels.xy[a][:, None]) * labels.fut_mask[a][..., None]
    t["mmask"][f, s] = labels.fut_mask[a]
    # Gaussian heatmaps, peak 1 at the centre cell, max over agents of a class
    heat = np.zeros((Fn, 3, G, G), np.float32)
    r = 3
    off = np.arange(-r, r + 1)
    gi = ci[:, 0, None, None] + off[None, :, None]
    gj = ci[:, 1, None, None] + off[None, None, :]
    sig = SIGMA_CELLS[labels.cls[a]][:, None, None]
    val = np.exp(-((gi - ci[:, 0, None, None]) ** 2 + (gj - ci[:, 1, None, None]) ** 2) / (2 * sig ** 2))
    gi, gj = np.broadcast_arrays(gi, gj)
    ok = (gi >= 0) & (gi < G) & (gj >= 0) & (gj < G)
    k = np.broadcast_to(np.arange(len(a))[:, None, None], ok.shape)[ok]
    np.maximum.at(heat, (f[k], labels.cls[a][k], gi[ok], gj[ok]), val.astype(np.float32)[ok])
    t["heat"] = (heat * 255).round().astype(np.uint8)
    return t


def empty_targets(n_frames: int, cfg: LidarBEVConfig) -> dict[str, np.ndarray]:
    """The agent targets of frames without agents (cls -1, zero heatmaps): the layout of
    :func:`build_targets`, and what label-free training carries."""
    Fn, Am, G = n_frames, cfg.max_agents, cfg.bev.size // STRIDE
    return {"cls": np.full((Fn, Am), -1, np.int64), "cell": np.zeros((Fn, Am), np.int64),
            "off": np.zeros((Fn, Am, 2), np.float32), "size": np.zeros((Fn, Am, 2), np.float32),
            "yaw": np.zeros((Fn, Am, 2), np.float32), "mot": np.zeros((Fn, Am, 6, 2), np.float32),
            "mmask": np.zeros((Fn, Am, 6), np.float32), "heat": np.zeros((Fn, 3, G, G), np.uint8)}


def plan_loss(out: dict, batch: dict) -> torch.Tensor:
    """L1 of the recorded command's plan against the recorded trajectory (masked steps)."""
    return command_l1(out["plan"], batch["cmd"], batch["ego_fut"], batch["ego_mask"])


def losses(out: dict, batch: dict, modes: int, agent_heads, labels: bool = True,
           vel_weight: float = 0.2) -> dict[str, torch.Tensor]:
    """The training losses of a batch; ``batch["labeled"]`` (B,) float, where present, limits the
    heatmap loss to labeled frames (unlabeled frames carry no agents, so the other agent losses
    skip them already)."""
    if not labels:
        l_plan = plan_loss(out, batch)
        return {"total": l_plan, "plan": l_plan}
    heat_t = batch["heat"].float() / 255.0
    p = torch.sigmoid(out["heat"]).clamp(1e-4, 1 - 1e-4)
    pos = heat_t >= 0.999
    per = torch.where(pos, (1 - p) ** 2 * torch.log(p), (1 - heat_t) ** 4 * p ** 2 * torch.log(1 - p))
    if "labeled" in batch:
        w = batch["labeled"][:, None, None, None]
        per, pos = per * w, pos & (w > 0)
    focal = -per.sum() / pos.sum().clamp(min=1)
    valid = (batch["cls"] >= 0).float()                                  # (B, A)
    nv = valid.sum().clamp(min=1)
    heads = agent_heads(gather_cells(out["feat"], batch["cell"]))        # at the agents' cells
    box_t = torch.cat([batch["off"], batch["size"], batch["yaw"]], dim=-1)
    l_box = ((heads["box"] - box_t).abs().sum(-1) * valid).sum() / nv
    mm = batch["mmask"][:, :, None, :]                                   # (B, A, 1, 6)
    err = ((heads["motion"] - batch["mot"][:, :, None]).abs().sum(-1) * mm).sum(-1) / mm.sum(-1).clamp(min=1)
    best = err.argmin(-1)                                                # winner takes all
    has = valid * (batch["mmask"].sum(-1) > 0).float()
    nh = has.sum().clamp(min=1)
    l_mot = (err.gather(-1, best[..., None])[..., 0] * has).sum() / nh
    logits = heads["mode"]
    l_cls = (F.cross_entropy(logits.reshape(-1, modes), best.reshape(-1), reduction="none") * has.reshape(-1)).sum() / nh
    l_plan = plan_loss(out, batch)
    total = focal + l_box + 0.2 * l_mot + 0.5 * l_cls + l_plan
    ls = {"heat": focal, "box": l_box, "motion": l_mot, "mode": l_cls, "plan": l_plan}
    if "vel" in heads:                    # the next key frame's displacement / 0.5 s, where it is known
        vm = valid * batch["mmask"][:, :, 0]
        ls["vel"] = ((heads["vel"] - batch["mot"][:, :, 0] / STEP_S).abs().sum(-1) * vm).sum() / vm.sum().clamp(min=1)
        total = total + vel_weight * ls["vel"]
    return {"total": total, **ls}


def unlabeled_same_split(pool: Pool, labeled_ids) -> list[str]:
    """The clips of ``pool`` (pool order) not in ``labeled_ids`` whose split is one of the labeled
    clips' splits: the clips whose recorded trajectories ``plan_unlabeled`` trains on (never a val
    or test clip when the labeled clips are train clips)."""
    labeled = set(labeled_ids)
    splits = set(pool.clips.loc[list(labeled), "split"]) if labeled else set()
    return [c for c, s in zip(pool.clip_ids, pool.clips["split"]) if c not in labeled and s in splits]


# ----------------------------------------------------------------------------- planner
class FittedLidarBEV:
    name = "lidar-bev"

    def __init__(self, config: LidarBEVConfig, net: BEVNet, history: list[dict] | None = None,
                 name: str | None = None):
        self.config, self.net = config, net.eval()
        self.history = history or []
        if name is not None:  # a registered variant's name (its checkpoints' planner name)
            self.name = name

    def save(self, path: str) -> None:
        save_checkpoint(path, self.name, {**saved_config(self.config), "train_history": self.history},
                        self.net.state_dict())

    def forward_rows(self, pool: Pool, clip_ids, progress: bool = False, clips_per_chunk: int = 64):
        """Raw network outputs for every key frame of the clips, in batches of 128 frames (a
        generator of (first row, outputs)); the BEV is read a chunk of clips at a time."""
        cfg = self.config
        set_threads()
        device = resolve_device(cfg.device)
        clip_ids = list(clip_ids)
        self.net.to(device).eval()
        road_all = road_input(pool, pool.frame_rows(clip_ids), cfg)   # the map's tables and masks read once
        start = 0
        for c in range(0, len(clip_ids), clips_per_chunk):
            chunk = clip_ids[c:c + clips_per_chunk]
            bev = load_bev(pool, chunk, cfg.bev, progress=progress)
            ego = ego_state(pool, pool.frame_rows(chunk))
            road = None if road_all is None else road_all[start:start + len(ego)]
            with torch.no_grad():
                for s in range(0, len(ego), 128):
                    x = bev_input(torch.from_numpy(bev[s:s + 128]).to(device))
                    r = None if road is None else torch.from_numpy(road[s:s + 128]).to(device)
                    yield start + s, self.net(x, torch.from_numpy(ego[s:s + 128]).to(device), r)
            start += len(ego)

    def predict(self, pool: Pool, clip_ids, progress: bool = False) -> PlannerOutputs:
        cfg = self.config
        clip_ids = list(clip_ids)
        rows = pool.frame_rows(clip_ids)
        G = cfg.bev.size // STRIDE
        cell_m = cfg.resolution * STRIDE
        plans, embs, parts = [], [], []
        bar = tqdm(total=len(rows), desc="predict", unit="frame", disable=not progress)
        for _, out in self.forward_rows(pool, clip_ids, progress=progress):
            plans.append(out["plan"].cpu().numpy())
            embs.append(out["embedding"].cpu().numpy())
            parts.append(decode(out, cfg, G, cell_m, self.net.agent_heads))
            bar.update(len(plans[-1]))
        bar.close()
        if not plans:
            plans, embs = [np.zeros((0, 3, 6, 2))], [np.zeros((0, 128))]
            parts = [(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, cfg.modes, 6, 2)),
                      np.zeros((0, cfg.modes)), np.zeros((0, 2)) if cfg.velocity else None)]
        counts = np.concatenate([p[0] for p in parts])
        agents = dict(agent_offsets=np.concatenate([[0], np.cumsum(counts)]),
                      agent_xy=np.concatenate([p[1] for p in parts]), agent_score=np.concatenate([p[2] for p in parts]),
                      agent_class=np.concatenate([p[3] for p in parts]), agent_traj=np.concatenate([p[4] for p in parts]),
                      agent_mode_prob=np.concatenate([p[5] for p in parts]))
        if cfg.velocity:  # the velocity head's m/s, for the perception metrics' AVE
            agents["agent_velocity"] = np.concatenate([p[6] for p in parts])
        return outputs_for_rows(pool, rows, np.concatenate(plans), np.concatenate(embs), **agents)


def decode(out: dict, cfg: LidarBEVConfig, G: int, cell_m: float, agent_heads):
    """Peaks of the heatmaps (3×3 max) -> per-frame counts and agent arrays (frame-major): counts, xy,
    score, class, traj, mode prob and, with a velocity head, velocity (A, 2) m/s (else None)."""
    score, cls, cell = heat_peaks(out["heat"], cfg.top_k)
    keep = score >= cfg.score_min
    heads = agent_heads(gather_cells(out["feat"], cell))
    xy, traj = agent_geometry(heads, cell, G, cell_m, cfg.half_range)
    prob = torch.softmax(heads["mode"], dim=-1)
    counts = keep.sum(1).cpu().numpy().astype(np.int64)
    m = keep.cpu().numpy()
    vel = heads["vel"].cpu().numpy()[m] if "vel" in heads else None
    return (counts, *(t.cpu().numpy()[m] for t in (xy, score, cls, traj, prob)), vel)


def train_net(net: BEVNet, cfg: LidarBEVConfig, bev: torch.Tensor, tg: dict[str, torch.Tensor],
              frame_idx: np.ndarray, seed: int, loss_fn, progress: bool = False) -> list[dict]:
    """The optimiser loop shared by the BEV planners: every ``frame_stride``-th frame per epoch (the
    offset rotating), AdamW with the plan heads at ``lr × plan_lr_mult``, a cosine schedule over
    max(epochs × batches, min_steps) steps; at least ``epochs`` epochs, more (whole or cut at the
    last step) when the floor asks for them. ``loss_fn(out, batch)`` -> dict with "total". Returns
    the per-epoch history (loss, samples, samples/s, steps so far). The net is trained in place on
    ``cfg.device``; ``bev`` and ``tg`` stay on the CPU and travel a batch at a time."""
    device = resolve_device(cfg.device)
    net.to(device)
    plan_ids = {id(p) for p in net.plan_parameters()}
    groups = [{"params": [p for p in net.parameters() if id(p) not in plan_ids], "lr": cfg.lr},
              {"params": net.plan_parameters(), "lr": cfg.lr * cfg.plan_lr_mult}]
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = [int(np.ceil(((frame_idx + e) % cfg.frame_stride == 0).sum() / cfg.batch_size))
                       for e in range(cfg.epochs)]
    total = max(sum(steps_per_epoch), int(cfg.min_steps))
    if total > 0 and not len(frame_idx):
        raise ActiveADError("no key frames to train on")
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(total, 1))
    rng = np.random.default_rng(seed)
    history = []
    bar = tqdm(total=total, desc="train", unit="step", disable=not progress)
    net.train()
    step, e = 0, 0
    while e < cfg.epochs or step < total:
        sel = np.flatnonzero((frame_idx + e) % cfg.frame_stride == 0)
        perm = sel[rng.permutation(len(sel))]
        t0, tot, nb, seen = time.perf_counter(), 0.0, 0, 0
        for s in range(0, len(perm), cfg.batch_size):
            if step >= total:
                break
            b = torch.from_numpy(np.sort(perm[s:s + cfg.batch_size]))
            batch = {k: v[b].to(device) for k, v in tg.items()}
            x = bev_input(bev[b].to(device))
            out = net(x, batch["ego"], batch.get("road"))
            ls = loss_fn(out, batch)
            opt.zero_grad(set_to_none=True)
            ls["total"].backward()
            opt.step()
            sched.step()
            tot += float(ls["total"].detach())
            nb += 1
            step += 1
            seen += len(b)
            bar.update(1)
        dt = time.perf_counter() - t0
        # no wall-clock figure in the record: it goes into the checkpoint, whose bytes the seed fixes
        history.append({"epoch": e, "loss": tot / max(nb, 1), "samples": int(seen), "steps": step})
        bar.set_postfix(epoch=e, loss=f"{history[-1]['loss']:.3f}", samples_per_s=f"{seen / max(dt, 1e-9):.0f}")
        e += 1
    bar.close()
    return history


def fit_ego_prior(net: BEVNet, tg: dict[str, torch.Tensor], seed: int, device: str) -> None:
    """``ego_prior`` (DESIGN.md §5): fit ``net.ego_plan`` on the training frames' ego states and
    recorded trajectories with the ego-status MLP's own recipe (:func:`model.reference.fit_ego_net`,
    300 epochs of every frame), load it and freeze it, so that the BEV branch learns only a residual
    on a converged ego plan. ``tg``: the training tensors (ego (F, 6), ego_fut (F, 6, 2) m,
    ego_mask (F, 6), cmd (F,)); the same layer sizes as the ego-status MLP's."""
    from model.reference import EgoMLPConfig, fit_ego_net
    prior = fit_ego_net(tg["ego"], tg["ego_fut"], tg["ego_mask"], tg["cmd"], EgoMLPConfig(device=device), seed)
    net.ego_plan.load_state_dict(prior.net.state_dict())
    net.ego_plan.requires_grad_(False)


class LidarBEVPlanner:
    """The built-in LiDAR planner; parameters only in ``__init__`` (see :class:`LidarBEVConfig`)."""

    name = "lidar-bev"
    config_cls = LidarBEVConfig
    fitted_cls = FittedLidarBEV
    #: the options a registered variant sets other than ``config_cls``'s defaults; a variant is a
    #: subclass with its own ``name`` (also its checkpoints' planner name) and these
    defaults: dict = {}

    def __init__(self, **params):
        self.config = self.config_cls(**{**self.defaults, **params})

    def get_params(self) -> dict:
        return asdict(self.config)

    def make_net(self, cfg) -> BEVNet:
        return BEVNet(cfg.width, cfg.modes, velocity=cfg.velocity, agent_plan=cfg.agent_plan,
                      half_range=cfg.half_range, cell_m=cfg.resolution * STRIDE, agent_score=cfg.plan_score,
                      road_dim=road_dim(cfg))

    def loss_fn(self, cfg, net):
        """``(out, batch) -> dict`` of losses with "total"."""
        return lambda out, batch: losses(out, batch, cfg.modes, net.agent_heads, cfg.labels, cfg.vel_weight)

    def sensor_inputs(self, pool: Pool, clip_ids) -> np.ndarray:
        """The planner's raw input for label-free baselines (VAAL, ActiveFT's encoder): the cached BEV
        of every key frame of ``clip_ids``, (F, 8, H, W) uint8 in {0, 1} (its bit planes)."""
        bev = load_bev(pool, list(clip_ids), self.config.bev, progress=False)
        return ((bev[:, None] >> np.arange(8, dtype=np.uint8)[None, :, None, None]) & 1).astype(np.uint8)

    def fit(self, pool: Pool, labeled_ids, oracle, seed: int, epochs: int | None = None,
            progress: bool = False):
        cfg = self.config if epochs is None else self.config_cls(**{**asdict(self.config), "epochs": int(epochs)})
        seed_everything(seed)
        ids = list(labeled_ids)
        rows = pool.frame_rows(ids)
        if cfg.labels:
            labels = oracle.reveal(ids)
            lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[rows])
            if (lrows < 0).any():
                raise ActiveADError(f"the Oracle returned no labels for {int((lrows < 0).sum())} key frames of the labeled clips")
            targets = build_targets(labels.take(lrows), cfg)          # frames in this pool's order
        else:
            targets = empty_targets(len(rows), cfg)
        free = unlabeled_same_split(pool, ids) if cfg.plan_unlabeled else []
        if free:                                                       # their frames after the labeled ones
            frows = pool.frame_rows(free)
            none = empty_targets(len(frows), cfg)
            targets = {k: np.concatenate([v, none[k]]) for k, v in targets.items()}
            targets["labeled"] = np.repeat(np.array([1, 0], np.float32), [len(rows), len(frows)])
            ids, rows = ids + free, np.concatenate([rows, frows])
        bev = torch.from_numpy(load_bev(pool, ids, cfg.bev, progress=progress))
        tg = {k: torch.from_numpy(v) for k, v in targets.items()}
        tg["ego"] = torch.from_numpy(ego_state(pool, rows))
        if cfg.map_plan:
            tg["road"] = torch.from_numpy(road_input(pool, rows, cfg))
        tg["cmd"] = torch.from_numpy(pool.command_index[rows].astype(np.int64))
        tg["ego_fut"] = torch.from_numpy(pool.ego_fut[rows].astype(np.float32))
        tg["ego_mask"] = torch.from_numpy(pool.ego_fut_mask[rows].astype(np.float32))
        frame_idx = pool.frames["frame_idx"].to_numpy()[rows]
        net = self.make_net(cfg).to(memory_format=torch.channels_last)
        if cfg.ego_prior:
            fit_ego_prior(net, tg, seed, cfg.device)
        history = train_net(net, cfg, bev, tg, frame_idx, seed, self.loss_fn(cfg, net), progress)
        return self.fitted_cls(cfg, net, history, name=self.name)

    def load(self, path: str):
        _, config, state = load_checkpoint(path, self.name)
        history = []
        if isinstance(config, dict):
            history = config.pop("train_history", [])
            if isinstance(config.get("history"), list):     # before 2026-12-21 the training history took
                history = config.pop("history")             # the BEV's key; such a checkpoint had the default 2
            if not (isinstance(history, list) and all(isinstance(h, dict) for h in history)):
                raise CheckpointError(f"{path}: config field 'train_history' is not a list of epoch records")
        cfg = self.config_cls(**{**self.defaults, **checked_config(path, config, self.config_cls),
                                 "device": self.config.device})
        net = self.make_net(cfg)
        load_weights(path, net, state)
        return self.fitted_cls(cfg, net.to(memory_format=torch.channels_last), history, name=self.name)


class LidarBEVFreePlanner(LidarBEVPlanner):
    """lidar-bev with ``plan_unlabeled`` on (DESIGN.md §5): the boxes and agent futures of the
    labeled clips, the recorded trajectories of every clip of their split. Registered as
    ``lidar-bev-free`` so that ``loop``, ``curate`` and ``bench`` can name it."""

    name = "lidar-bev-free"
    defaults = {"plan_unlabeled": True}


class LidarBEVPriorPlanner(LidarBEVPlanner):
    """lidar-bev with ``ego_prior`` on (DESIGN.md §5): the plan head's ego branch is the ego-status
    MLP fitted to convergence on the labeled clips, frozen, and the BEV branch learns the residual.
    Registered as ``lidar-bev-prior`` so that ``loop``, ``curate`` and ``bench`` can name it."""

    name = "lidar-bev-prior"
    defaults = {"ego_prior": True}


class MapBEVPlanner(LidarBEVPlanner):
    """lidar-bev whose plan head also reads the road ahead from the pool's map (DESIGN.md §5):
    the drivable share of three lateral bands at 24 distances ahead of each key frame
    (:func:`curation.pool.maps.road_strip`). The map is the dataset's, on every clip, and costs no
    annotation; labels still reach the planner only through the Oracle. Registered as ``map-bev``."""

    name = "map-bev"
    defaults = {"map_plan": True}


class MapBEVPriorPlanner(LidarBEVPlanner):
    """map-bev with ``ego_prior`` on (DESIGN.md §5): lidar-bev-prior's converged, frozen ego branch,
    and a plan head that also reads the road ahead. Registered as ``map-bev-prior``."""

    name = "map-bev-prior"
    defaults = {"map_plan": True, "ego_prior": True}
