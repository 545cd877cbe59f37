"""Reader for datasets in the nuScenes schema (v1.0-mini, v1.0-trainval, the simulated pool).

Reads only scene, sample, sample_data, ego_pose, calibrated_sensor, sensor and log (never the
annotations: those are the Oracle's), plus the CAN bus ``pose`` messages where present.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from curation.errors import ActiveADError, PoolError
from curation.io import atomic_write_bytes, open_regular, read_npy
from curation.pool import rules, splits
from curation.pool.contract import Pool, PoolSource
from curation.pool.default import activead_home
from curation.pool.jsontable import Prefilter, load_json, read_columns, read_small
from curation.pool.paths import is_plain_token, resolve_inside, safe_name, unsafe_relpaths

LIDAR_CHANNEL = "LIDAR_TOP"
BUILD_STARTED = ".activead-build"  # written first by `pool build-sim`; its completion marker is written last
ROTATION_NORM_TOL = 0.01  # a quaternion's norm may differ from 1 by this much (rounding in the tables)

_SAMPLE_DATA = pa.schema([("token", pa.string()), ("sample_token", pa.string()),
                          ("ego_pose_token", pa.string()), ("calibrated_sensor_token", pa.string()),
                          ("filename", pa.string()), ("timestamp", pa.int64()),
                          ("is_key_frame", pa.bool_())])
_EGO_POSE = pa.schema([("token", pa.string()), ("translation", pa.list_(pa.float64())),
                       ("rotation", pa.list_(pa.float64())), ("timestamp", pa.int64())])


def _dangling(path: str, tokens: np.ndarray, field: str, values: np.ndarray, known) -> None:
    """Raise naming the first record whose ``field`` points to no known token."""
    ok = pd.Index(known).get_indexer(pd.Index(values)) >= 0 if len(values) else np.zeros(0, bool)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise PoolError(f"points to '{values[i]}', which does not exist", path=path,
                        token=str(tokens[i]), field=field)


def _fixed_list(table: pa.Table, name: str, width: int, path: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(lengths != width)
    if bad.size:
        i = int(bad[0])
        raise PoolError(f"has {lengths[i]} values, expected {width}", path=path,
                        token=table.column("token")[i].as_py(), field=name)
    return pc.list_flatten(col).to_numpy(zero_copy_only=False).reshape(-1, width).astype(np.float64)


def _unique(path: str, tokens, field: str = "token") -> None:
    """Raise naming the first token that appears more than once."""
    tok = pd.Series(np.asarray(tokens, dtype=object))
    dup = tok[tok.duplicated()]
    if len(dup):
        t = str(dup.iloc[0])
        raise PoolError(f"appears {int((tok == dup.iloc[0]).sum())} times (tokens must be unique)", path=path,
                        token=t, field=field)


#: the largest magnitude a field may hold (m, m/s, m/s², rad/s): far beyond any drive, and small
#: enough that the float32 BEV and kinematics arithmetic on it stays finite
MAX_EGO_TRANSLATION_M = 1e8       # ego_pose.translation, global frame (UTM and ECEF coordinates fit)
MAX_SENSOR_TRANSLATION_M = 100.0  # calibrated_sensor.translation, from the ego
MAX_CAN_VALUE = 1e3               # CAN pose vel, accel, rotation_rate


def _finite(path: str, tokens, values: np.ndarray, field: str, limit: float | None = None) -> None:
    """Raise naming the first record whose ``field`` holds NaN, an infinity, or (with ``limit``) a
    magnitude above ``limit``."""
    flat = values.reshape(len(values), -1)
    bad = ~np.isfinite(flat).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PoolError(f"holds a non-finite value {values[i].tolist()}", path=path, token=str(tokens[i]), field=field)
    if limit is not None and len(flat):
        bad = (np.abs(flat) > limit).any(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise PoolError(f"holds {values[i].tolist()}, beyond the {limit:g} this field may hold", path=path,
                            token=str(tokens[i]), field=field)


def _rotations(path: str, tokens, q: np.ndarray, field: str = "rotation") -> None:
    """Raise naming the first quaternion (w, x, y, z) that is not finite or not of unit norm (±1 %)."""
    _finite(path, tokens, q, field)
    n = np.linalg.norm(q, axis=1) if len(q) else np.zeros(0)
    bad = np.abs(n - 1.0) > ROTATION_NORM_TOL
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PoolError(f"is not a rotation: quaternion {q[i].tolist()} has norm {n[i]:.6g}, expected 1",
                        path=path, token=str(tokens[i]), field=field)


def _check_calibration(path: str, cal_by_token: dict) -> None:
    """Raise naming the first calibrated_sensor record whose translation is not 3 finite numbers (at
    most MAX_SENSOR_TRANSLATION_M) or whose rotation is not a unit quaternion."""
    for tok, c in cal_by_token.items():
        t, q = c["translation"], c["rotation"]
        if not isinstance(t, list) or not isinstance(q, list) or len(t) != 3 or len(q) != 4 or \
                not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in t + q):
            raise PoolError("translation must have 3 numbers and rotation 4", path=path, token=tok,
                            field="translation" if not isinstance(t, list) or len(t) != 3 else "rotation")
    if cal_by_token:
        toks = list(cal_by_token)
        _finite(path, toks, np.array([cal_by_token[t]["translation"] for t in toks], float), "translation",
                MAX_SENSOR_TRANSLATION_M)
        _rotations(path, toks, np.array([cal_by_token[t]["rotation"] for t in toks], float))


def load_nuscenes(dataroot: str, version: str, splits_file: str | None = None,
                  tau_c: float = rules.DEFAULT_TAU_C) -> Pool:
    """Load a nuScenes-format dataset at ``<dataroot>/<version>/`` as a :class:`Pool`."""
    if tau_c < 0:
        raise PoolError(f"tau_c must be >= 0, got {tau_c}", field="tau_c")
    dataroot = os.path.abspath(os.path.expanduser(str(dataroot)))
    root = os.path.join(dataroot, version)
    if not os.path.isdir(root):
        raise PoolError("dataset version folder not found (check --dataroot and --version)", path=root)
    _check_build_complete(dataroot)

    def path(t: str) -> str:
        return os.path.join(root, f"{t}.json")

    def table(t: str, cols: tuple[str, ...]) -> pd.DataFrame:
        recs = read_small(path(t), cols)
        df = pd.DataFrame(recs, columns=list(cols)) if recs else pd.DataFrame({c: pd.Series(dtype=object) for c in cols})
        _unique(path(t), df["token"].to_numpy(dtype=object))
        return df

    scenes = table("scene", ("token", "name", "description", "log_token", "first_sample_token", "last_sample_token"))
    logs = table("log", ("token", "location"))
    sensors = table("sensor", ("token", "channel"))
    cal = read_small(path("calibrated_sensor"), ("token", "sensor_token", "translation", "rotation"))
    _unique(path("calibrated_sensor"), [c["token"] for c in cal])
    samples = table("sample", ("token", "timestamp", "scene_token", "prev", "next"))
    if scenes.empty:
        raise PoolError("no scenes", path=path("scene"))
    if samples.empty:
        raise PoolError("no samples (the table is an empty array)", path=path("sample"))
    for tok in scenes["token"]:  # a scene token is a clip id, and clip ids name cache files
        if not isinstance(tok, str) or not is_plain_token(tok):
            raise PoolError(f"{str(tok)[:80]!r} is not a token (letters, digits, '-' and '_', at most 64)",
                            path=path("scene"), token=str(tok)[:80], field="token")

    _dangling(path("scene"), scenes["token"].to_numpy(), "log_token", scenes["log_token"].to_numpy(),
              logs["token"])
    cal_df = pd.DataFrame({"token": [c["token"] for c in cal], "sensor_token": [c["sensor_token"] for c in cal]})
    _dangling(path("calibrated_sensor"), cal_df["token"].to_numpy(), "sensor_token",
              cal_df["sensor_token"].to_numpy(), sensors["token"])
    lidar_sensors = sensors.loc[sensors["channel"] == LIDAR_CHANNEL, "token"]
    if lidar_sensors.empty:
        raise PoolError(f"no sensor with channel {LIDAR_CHANNEL}", path=path("sensor"), field="channel")
    lidar_cal = cal_df.loc[cal_df["sensor_token"].isin(lidar_sensors), "token"].to_numpy()
    lidar_tokens = set(lidar_cal)
    cal_by_token = {c["token"]: c for c in cal if c["token"] in lidar_tokens}
    _check_calibration(path("calibrated_sensor"), cal_by_token)

    # --- samples: scene membership and chain order -------------------------------------------
    _dangling(path("sample"), samples["token"].to_numpy(), "scene_token", samples["scene_token"].to_numpy(),
              scenes["token"])
    _dangling(path("scene"), scenes["token"].to_numpy(), "first_sample_token",
              scenes["first_sample_token"].to_numpy(), samples["token"])
    scenes = scenes.sort_values(["name", "token"], kind="stable").reset_index(drop=True)
    scene_order = pd.Series(np.arange(len(scenes)), index=scenes["token"])
    samples["scene_idx"] = scene_order.reindex(samples["scene_token"]).to_numpy()
    samples = samples.sort_values(["scene_idx", "timestamp", "token"], kind="stable").reset_index(drop=True)
    _check_chain(samples, scenes, path("sample"))

    # --- LIDAR_TOP key frames ----------------------------------------------------------------
    lidar_cal_arr = pa.array(list(lidar_cal), type=pa.string())
    sd = read_columns(path("sample_data"), _SAMPLE_DATA,
                      keep=lambda t: pc.and_(t.column("is_key_frame"),
                                             pc.is_in(t.column("calibrated_sensor_token"),
                                                      value_set=lidar_cal_arr)),
                      prefilter=Prefilter(flag=("is_key_frame", b"true"),
                                          tokens=("calibrated_sensor_token", lidar_cal)))
    sd_tok = sd.column("token").to_numpy(zero_copy_only=False)
    sd_sample = sd.column("sample_token").to_numpy(zero_copy_only=False)
    _unique(path("sample_data"), sd_tok)
    _dangling(path("sample_data"), sd_tok, "sample_token", sd_sample, samples["token"])
    counts = pd.Series(sd_sample).value_counts()
    dup = counts[counts > 1]
    if len(dup):
        raise PoolError(f"{dup.iloc[0]} LIDAR_TOP key-frame sample_data records point to this sample",
                        path=path("sample_data"), token=str(dup.index[0]), field="sample_token")
    pos = pd.Index(sd_sample).get_indexer(pd.Index(samples["token"]))
    if (pos < 0).any():
        i = int(np.flatnonzero(pos < 0)[0])
        raise PoolError("no LIDAR_TOP key-frame sample_data points to this sample",
                        path=path("sample_data"), token=str(samples["token"].iloc[i]), field="sample_token")
    ego_tok = sd.column("ego_pose_token").to_numpy(zero_copy_only=False)[pos]
    cal_tok = sd.column("calibrated_sensor_token").to_numpy(zero_copy_only=False)[pos]
    filenames = sd.column("filename").to_numpy(zero_copy_only=False)[pos]
    bad = unsafe_relpaths(filenames)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PoolError(f"'{filenames[i]}' is not a path inside the dataroot (absolute, '..', NUL or backslash)",
                        path=path("sample_data"), token=str(sd_tok[pos][i]), field="filename")

    need = pa.array(list(ego_tok), type=pa.string())
    ep = read_columns(path("ego_pose"), _EGO_POSE, keep=lambda t: pc.is_in(t.column("token"), value_set=need),
                      prefilter=Prefilter(tokens=("token", ego_tok)))
    ep_tok = ep.column("token").to_numpy(zero_copy_only=False)
    _unique(path("ego_pose"), ep_tok)
    _dangling(path("sample_data"), sd_tok[pos], "ego_pose_token", ego_tok, ep_tok)
    ep_pos = pd.Index(ep_tok).get_indexer(pd.Index(ego_tok))
    trans = _fixed_list(ep, "translation", 3, path("ego_pose"))[ep_pos]
    rot = _fixed_list(ep, "rotation", 4, path("ego_pose"))[ep_pos]
    _finite(path("ego_pose"), ego_tok, trans, "translation", MAX_EGO_TRANSLATION_M)
    _rotations(path("ego_pose"), ego_tok, rot)

    # --- per-frame kinematics ----------------------------------------------------------------
    scene_idx = samples["scene_idx"].to_numpy()
    n_frames = np.bincount(scene_idx, minlength=len(scenes))
    starts = np.concatenate([[0], np.cumsum(n_frames)[:-1]])
    clip_start = starts[scene_idx]
    clip_len = n_frames[scene_idx]
    frame_idx = np.arange(len(samples)) - clip_start
    xy = trans[:, :2]
    yaw = rules.yaw_from_quaternion(rot)
    ts_us = samples["timestamp"].to_numpy(np.int64)
    t_s = (ts_us - ts_us.min()) / 1e6
    fut_idx, fut_mask = rules.future_indices(clip_start, clip_len)
    ego_fut = rules.to_ego_frame(xy[fut_idx], xy, yaw)
    cmd = rules.command_from_future(ego_fut)

    speed = rules.finite_difference_speed(xy, t_s, clip_start, clip_len)
    accel = rules.finite_difference_rate(speed, t_s, clip_start, clip_len)
    yaw_rate = rules.finite_difference_rate(yaw, t_s, clip_start, clip_len, angular=True)
    has_can = np.zeros(len(scenes), dtype=bool)
    can_dir = os.path.join(dataroot, "can_bus")
    can_cache = can_cache_dir(dataroot)
    for si, name in enumerate(scenes["name"]):
        if not isinstance(name, str) or not safe_name(name):
            raise PoolError(f"scene name {str(name)[:80]!r} is not a plain name (it would name a CAN bus file "
                            f"outside can_bus/)", path=path("scene"), token=str(scenes["token"].iat[si]), field="name")
        f = os.path.join(can_dir, f"{name}_pose.json")
        if n_frames[si] and os.path.lexists(f):
            resolve_inside(dataroot, os.path.relpath(f, dataroot), token=str(scenes["token"].iat[si]),
                           field="CAN bus pose file")
            rows = slice(starts[si], starts[si] + n_frames[si])
            speed[rows], accel[rows], yaw_rate[rows] = _cached_can_pose_at(f, ts_us[rows], can_cache)
            has_can[si] = True

    cal_t = np.array([cal_by_token[c]["translation"] for c in cal_tok], dtype=np.float64).reshape(-1, 3)
    cal_q = np.array([cal_by_token[c]["rotation"] for c in cal_tok], dtype=np.float64).reshape(-1, 4)

    clip_ids = scenes["token"].to_numpy(dtype=object)
    frames = pd.DataFrame({
        "clip_id": clip_ids[scene_idx], "frame_idx": frame_idx.astype(np.int32),
        "sample_token": samples["token"].to_numpy(dtype=object), "timestamp_us": ts_us,
        "x": xy[:, 0], "y": xy[:, 1], "z": trans[:, 2], "yaw": yaw, "speed": speed, "accel": accel,
        "yaw_rate": yaw_rate, "command": np.asarray(rules.COMMANDS, dtype=object)[cmd],
        "lidar_path": filenames.astype(object),
    })

    # --- per-clip metadata -------------------------------------------------------------------
    counts = np.zeros((len(scenes), 3), dtype=np.int64)
    np.add.at(counts, (scene_idx, cmd), 1)
    with np.errstate(invalid="ignore"):
        avg_speed = np.bincount(scene_idx, weights=speed, minlength=len(scenes)) / np.maximum(n_frames, 1)
    weather, lighting = rules.weather_lighting(scenes["description"].astype(str))
    split, _origin = splits.resolve(scenes["name"].to_numpy(), dataroot, version, splits_file)
    location = logs.set_index("token")["location"].reindex(scenes["log_token"]).to_numpy(dtype=object)
    n_left, n_right = counts[:, rules.COMMAND_INDEX["left"]], counts[:, rules.COMMAND_INDEX["right"]]
    clips = pd.DataFrame({
        "scene_name": scenes["name"].to_numpy(dtype=object), "split": split, "weather": weather,
        "lighting": lighting, "subset": rules.subset_of(weather, lighting), "n_frames": n_frames,
        "avg_speed": avg_speed, "n_left": n_left, "n_right": n_right,
        "n_straight": counts[:, rules.COMMAND_INDEX["straight"]],
        "category": rules.category(n_left, n_right, tau_c), "location": location,
        "description": scenes["description"].to_numpy(dtype=object), "has_can": has_can,
    }, index=pd.Index(clip_ids, name="clip_id"))
    source = PoolSource(kind="nuscenes", dataroot=dataroot, version=version,
                        splits=os.path.abspath(splits_file) if splits_file else None)
    return Pool(clips=clips, frames=frames, ego_fut=ego_fut, ego_fut_mask=fut_mask, ego_rotation=rot,
                lidar2ego_translation=cal_t, lidar2ego_rotation=cal_q, source=source, tau_c=float(tau_c))


def _check_build_complete(dataroot: str) -> None:
    """A folder that ``pool build-sim`` started must hold its completion marker (a killed build does not)."""
    from curation.pool.default import COMPLETE_MARKER
    if os.path.exists(os.path.join(dataroot, BUILD_STARTED)) and not os.path.exists(os.path.join(dataroot, COMPLETE_MARKER)):
        raise PoolError(f"the simulated pool's build did not finish (no {COMPLETE_MARKER} marker); remove the folder "
                        f"and run `activead pool build-sim` again", path=dataroot)


def _check_chain(samples: pd.DataFrame, scenes: pd.DataFrame, path: str) -> None:
    """Each scene's samples, in time order, must link first -> next -> ... -> last."""
    tok = samples["token"].to_numpy(dtype=object)
    grp = samples["scene_idx"].to_numpy()
    first = np.r_[True, grp[1:] != grp[:-1]]
    last = np.r_[grp[1:] != grp[:-1], True]
    blank = np.array([""], dtype=object)
    exp_next = np.where(last, "", np.concatenate([tok[1:], blank])).astype(object)
    exp_prev = np.where(first, "", np.concatenate([blank, tok[:-1]])).astype(object)
    for field, got, exp in (("next", samples["next"].to_numpy(dtype=object), exp_next),
                            ("prev", samples["prev"].to_numpy(dtype=object), exp_prev)):
        bad = np.flatnonzero(got != exp)
        if bad.size:
            i = int(bad[0])
            scene = scenes["name"].iloc[grp[i]]
            raise PoolError(f"the sample chain of {scene} is broken: '{field}' is '{got[i]}', "
                            f"expected '{exp[i]}' (samples in timestamp order)", path=path,
                            token=str(tok[i]), field=field)
    heads = tok[first]
    tails = tok[last]
    present = np.unique(grp)
    for field, want, have in (("first_sample_token", scenes["first_sample_token"].to_numpy(dtype=object)[present], heads),
                              ("last_sample_token", scenes["last_sample_token"].to_numpy(dtype=object)[present], tails)):
        bad = np.flatnonzero(want != have)
        if bad.size:
            i = int(bad[0])
            raise PoolError(f"is '{want[i]}' but the scene's chain {'starts' if field[0] == 'f' else 'ends'} at "
                            f"'{have[i]}'", path=os.path.join(os.path.dirname(path), "scene.json"),
                            token=str(scenes["token"].iloc[present[i]]), field=field)


