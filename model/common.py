"""Shared pieces of the built-in planners: ego-state features, checkpoints, seeding, empty agents."""

from __future__ import annotations

import io
import json
import os
from dataclasses import asdict

import numpy as np
import torch

from curation.errors import ActiveADError
from curation.outputs import PlannerOutputs
from curation.planner import read_checkpoint
from curation.pool import Pool
from curation.pool.writer import atomic_write_bytes

STEP_S = 0.5
TIMES = STEP_S * np.arange(1, 7)          # (6,) s, the future steps
MAX_THREADS = 2
THREADS_ENV = "ACTIVEAD_TORCH_THREADS"   # torch intra-op threads (default 1, at most 2)


DEVICES = ("auto", "cpu", "cuda")
RUNTIME_KEYS = ("device",)               # planner-config keys that are not part of a checkpoint


class CheckpointError(ActiveADError):
    """A checkpoint file that is missing, malformed or for another planner."""


class DeviceError(ActiveADError):
    """A device that is not one of auto, cpu, cuda, or CUDA asked for where there is none."""


def check_device(device: str) -> str:
    """Validate a planner-config ``device`` (auto | cpu | cuda) and return it unchanged; ``cuda``
    without a CUDA device raises a one-line :class:`DeviceError`."""
    if device not in DEVICES:
        raise DeviceError(f"device '{device}' is not one of {', '.join(DEVICES)}")
    if device == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"device 'cuda': CUDA is not available on this machine (torch {torch.__version__}); "
                          "use --device auto or cpu")
    return device


def resolve_device(device: str) -> torch.device:
    """auto -> cuda when CUDA is available, else cpu."""
    check_device(device)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device)


def saved_config(config) -> dict:
    """A planner-config dataclass as the dict a checkpoint records (run-time keys such as ``device``
    left out, so a checkpoint trained on a GPU loads the same anywhere)."""
    d = asdict(config)
    for k in RUNTIME_KEYS:
        d.pop(k, None)
    return d


def ego_state(pool: Pool, rows: np.ndarray) -> np.ndarray:
    """(F, 6) float32 [speed/10, accel/3, yaw_rate/0.5, one-hot command (right, left, straight)]."""
    fr = pool.frames
    speed = fr["speed"].to_numpy(np.float64)[rows]
    accel = fr["accel"].to_numpy(np.float64)[rows]
    yr = fr["yaw_rate"].to_numpy(np.float64)[rows]
    cmd = pool.command_index[rows].astype(np.int64)
    x = np.zeros((len(rows), 6), dtype=np.float32)
    x[:, 0], x[:, 1], x[:, 2] = speed / 10.0, accel / 3.0, yr / 0.5
    x[np.arange(len(rows)), 3 + cmd] = 1.0
    return np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def constant_velocity_plan(speed: np.ndarray) -> np.ndarray:
    """(F,) m/s -> (F, 3, 6, 2): straight ahead at the current speed, the same for every command."""
    speed = np.nan_to_num(np.asarray(speed, dtype=np.float64))
    plan = np.zeros((len(speed), 3, 6, 2), dtype=np.float32)
    plan[..., 0] = speed[:, None, None] * TIMES[None, None, :]
    return plan


def command_l1(plans: torch.Tensor, cmd: torch.Tensor, fut: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The plan loss of every built-in planner: L1 (m) of the recorded command's plan against the
    recorded future, over the valid steps. plans (B, C, T, 2) one plan per command, cmd (B,) the
    recorded command index, fut (B, T, 2) m, mask (B, T) 1 where the step is recorded."""
    plan = plans[torch.arange(cmd.shape[0], device=cmd.device), cmd]
    return ((plan - fut).abs().sum(-1) * mask).sum() / mask.sum().clamp(min=1)


def empty_agents(n_frames: int, k: int = 6) -> dict:
    """PlannerOutputs agent fields for frames without agents."""
    return dict(agent_offsets=np.zeros(n_frames + 1, dtype=np.int64), agent_xy=np.zeros((0, 2)),
                agent_score=np.zeros(0), agent_class=np.zeros(0), agent_traj=np.zeros((0, k, 6, 2)),
                agent_mode_prob=np.zeros((0, k)))


def outputs_for_rows(pool: Pool, rows: np.ndarray, plan: np.ndarray, embedding=None, **agents) -> PlannerOutputs:
    agents = agents or empty_agents(len(rows))
    return PlannerOutputs(sample_token=pool.frames["sample_token"].to_numpy(dtype=str)[rows], ego_plan=plan,
                          embedding=embedding, **agents)


def seed_everything(seed: int) -> None:
    torch.manual_seed(int(seed))
    torch.use_deterministic_algorithms(True, warn_only=True)
    set_threads()


def set_threads() -> int:
    """torch threads from $ACTIVEAD_TORCH_THREADS (default 1, capped at 2). On a shared 2-core
    machine two threads under contention train ~9x slower than one (OpenMP waits)."""
    try:
        n = int(os.environ.get(THREADS_ENV, "1"))
    except ValueError:
        n = 1
    n = max(1, min(n, MAX_THREADS))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def save_checkpoint(path: str, planner: str, config: dict, state: dict | None = None) -> None:
    """One file: {"planner", "config" (a JSON string), "state" (tensors)}; written atomically."""
    buf = io.BytesIO()
    torch.save({"format": "activead.checkpoint/v1", "planner": planner, "config": json.dumps(config, sort_keys=True),
                "state": {k: v.detach().cpu() for k, v in (state or {}).items()}}, buf)
    atomic_write_bytes(os.path.abspath(path), buf.getvalue())


def load_checkpoint(path: str, planner: str | None = None) -> tuple[str, dict, dict]:
    """(planner name, config, state) read with ``weights_only=True``."""
    try:
        ck = read_checkpoint(path)
    except ActiveADError as e:
        raise CheckpointError(str(e)) from None
    if ck.get("format") != "activead.checkpoint/v1":
        raise CheckpointError(f"{path}: field 'format' is not 'activead.checkpoint/v1'")
    if planner is not None and ck.get("planner") != planner:
        raise CheckpointError(f"{path}: field 'planner' is '{ck.get('planner')}', expected '{planner}'")
    try:
        config = json.loads(ck["config"])
    except (KeyError, TypeError, ValueError, RecursionError) as e:  # also nested too deep, an integer too long
        raise CheckpointError(f"{path}: field 'config' is not JSON ({(str(e).splitlines() or [type(e).__name__])[0][:80]})") from None
    return ck["planner"], config, ck.get("state", {})

