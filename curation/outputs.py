"""PlannerOutputs (DESIGN.md §2) and its file format ``activead.outputs/v1``.

One ``.npz`` readable with ``allow_pickle=False``. Per key frame F and agent A (agents ragged as CSR
offsets): positions are metres in the current ego frame of that key frame (x forward, y left),
trajectories are cumulative positions at +0.5 .. +3 s.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, fields

import numpy as np

from curation.errors import OutputsError
from curation.io import atomic_file, input_file, npy_header

SCHEMA = "activead.outputs/v1"
OPTIONAL = ("embedding", "agent_velocity")  # keys a file may leave out
AGENT_CLASSES = ("vehicle", "pedestrian", "cyclist")
PROB_TOL = 1e-3
#: ego-frame metres a position may lie from the ego: a 3 s plan or prediction beyond this is a broken
#: file, and its squares would overflow the criteria's float32 kernels
MAX_ABS_M = 10_000.0
MAX_OUTPUTS_BYTES = 8 << 30   # default cap on an outputs file's loaded arrays (bytes)
MAX_EXPANSION = 200           # a member may expand at most this many times its compressed size


@dataclass(frozen=True)
class PlannerOutputs:
    """sample_token (F,) str; ego_plan (F, 3, 6, 2) float32 in command order [right, left, straight];
    agent_offsets (F+1,) int64; agent_xy (A, 2); agent_score (A,) in [0, 1]; agent_class (A,) int8
    (0 vehicle, 1 pedestrian, 2 cyclist); agent_traj (A, K, 6, 2); agent_mode_prob (A, K) rows
    summing to 1; embedding (F, D) optional; agent_velocity (A, 2) m/s in the frame's ego coordinates,
    optional (a planner with a velocity head: motion-bev), read by the perception metrics' AVE."""

    sample_token: np.ndarray
    ego_plan: np.ndarray
    agent_offsets: np.ndarray
    agent_xy: np.ndarray
    agent_score: np.ndarray
    agent_class: np.ndarray
    agent_traj: np.ndarray
    agent_mode_prob: np.ndarray
    embedding: np.ndarray | None = None
    agent_velocity: np.ndarray | None = None

    def __post_init__(self):
        conv = {
            "sample_token": lambda a: np.asarray(a).astype(str),
            "ego_plan": lambda a: np.asarray(a, dtype=np.float32),
            "agent_offsets": lambda a: np.asarray(a, dtype=np.int64),
            "agent_xy": lambda a: np.asarray(a, dtype=np.float32),
            "agent_score": lambda a: np.asarray(a, dtype=np.float32),
            "agent_class": lambda a: np.asarray(a, dtype=np.int8),
            "agent_traj": lambda a: np.asarray(a, dtype=np.float32),
            "agent_mode_prob": lambda a: np.asarray(a, dtype=np.float32),
        }
        for k, f in conv.items():
            object.__setattr__(self, k, f(getattr(self, k)))
        for k in OPTIONAL:
            if getattr(self, k) is not None:
                object.__setattr__(self, k, np.asarray(getattr(self, k), dtype=np.float32))
        validate(self)

    @property
    def n_frames(self) -> int:
        return int(self.sample_token.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.agent_traj.shape[1])

    def frame_of_agent(self) -> np.ndarray:
        """(A,) int64: the frame row of each agent."""
        counts = np.diff(self.agent_offsets)
        return np.repeat(np.arange(self.n_frames, dtype=np.int64), counts)

    def take(self, rows: np.ndarray) -> PlannerOutputs:
        """The outputs of these frame rows, in this order."""
        rows = np.asarray(rows, dtype=np.int64)
        starts, ends = self.agent_offsets[rows], self.agent_offsets[rows + 1]
        counts = ends - starts
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        agent_rows = (np.repeat(starts - offsets[:-1], counts) + np.arange(offsets[-1])) if len(rows) else \
            np.zeros(0, dtype=np.int64)
        return PlannerOutputs(
            sample_token=self.sample_token[rows], ego_plan=self.ego_plan[rows], agent_offsets=offsets,
            agent_xy=self.agent_xy[agent_rows], agent_score=self.agent_score[agent_rows],
            agent_class=self.agent_class[agent_rows], agent_traj=self.agent_traj[agent_rows],
            agent_mode_prob=self.agent_mode_prob[agent_rows],
            embedding=None if self.embedding is None else self.embedding[rows],
            agent_velocity=None if self.agent_velocity is None else self.agent_velocity[agent_rows])

    @staticmethod
    def concat(parts: list[PlannerOutputs]) -> PlannerOutputs:
        if not parts:
            raise OutputsError("nothing to concatenate")
        offs = [parts[0].agent_offsets]
        base = parts[0].agent_offsets[-1]
        for p in parts[1:]:
            offs.append(p.agent_offsets[1:] + base)
            base += p.agent_offsets[-1]
        opt = {k: np.concatenate([getattr(p, k) for p in parts])  # kept only where every part has it
               if all(getattr(p, k) is not None for p in parts) else None for k in OPTIONAL}
        return PlannerOutputs(
            sample_token=np.concatenate([p.sample_token for p in parts]),
            ego_plan=np.concatenate([p.ego_plan for p in parts]), agent_offsets=np.concatenate(offs),
            agent_xy=np.concatenate([p.agent_xy for p in parts]),
            agent_score=np.concatenate([p.agent_score for p in parts]),
            agent_class=np.concatenate([p.agent_class for p in parts]),
            agent_traj=np.concatenate([p.agent_traj for p in parts]),
            agent_mode_prob=np.concatenate([p.agent_mode_prob for p in parts]), **opt)


