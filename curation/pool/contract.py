"""The Pool contract (DESIGN.md §2): cheap per-clip and per-key-frame metadata, never labels."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import pandas as pd

from curation.errors import PoolError
from curation.pool import rules

CLIP_COLUMNS = ("scene_name", "split", "weather", "lighting", "subset", "n_frames", "avg_speed",
                "n_left", "n_right", "n_straight", "category", "location", "description")
FRAME_COLUMNS = ("clip_id", "frame_idx", "sample_token", "timestamp_us", "x", "y", "z", "yaw",
                 "speed", "accel", "yaw_rate", "command", "lidar_path")


@dataclass(frozen=True)
class PoolSource:
    """Where a pool came from, enough to load it again.

    kind: "nuscenes" (any dataset in the nuScenes schema, the simulated pool included).
    dataroot: the dataset root; version: the table folder (v1.0-mini, ...); splits: a user's
    ``{split: [scene names]}`` JSON, if one was given; split: the split the pool was narrowed to.
    """

    kind: str
    dataroot: str
    version: str
    splits: str | None = None
    split: str | None = None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "dataroot": self.dataroot, "version": self.version,
                "splits": self.splits, "split": self.split}

    @classmethod
    def from_dict(cls, d: dict) -> PoolSource:
        return cls(kind=d["kind"], dataroot=d["dataroot"], version=d["version"],
                   splits=d.get("splits"), split=d.get("split"))


@dataclass(frozen=True)
class Pool:
    """Clips and their key frames.

    clips: one row per clip, index ``clip_id`` (the scene token), columns :data:`CLIP_COLUMNS`.
    frames: one row per key frame, columns :data:`FRAME_COLUMNS`; rows of a clip are contiguous,
        in the clips' order, ordered by ``frame_idx``. x, y, z metres and yaw rad are the global
        pose of the LIDAR_TOP key frame's ego pose; speed m/s, accel m/s², yaw_rate rad/s; command
        in {right, left, straight}; lidar_path relative to the dataroot ("" if none).
    ego_fut: (F, 6, 2) float64, the recorded future at +0.5 .. +3 s in the current ego frame
        (x forward, y left), padded with the last pose past the clip end.
    ego_fut_mask: (F, 6) bool, True where that future key frame exists.
    ego_rotation: (F, 4) global ego rotation, wxyz. lidar2ego_translation (F, 3) and
        lidar2ego_rotation (F, 4, wxyz): the LIDAR_TOP calibration of each key frame.
    """

    clips: pd.DataFrame
    frames: pd.DataFrame
    ego_fut: np.ndarray
    ego_fut_mask: np.ndarray
    ego_rotation: np.ndarray
    lidar2ego_translation: np.ndarray
    lidar2ego_rotation: np.ndarray
    source: PoolSource
    tau_c: float = rules.DEFAULT_TAU_C
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        f = len(self.frames)
        for name, shape in (("ego_fut", (f, 6, 2)), ("ego_fut_mask", (f, 6)), ("ego_rotation", (f, 4)),
                            ("lidar2ego_translation", (f, 3)), ("lidar2ego_rotation", (f, 4))):
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"Pool.{name} has shape {arr.shape}, expected {shape}")
        missing = [c for c in CLIP_COLUMNS if c not in self.clips.columns]
        if missing:
            raise ValueError(f"Pool.clips lacks columns {missing}")
        missing = [c for c in FRAME_COLUMNS if c not in self.frames.columns]
        if missing:
            raise ValueError(f"Pool.frames lacks columns {missing}")
        if self.clips.index.name != "clip_id":
            raise ValueError("Pool.clips must be indexed by clip_id")
        if int(self.clips["n_frames"].sum()) != f:
            raise ValueError("Pool.clips.n_frames does not add up to the number of frames")

    # ----------------------------------------------------------------- identity
    @cached_property
    def fingerprint(self) -> str:
        """sha256 over the clip ids and their τc-independent metadata, in clip-id order."""
        cols = ["scene_name", "split", "n_frames", "n_left", "n_right", "n_straight",
                "weather", "lighting"]
        c = self.clips.sort_index()
        rows = [[cid, *[None if pd.isna(v) else (v.item() if hasattr(v, "item") else v)
                        for v in rec], round(float(spd), 6)]
                for cid, rec, spd in zip(c.index, c[cols].itertuples(index=False, name=None),
                                         c["avg_speed"])]
        blob = json.dumps(rows, separators=(",", ":"), ensure_ascii=True).encode()
        return hashlib.sha256(blob).hexdigest()

    @property
    def clip_ids(self) -> list[str]:
        return list(self.clips.index)

    def __len__(self) -> int:
        return len(self.clips)

    # ----------------------------------------------------------------- views
    @cached_property
    def clip_slices(self) -> dict[str, slice]:
        """Row slice of ``frames`` for each clip id."""
        starts = np.concatenate([[0], np.cumsum(self.clips["n_frames"].to_numpy())[:-1]])
        return {cid: slice(int(s), int(s + n)) for cid, s, n in
                zip(self.clips.index, starts, self.clips["n_frames"].to_numpy())}

    def frame_rows(self, clip_ids) -> np.ndarray:
        """Row indices into ``frames`` of the given clips' key frames, in the order given."""
        sl = self.clip_slices
        try:
            parts = [np.arange(sl[c].start, sl[c].stop) for c in clip_ids]
        except KeyError as e:
            raise PoolError(f"clip {e.args[0]} is not in this pool") from None
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    @cached_property
    def _token_row(self) -> pd.Series:
        return pd.Series(np.arange(len(self.frames)), index=pd.Index(self.frames["sample_token"]))

    def rows_for_tokens(self, tokens) -> np.ndarray:
        """Row indices into ``frames`` for sample tokens; -1 where a token is not in the pool."""
        idx = self._token_row.index.get_indexer(pd.Index(np.asarray(tokens, dtype=object)))
        out = np.full(len(idx), -1, dtype=np.int64)
        ok = idx >= 0
        out[ok] = self._token_row.to_numpy()[idx[ok]]
        return out

    def clips_covered(self, tokens, clip_ids) -> np.ndarray:
        """(n,) int64: for each of ``clip_ids``, how many of its key frames are among ``tokens``
        (tokens of other pools are ignored; a clip is covered when the count is its ``n_frames``)."""
        have = np.zeros(len(self.frames) + 1, dtype=np.int64)
        rows = self.rows_for_tokens(tokens)
        have[rows[rows >= 0] + 1] = 1
        csum = np.cumsum(have)
        sl = [self.clip_slices[c] for c in clip_ids]
        return np.array([csum[s.stop] - csum[s.start] for s in sl], dtype=np.int64)

    def with_tau_c(self, tau_c: float) -> Pool:
        """The same pool with categories recomputed for threshold ``tau_c``."""
        if tau_c < 0:
            raise ValueError(f"tau_c must be >= 0, got {tau_c}")
        clips = self.clips.copy()
        clips["category"] = rules.category(clips["n_left"].to_numpy(), clips["n_right"].to_numpy(), tau_c)
        return replace(self, clips=clips, tau_c=float(tau_c), _cache={})

    def subset(self, clip_ids) -> Pool:
        """A pool of only these clips (order of the original pool kept)."""
        wanted = pd.Index(clip_ids)
        unknown = wanted.difference(self.clips.index)
        if len(unknown):
            raise PoolError(f"{len(unknown)} clip(s) not in this pool, first {unknown[0]}")
        keep = self.clips.index.isin(wanted)
        clips = self.clips[keep]
        rows = self.frame_rows(clips.index)
        return self._take(clips, rows, self.source)

    def split(self, name: str | None) -> Pool:
        """The clips of one split ("train", "val", ...); None returns the pool itself."""
        if name is None:
            return self
        keep = self.clips["split"].to_numpy() == name
        if not keep.any():
            have = sorted({s for s in self.clips["split"] if isinstance(s, str)})
            raise PoolError(f"no clip has split '{name}' (splits present: {have or 'none'})",
                            path=self.source.dataroot, field="split")
        clips = self.clips[keep]
        return self._take(clips, self.frame_rows(clips.index), replace(self.source, split=name))

    def _take(self, clips: pd.DataFrame, rows: np.ndarray, source: PoolSource) -> Pool:
        frames = self.frames.iloc[rows].reset_index(drop=True)
        return Pool(clips=clips, frames=frames, ego_fut=self.ego_fut[rows],
                    ego_fut_mask=self.ego_fut_mask[rows], ego_rotation=self.ego_rotation[rows],
                    lidar2ego_translation=self.lidar2ego_translation[rows],
                    lidar2ego_rotation=self.lidar2ego_rotation[rows], source=source, tau_c=self.tau_c)

    @property
    def command_index(self) -> np.ndarray:
        """(F,) int8 command per frame: 0 right, 1 left, 2 straight."""
        return self.frames["command"].map(rules.COMMAND_INDEX).to_numpy(np.int8)

    def info_table(self) -> pd.DataFrame:
        """Subset × category counts with speed quartiles (m/s), plus totals per subset."""
        c = self.clips
        g = c.groupby(["subset", "category"], observed=True)["avg_speed"]
        t = pd.DataFrame({"clips": g.size(), "speed_q25": g.quantile(0.25), "speed_q50": g.median(),
                          "speed_q75": g.quantile(0.75)})
        order = {s: i for i, s in enumerate(rules.SUBSETS)}
        corder = {s: i for i, s in enumerate(rules.CATEGORIES)}
        t = t.reset_index()
        t = t.sort_values(["subset", "category"], key=lambda s: s.map({**order, **corder}))
        return t.reset_index(drop=True)