#: bump when _can_pose_at's result for the same bytes and times changes (every entry is then re-read)
CAN_CACHE_FORMAT = "activead.can-cache/v2"


def can_cache_dir(dataroot: str) -> str:
    """Where the CAN bus readings of a dataroot are cached: ``$ACTIVEAD_HOME/cache/can-<hash of its path>``."""
    return str(activead_home() / "cache" / f"can-{hashlib.sha256(os.path.abspath(dataroot).encode()).hexdigest()[:16]}")


def _read_can_file(path: str) -> bytes:
    """A CAN bus pose file's bytes (:func:`curation.io.open_regular`: a FIFO or device there is
    refused, never waited on); a PoolError naming the file otherwise."""
    with open_regular(path, "JSON CAN bus pose file", lambda msg: PoolError(msg, path=path)) as f:
        try:
            return f.read()
        except OSError as e:
            raise PoolError(f"cannot read ({e.strerror})", path=path) from None


def _cached_can_pose_at(path: str, ts_us: np.ndarray, cache: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_can_pose_at`, parsed once per file content: the result (3, N) float64 is kept in
    ``cache`` under a name that digests the cache format, :data:`MAX_CAN_VALUE`, the file's bytes
    (BLAKE2b; read once, so the digest and the parse see the same bytes) and the key frames' times
    ``ts_us`` (N,) µs: an edited file, or other key frames, are parsed again, whatever its mtime. An
    entry is read through :func:`curation.io.read_npy` (header first, exact size, no pickle) and must
    be finite and within MAX_CAN_VALUE; anything else is parsed again and rewritten, and a cache that
    cannot be written is skipped. (Parsing the default pool's 1,000 pose files, 191 MB of JSON, was
    most of its load time.)"""
    data = _read_can_file(path)
    h = hashlib.blake2b(f"{CAN_CACHE_FORMAT}\0{MAX_CAN_VALUE!r}\0".encode(), digest_size=20)
    h.update(hashlib.blake2b(data, digest_size=32).digest())
    h.update(np.ascontiguousarray(ts_us, dtype=np.int64).tobytes())
    entry = os.path.join(cache, f"{os.path.basename(path).removesuffix('.json')}-{h.hexdigest()}.npy")
    n = len(ts_us)
    try:
        a = read_npy(entry, ActiveADError, "CAN cache entry", dtype=np.float64, shape=(3, n))
        if np.isfinite(a).all() and (np.abs(a) <= MAX_CAN_VALUE).all():
            return a[0].copy(), a[1].copy(), a[2].copy()
    except ActiveADError:  # missing, damaged or not ours: parsed again below
        pass
    out = _can_pose_at(path, ts_us, data)
    try:
        os.makedirs(cache, exist_ok=True)
        buf = io.BytesIO()
        np.save(buf, np.stack(out).astype(np.float64), allow_pickle=False)
        atomic_write_bytes(entry, buf.getvalue())
    except (OSError, ActiveADError):  # no cache: the next load parses the file again
        pass
    return out


def _can_pose_at(path: str, ts_us: np.ndarray, data: bytes | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CAN ``pose`` at the nearest utime: (speed vel[0] m/s, accel[0] m/s², rotation_rate[2] rad/s).
    ``data``: the file's bytes, where they have been read already."""
    msgs = load_json(path, "CAN bus pose file", data)
    if not isinstance(msgs, list) or not msgs:
        raise PoolError("expected a non-empty JSON array of pose messages", path=path)
    try:
        utime = np.array([m["utime"] for m in msgs], dtype=np.int64)
        vel = np.array([m["vel"] for m in msgs], dtype=np.float64)
        acc = np.array([m["accel"] for m in msgs], dtype=np.float64)
        rr = np.array([m["rotation_rate"] for m in msgs], dtype=np.float64)
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        for i, m in enumerate(msgs):
            for k in ("utime", "vel", "accel", "rotation_rate"):
                if not isinstance(m, dict) or k not in m:
                    raise PoolError("message lacks a required field", path=path, token=f"message #{i}",
                                    field=k) from None
        raise PoolError(f"pose messages are malformed: {e}", path=path) from None
    if vel.ndim != 2 or vel.shape[1] != 3 or acc.shape != vel.shape or rr.shape != vel.shape:
        raise PoolError("vel, accel and rotation_rate must have 3 values each", path=path, field="vel")
    for field, v in (("vel", vel), ("accel", acc), ("rotation_rate", rr)):
        if not (np.isfinite(v).all() and (np.abs(v) <= MAX_CAN_VALUE).all()):
            _finite(path, [f"message #{i}" for i in range(len(v))], v, field, MAX_CAN_VALUE)
    order = np.argsort(utime, kind="stable")
    utime, vel, acc, rr = utime[order], vel[order], acc[order], rr[order]
    j = np.clip(np.searchsorted(utime, ts_us), 1, len(utime) - 1) if len(utime) > 1 else np.zeros(len(ts_us), int)
    if len(utime) > 1:
        j = np.where(np.abs(utime[j - 1] - ts_us) <= np.abs(utime[j] - ts_us), j - 1, j)
    return vel[j, 0], acc[j, 0], rr[j, 2]


@dataclass(frozen=True)
class LidarSweeps:
    """The LIDAR_TOP sweeps between key frames (nuScenes ``sweeps/``: non-key-frame sample_data).

    token (N,) the sample_data token; sample_token (N,) the key frame each is tied to (its nearest
    in nuScenes); timestamp_us (N,) int64; lidar_path (N,)
    relative to the dataroot; pose (N, 3) the sweep's own ego pose x, y (global m), yaw (rad);
    lidar2ego_translation (N, 3) m and lidar2ego_rotation (N, 4, wxyz): its calibration.
    """

    token: np.ndarray
    sample_token: np.ndarray
    timestamp_us: np.ndarray
    lidar_path: np.ndarray
    pose: np.ndarray
    lidar2ego_translation: np.ndarray
    lidar2ego_rotation: np.ndarray

    def __post_init__(self):
        n = len(self.token)
        for name, shape in (("sample_token", (n,)), ("timestamp_us", (n,)), ("lidar_path", (n,)), ("pose", (n, 3)),
                            ("lidar2ego_translation", (n, 3)), ("lidar2ego_rotation", (n, 4))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"LidarSweeps.{name} must be {shape}, got {getattr(self, name).shape}")

    @cached_property
    def _by_sample(self) -> dict:
        return pd.Series(np.arange(len(self.token))).groupby(self.sample_token).indices if len(self.token) else {}

    def rows_of(self, sample_tokens) -> np.ndarray:
        """(M,) int: the sweeps tied to any of ``sample_tokens``, in table order."""
        parts = [self._by_sample[t] for t in sample_tokens if t in self._by_sample]
        return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)


_SWEEPS_CACHE: dict[tuple, LidarSweeps] = {}


def load_lidar_sweeps(dataroot: str, version: str) -> LidarSweeps:
    """Every LIDAR_TOP non-key-frame sample_data of ``<dataroot>/<version>/`` with its ego pose and
    calibration (none is an empty set). Read once per process while the tables are unchanged; a
    malformed record is a PoolError naming the file, token and field."""
    root = os.path.join(os.path.abspath(os.path.expanduser(str(dataroot))), version)

    def path(t: str) -> str:
        return os.path.join(root, f"{t}.json")

    def stamp(t: str):
        try:
            st = os.stat(path(t))
        except OSError:
            raise PoolError("table not found", path=path(t)) from None
        return st.st_size, st.st_mtime_ns

    key = (root, stamp("sample_data"), stamp("ego_pose"), stamp("calibrated_sensor"), stamp("sensor"))
    if key not in _SWEEPS_CACHE:
        out = _read_lidar_sweeps(path)
        _SWEEPS_CACHE.clear()  # one dataset at a time: a benchmark reads one pool
        _SWEEPS_CACHE[key] = out
    return _SWEEPS_CACHE[key]


def _read_lidar_sweeps(path) -> LidarSweeps:
    """:func:`load_lidar_sweeps` without the cache; ``path(table)`` names a table's file."""
    sensors = read_small(path("sensor"), ("token", "channel"))
    lidar_sensors = {s["token"] for s in sensors if s["channel"] == LIDAR_CHANNEL}
    cal = {c["token"]: c for c in read_small(path("calibrated_sensor"), ("token", "sensor_token", "translation",
                                                                            "rotation"))
           if c["sensor_token"] in lidar_sensors}
    _check_calibration(path("calibrated_sensor"), cal)
    cal_arr = pa.array(list(cal), type=pa.string())
    sd = read_columns(path("sample_data"), _SAMPLE_DATA,
                      keep=lambda t: pc.and_(pc.invert(t.column("is_key_frame")),
                                             pc.is_in(t.column("calibrated_sensor_token"), value_set=cal_arr)),
                      prefilter=Prefilter(flag=("is_key_frame", b"false"), tokens=("calibrated_sensor_token", list(cal))))
    tok = sd.column("token").to_numpy(zero_copy_only=False)
    _unique(path("sample_data"), tok)
    files = sd.column("filename").to_numpy(zero_copy_only=False)
    bad = unsafe_relpaths(files)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PoolError(f"'{files[i]}' is not a path inside the dataroot (absolute, '..', NUL or backslash)",
                        path=path("sample_data"), token=str(tok[i]), field="filename")
    if not len(tok):
        return LidarSweeps(np.zeros(0, object), np.zeros(0, object), np.zeros(0, np.int64), np.zeros(0, object),
                           np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
    ego_tok = sd.column("ego_pose_token").to_numpy(zero_copy_only=False)
    ep = read_columns(path("ego_pose"), _EGO_POSE,
                      keep=lambda t: pc.is_in(t.column("token"), value_set=pa.array(list(ego_tok), type=pa.string())),
                      prefilter=Prefilter(tokens=("token", ego_tok)))
    ep_tok = ep.column("token").to_numpy(zero_copy_only=False)
    _unique(path("ego_pose"), ep_tok)
    _dangling(path("sample_data"), tok, "ego_pose_token", ego_tok, ep_tok)
    ep_pos = pd.Index(ep_tok).get_indexer(pd.Index(ego_tok))
    trans = _fixed_list(ep, "translation", 3, path("ego_pose"))[ep_pos]
    rot = _fixed_list(ep, "rotation", 4, path("ego_pose"))[ep_pos]
    _finite(path("ego_pose"), ego_tok, trans, "translation", MAX_EGO_TRANSLATION_M)
    _rotations(path("ego_pose"), ego_tok, rot)
    cal_tok = sd.column("calibrated_sensor_token").to_numpy(zero_copy_only=False)
    cal_t = np.array([cal[c]["translation"] for c in cal_tok], dtype=np.float64).reshape(-1, 3)
    cal_q = np.array([cal[c]["rotation"] for c in cal_tok], dtype=np.float64).reshape(-1, 4)
    return LidarSweeps(token=tok.astype(object),
                       sample_token=sd.column("sample_token").to_numpy(zero_copy_only=False).astype(object),
                       timestamp_us=sd.column("timestamp").to_numpy(zero_copy_only=False).astype(np.int64),
                       lidar_path=files.astype(object),
                       pose=np.column_stack([trans[:, :2], rules.yaw_from_quaternion(rot)]).reshape(-1, 3),
                       lidar2ego_translation=cal_t, lidar2ego_rotation=cal_q)