def _first_bad(mask: np.ndarray) -> int:
    flat = np.flatnonzero(np.asarray(mask).reshape(mask.shape[0], -1).any(axis=1)) if mask.ndim > 1 \
        else np.flatnonzero(mask)
    return int(flat[0])


def validate(o: PlannerOutputs, where: str = "PlannerOutputs") -> None:
    """Shapes, dtypes, CSR offsets, probabilities, finiteness and positions within :data:`MAX_ABS_M`;
    raises naming key and first bad index."""
    def err(key, msg):
        raise OutputsError(f"{where}: key '{key}': {msg}")

    F = o.sample_token.shape[0] if o.sample_token.ndim == 1 else err("sample_token", f"must be 1-D, got shape {o.sample_token.shape}")
    if o.ego_plan.shape != (F, 3, 6, 2):
        err("ego_plan", f"shape {o.ego_plan.shape}, expected ({F}, 3, 6, 2)")
    if o.agent_offsets.shape != (F + 1,):
        err("agent_offsets", f"shape {o.agent_offsets.shape}, expected ({F + 1},)")
    if F + 1 and o.agent_offsets[0] != 0:
        err("agent_offsets", f"must start at 0, index 0 is {o.agent_offsets[0]}")
    d = np.diff(o.agent_offsets)
    if (d < 0).any():
        i = int(np.flatnonzero(d < 0)[0]) + 1
        err("agent_offsets", f"not monotonic at index {i} ({o.agent_offsets[i - 1]} > {o.agent_offsets[i]})")
    A = int(o.agent_offsets[-1])
    if o.agent_xy.shape != (A, 2):
        err("agent_xy", f"shape {o.agent_xy.shape}, expected ({A}, 2) from agent_offsets[-1]")
    for key in ("agent_score", "agent_class"):
        if getattr(o, key).shape != (A,):
            err(key, f"shape {getattr(o, key).shape}, expected ({A},)")
    if o.agent_traj.ndim != 4 or o.agent_traj.shape[0] != A or o.agent_traj.shape[2:] != (6, 2):
        err("agent_traj", f"shape {o.agent_traj.shape}, expected ({A}, K, 6, 2)")
    K = o.agent_traj.shape[1]
    if K < 1:
        err("agent_traj", "needs at least one mode")
    if o.agent_mode_prob.shape != (A, K):
        err("agent_mode_prob", f"shape {o.agent_mode_prob.shape}, expected ({A}, {K})")
    if o.embedding is not None and (o.embedding.ndim != 2 or o.embedding.shape[0] != F):
        err("embedding", f"shape {o.embedding.shape}, expected ({F}, D)")
    if o.agent_velocity is not None and o.agent_velocity.shape != (A, 2):
        err("agent_velocity", f"shape {o.agent_velocity.shape}, expected ({A}, 2) from agent_offsets[-1]")
    for key in ("ego_plan", "agent_xy", "agent_score", "agent_traj", "agent_mode_prob") + OPTIONAL:
        a = getattr(o, key)
        if a is not None and a.size and not np.isfinite(a).all():
            err(key, f"non-finite value at index {_first_bad(~np.isfinite(a))}")
    for key in ("ego_plan", "agent_xy", "agent_traj"):
        a = getattr(o, key)
        bad = np.abs(a) > MAX_ABS_M
        if bad.any():
            i = _first_bad(bad)
            err(key, f"{float(np.abs(a[i]).max()):g} m at index {i}, beyond the {MAX_ABS_M:g} m (ego frame) "
                     f"a position may lie from the ego")
    if A:
        bad = (o.agent_score < 0) | (o.agent_score > 1)
        if bad.any():
            err("agent_score", f"outside [0, 1] at index {_first_bad(bad)}")
        bad = (o.agent_class < 0) | (o.agent_class >= len(AGENT_CLASSES))
        if bad.any():
            err("agent_class", f"value {o.agent_class[_first_bad(bad)]} at index {_first_bad(bad)} "
                               f"(0 vehicle, 1 pedestrian, 2 cyclist)")
        neg = o.agent_mode_prob < -PROB_TOL
        if neg.any():
            i, k = np.argwhere(neg)[0]
            err("agent_mode_prob", f"row {i} mode {k} is {o.agent_mode_prob[i, k]:g}, a probability below 0")
        bad = np.abs(o.agent_mode_prob.sum(axis=1) - 1) > PROB_TOL
        if bad.any():
            i = _first_bad(bad)
            err("agent_mode_prob", f"row {i} sums to {o.agent_mode_prob[i].sum():.6f}, expected 1 ± {PROB_TOL}")


def save_outputs(path: str, o: PlannerOutputs) -> None:
    """Write ``activead.outputs/v1`` atomically (see :mod:`curation.io`)."""
    arrays = {f.name: getattr(o, f.name) for f in fields(o) if getattr(o, f.name) is not None}
    arrays["sample_token"] = o.sample_token.astype(str)
    with atomic_file(path) as f:
        np.savez(f, schema=np.array(SCHEMA), **arrays)


def max_outputs_bytes() -> int:
    """The cap on an outputs file's array bytes once loaded: ``$ACTIVEAD_MAX_OUTPUTS_BYTES``, else 8 GiB."""
    v = os.environ.get("ACTIVEAD_MAX_OUTPUTS_BYTES", "")
    return int(v) if v.isdigit() else MAX_OUTPUTS_BYTES


def _check_members(path: str, zf: zipfile.ZipFile, cap: int) -> None:
    """Bound every ``.npy`` member before anything is allocated: a plain dtype (no objects, so no
    pickle), the header's shape × itemsize equal to the member's stored length, the sum under
    ``cap`` and no member expanding more than :data:`MAX_EXPANSION` times its compressed size."""
    total = 0
    for info in zf.infolist():
        key = info.filename.removesuffix(".npy")
        if info.file_size > info.compress_size * MAX_EXPANSION + (1 << 20):
            raise OutputsError(f"{path}: key '{key}' expands {info.compress_size} bytes to {info.file_size} "
                               f"(more than {MAX_EXPANSION}x: refused as a compression bomb)")
        try:
            with zf.open(info) as f:
                shape, _fortran, dtype = npy_header(f)
                offset = f.tell()
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise OutputsError(f"{path}: key '{key}' is not a readable .npy member ({e})") from None
        if dtype.hasobject or dtype.kind not in "biufcUS" or dtype.fields is not None:
            raise OutputsError(f"{path}: key '{key}' has dtype {dtype}, not a plain numeric or string dtype")
        n = 1
        for d in shape:
            n *= int(d)
        nbytes = n * dtype.itemsize
        if nbytes > cap:
            raise OutputsError(f"{path}: key '{key}' claims shape {tuple(shape)} of {dtype} ({nbytes} bytes), over "
                               f"the cap of {cap} bytes ($ACTIVEAD_MAX_OUTPUTS_BYTES)")
        if nbytes != info.file_size - offset:
            raise OutputsError(f"{path}: key '{key}' claims shape {tuple(shape)} of {dtype} ({nbytes} bytes) but "
                               f"holds {info.file_size - offset} bytes")
        total += nbytes
        if total > cap:
            raise OutputsError(f"{path}: the arrays add up to more than the cap of {cap} bytes "
                               f"($ACTIVEAD_MAX_OUTPUTS_BYTES)")


def load_outputs(path: str) -> PlannerOutputs:
    """Read and validate an ``activead.outputs/v1`` file (bounded: see :func:`_check_members`)."""
    input_file(path, OutputsError, "planner outputs file (activead.outputs/v1 .npz)")
    try:
        with open(path, "rb") as f:
            head = f.read(6)
    except OSError as e:
        raise OutputsError(f"{path}: cannot read ({e.strerror})") from None
    if head == b"\x93NUMPY":
        raise OutputsError(f"{path}: is a single .npy array, not an activead.outputs/v1 .npz (write it with "
                           f"activead predict or curation.outputs.save_outputs)")
    try:
        with zipfile.ZipFile(path) as zf:
            _check_members(path, zf, max_outputs_bytes())
    except zipfile.BadZipFile as e:
        raise OutputsError(f"{path}: not a readable .npz ({e})") from None
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:
        raise OutputsError(f"{path}: not a readable .npz ({e})") from None
    try:
        with z:
            kw = _read_members(path, z)
    except OutputsError:
        raise
    except Exception as e:  # a member that fails its CRC or ends early
        raise OutputsError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    dtypes = {"agent_offsets": np.integer, "agent_class": np.integer, "ego_plan": np.floating,
              "agent_xy": np.floating, "agent_score": np.floating, "agent_traj": np.floating,
              "agent_mode_prob": np.floating}
    for k, kind in dtypes.items():
        if not np.issubdtype(kw[k].dtype, kind):
            raise OutputsError(f"{path}: key '{k}' has dtype {kw[k].dtype}, expected {kind.__name__}")
    for k in OPTIONAL:  # converted to float32: a str or complex member would not be
        if k in kw and kw[k].dtype.kind not in "biuf":
            raise OutputsError(f"{path}: key '{k}' has dtype {kw[k].dtype}, expected a real number dtype")
    if kw["sample_token"].dtype.kind not in "US":
        raise OutputsError(f"{path}: key 'sample_token' has dtype {kw['sample_token'].dtype}, expected str")
    try:
        return PlannerOutputs(**kw)
    except OutputsError as e:
        raise OutputsError(f"{path}: {str(e).removeprefix('PlannerOutputs: ')}") from None


def _read_members(path: str, z) -> dict:
    keys = set(z.files)
    if "schema" not in keys:
        raise OutputsError(f"{path}: key 'schema' is missing (expected '{SCHEMA}')")
    schema = z["schema"]
    if schema.dtype.kind not in "US" or schema.size != 1 or str(schema.reshape(())) != SCHEMA:
        raise OutputsError(f"{path}: key 'schema' is '{str(schema)[:60]}', expected '{SCHEMA}'")
    required = [f.name for f in fields(PlannerOutputs) if f.name not in OPTIONAL]
    for k in required:
        if k not in keys:
            raise OutputsError(f"{path}: key '{k}' is missing")
    kw = {k: z[k] for k in required}
    kw.update({k: z[k] for k in OPTIONAL if k in keys})  # each z[k] decompresses its member: read once
    return kw
