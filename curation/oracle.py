"""The Oracle (DESIGN.md §2): the only path from a Pool to labels.

Labels are read from the pool's dataroot (``sample_annotation`` streamed with only the rows of the
asked clips, ``instance`` and ``category``). ``reveal`` records what was paid for; ``labels`` hands
out only revealed clips and clips of the free (held-out) splits.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from curation.errors import LabelAccessError, PoolError
from curation.pool import Pool
from curation.pool.jsontable import read_columns, read_small
from curation.pool.rules import FUTURE_STEPS, to_ego_frame, wrap_pi, yaw_from_quaternion

LABEL_CLASSES = ("vehicle", "pedestrian", "cyclist")
_CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")

_ANN = pa.schema([("token", pa.string()), ("sample_token", pa.string()), ("instance_token", pa.string()),
                  ("translation", pa.list_(pa.float64())), ("size", pa.list_(pa.float64())),
                  ("rotation", pa.list_(pa.float64())), ("num_lidar_pts", pa.int64()), ("next", pa.string())])
_INST = pa.schema([("token", pa.string()), ("category_token", pa.string())])


def class_of(category: np.ndarray) -> np.ndarray:
    """nuScenes category names (A,) -> int8 class: 0 vehicle, 1 pedestrian, 2 cyclist, -1 other."""
    cat = np.asarray(category, dtype=str)
    out = np.full(cat.shape, -1, dtype=np.int8)
    out[np.char.startswith(cat, "vehicle.")] = 0
    out[np.char.startswith(cat, "human.pedestrian")] = 1
    out[np.isin(cat, _CYCLES)] = 2
    return out


@dataclass(frozen=True)
class Labels:
    """Boxes and agent futures per key frame, agents CSR like PlannerOutputs.

    sample_token (F,) str; offsets (F+1,) int64; cls (A,) int8 (0 vehicle, 1 pedestrian, 2 cyclist);
    category (A,) str (nuScenes name); instance (A,) str; xy (A, 2) m and yaw (A,) rad in the
    current ego frame (x forward, y left); size (A, 2) [length, width] m; fut (A, 6, 2) future
    centres at +0.5 .. +3 s in the current ego frame; fut_mask (A, 6) bool; fut_yaw (A, 6) rad in
    the current ego frame; num_lidar_pts (A,) int32.

    The raw boxes, for VAD's own data path (``metric="vad"``): translation (A, 3) global centre m;
    rotation (A, 4) global wxyz; wlh (A, 3) m; chain_translation (A, 6, 3) and chain_rotation
    (A, 6, 4): the next 6 annotations of the same instance along the ``next`` links (whatever key
    frame they are on, as VAD's converter follows them), chain_mask (A, 6) where a link exists.
    None when the labels were built by hand.
    """

    sample_token: np.ndarray
    offsets: np.ndarray
    cls: np.ndarray
    category: np.ndarray
    instance: np.ndarray
    xy: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    fut: np.ndarray
    fut_mask: np.ndarray
    fut_yaw: np.ndarray
    num_lidar_pts: np.ndarray
    translation: np.ndarray | None = None
    rotation: np.ndarray | None = None
    wlh: np.ndarray | None = None
    chain_translation: np.ndarray | None = None
    chain_rotation: np.ndarray | None = None
    chain_mask: np.ndarray | None = None

    def __post_init__(self):
        conv = {"sample_token": str, "offsets": np.int64, "cls": np.int8, "category": str, "instance": str,
                "xy": np.float64, "size": np.float64, "yaw": np.float64, "fut": np.float64,
                "fut_mask": bool, "fut_yaw": np.float64, "num_lidar_pts": np.int32}
        for k, t in conv.items():
            object.__setattr__(self, k, np.asarray(getattr(self, k)).astype(t))
        F = self.sample_token.shape[0]
        if self.offsets.shape != (F + 1,) or (F + 1 and self.offsets[0] != 0) or (np.diff(self.offsets) < 0).any():
            raise ValueError(f"Labels.offsets must be monotonic (F+1,)=({F + 1},) from 0, got {self.offsets.shape}")
        A = int(self.offsets[-1])
        shapes = {"cls": (A,), "category": (A,), "instance": (A,), "xy": (A, 2), "size": (A, 2), "yaw": (A,),
                  "fut": (A, FUTURE_STEPS, 2), "fut_mask": (A, FUTURE_STEPS), "fut_yaw": (A, FUTURE_STEPS),
                  "num_lidar_pts": (A,)}
        for k, s in shapes.items():
            if getattr(self, k).shape != s:
                raise ValueError(f"Labels.{k} has shape {getattr(self, k).shape}, expected {s}")
        raw = {"translation": ((A, 3), np.float64), "rotation": ((A, 4), np.float64), "wlh": ((A, 3), np.float64),
               "chain_translation": ((A, FUTURE_STEPS, 3), np.float64),
               "chain_rotation": ((A, FUTURE_STEPS, 4), np.float64), "chain_mask": ((A, FUTURE_STEPS), bool)}
        given = [k for k in raw if getattr(self, k) is not None]
        if given and len(given) != len(raw):
            raise ValueError(f"Labels: give all or none of {sorted(raw)}, got {given}")
        for k in given:
            shape, t = raw[k]
            object.__setattr__(self, k, np.asarray(getattr(self, k)).astype(t))
            if getattr(self, k).shape != shape:
                raise ValueError(f"Labels.{k} has shape {getattr(self, k).shape}, expected {shape}")

    @property
    def has_raw_boxes(self) -> bool:
        """Whether the raw global boxes and their ``next`` chains are present (``metric="vad"``)."""
        return self.translation is not None

    @property
    def n_frames(self) -> int:
        return int(self.sample_token.shape[0])

    def frame_of_agent(self) -> np.ndarray:
        return np.repeat(np.arange(self.n_frames, dtype=np.int64), np.diff(self.offsets))

    def take(self, rows) -> Labels:
        """The labels of these frame rows, in this order."""
        rows = np.asarray(rows, dtype=np.int64)
        starts, counts = self.offsets[rows], np.diff(self.offsets)[rows]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        idx = np.repeat(starts - offsets[:-1], counts) + np.arange(offsets[-1])
        kw = {k: getattr(self, k)[idx] for k in ("cls", "category", "instance", "xy", "size", "yaw", "fut",
                                                 "fut_mask", "fut_yaw", "num_lidar_pts")}
        if self.has_raw_boxes:
            kw.update({k: getattr(self, k)[idx] for k in ("translation", "rotation", "wlh", "chain_translation",
                                                          "chain_rotation", "chain_mask")})
        return Labels(sample_token=self.sample_token[rows], offsets=offsets, **kw)

    def rows_for_tokens(self, tokens) -> np.ndarray:
        """Frame rows of these sample tokens; -1 where absent."""
        return pd.Index(self.sample_token).get_indexer(pd.Index(np.asarray(tokens, dtype=str)))


class Oracle:
    """Hands out labels of a pool's clips and records what was paid for.

    ``free_splits``: splits whose labels are free (held-out evaluation). ``revealed``: the clip ids
    paid for; ``cost``: their number (clips); :meth:`box_counts`: the boxes they held (the realised
    cost of a budget in boxes, docs/DESIGN.md §11).
    """

    def __init__(self, pool: Pool, free_splits=("val", "test")):
        self.pool = pool
        self.free_splits = frozenset(free_splits)
        self.revealed: set[str] = set()
        self._categories: dict[str, str] | None = None
        self._boxes: dict[str, int] = {}  # boxes on each loaded clip's key frames

    @property
    def cost(self) -> int:
        return len(self.revealed)

    def is_free(self, clip_id: str) -> bool:
        return self.pool.clips.at[clip_id, "split"] in self.free_splits

    def _check_known(self, clip_ids) -> list[str]:
        ids = [str(c) for c in clip_ids]
        unknown = [c for c in ids if c not in self.pool.clip_slices]
        if unknown:
            raise PoolError(f"clip {unknown[0]} is not in this pool ({len(unknown)} unknown)")
        return ids

    def reveal(self, clip_ids) -> Labels:
        """Pay for these clips and return their labels."""
        ids = self._check_known(clip_ids)
        self.revealed.update(c for c in ids if not self.is_free(c))
        return self._load(ids)

    def labels(self, clip_ids) -> Labels:
        """Labels of revealed or free clips; raises LabelAccessError for any other clip."""
        return self._load(self._check_paid(clip_ids))

    def box_counts(self, clip_ids) -> pd.Series:
        """The labeled boxes on each clip's key frames (int64, index clip_id, in the order given):
        what labeling them cost in boxes. Revealed or free clips only, as :meth:`labels`."""
        ids = self._check_paid(clip_ids)
        missing = [c for c in dict.fromkeys(ids) if c not in self._boxes]
        if missing:
            self._load(missing)
        return pd.Series([self._boxes[c] for c in ids], index=pd.Index(ids, name="clip_id"), dtype=np.int64)

    def _check_paid(self, clip_ids) -> list[str]:
        ids = self._check_known(clip_ids)
        for c in ids:
            if c not in self.revealed and not self.is_free(c):
                split = self.pool.clips.at[c, "split"]
                raise LabelAccessError(f"clip {c} ({self.pool.clips.at[c, 'scene_name']}, split {split}) "
                                       f"has not been revealed; call Oracle.reveal first")
        return ids

    # ------------------------------------------------------------------ reading
    def _table(self, name: str) -> str:
        return os.path.join(self.pool.source.dataroot, self.pool.source.version, f"{name}.json")

    def _load(self, clip_ids: list[str]) -> Labels:
        pool = self.pool
        rows = pool.frame_rows(clip_ids)
        fr = pool.frames
        tokens = fr["sample_token"].to_numpy(dtype=str)[rows]
        need = pa.array(list(tokens), type=pa.string())
        path = self._table("sample_annotation")
        ann = read_columns(path, _ANN, keep=lambda t: pc.is_in(t.column("sample_token"), value_set=need))
        a_tok = ann.column("token").to_numpy(zero_copy_only=False).astype(str)
        a_sample = ann.column("sample_token").to_numpy(zero_copy_only=False).astype(str)
        a_inst = ann.column("instance_token").to_numpy(zero_copy_only=False).astype(str)
        trans = _fixed(ann, "translation", 3, path, a_tok)
        size = _fixed(ann, "size", 3, path, a_tok)
        rot = _fixed(ann, "rotation", 4, path, a_tok)
        nlp = ann.column("num_lidar_pts").to_numpy(zero_copy_only=False)
        a_next = ann.column("next").to_numpy(zero_copy_only=False).astype(str)
        cat = self._instance_categories(a_inst)
        cls = class_of(cat)
        keep = cls >= 0
        a_tok, a_sample, a_inst, trans, size, rot, nlp, cat, cls, a_next = (
            x[keep] for x in (a_tok, a_sample, a_inst, trans, size, rot, nlp, cat, cls, a_next))

        # position of each annotation's frame among the asked rows, and its pool row
        pos = pd.Index(tokens).get_indexer(pd.Index(a_sample))
        prow = rows[pos]
        order = np.lexsort((a_tok, pos))
        a_tok, a_sample, a_inst, trans, size, rot, nlp, cat, cls, pos, prow, a_next = (
            x[order] for x in (a_tok, a_sample, a_inst, trans, size, rot, nlp, cat, cls, pos, prow, a_next))
        if len(a_tok) and pd.Index(a_tok).has_duplicates:
            dup = pd.Index(a_tok)[pd.Index(a_tok).duplicated()][0]
            raise PoolError("annotation token appears more than once", path=path, token=str(dup), field="token")
        chain = _next_chain(a_tok, a_next)
        gyaw = yaw_from_quaternion(rot)
        ex, ey, eyaw = (fr[c].to_numpy(np.float64)[prow] for c in ("x", "y", "yaw"))
        ego_xy = np.stack([ex, ey], -1)

        # futures: the same instance at the next key frames of the clip (pool rows prow + k)
        inst_codes, inst_idx = np.unique(a_inst, return_inverse=True)
        nrow = len(fr)
        key = inst_idx.astype(np.int64) * (nrow + FUTURE_STEPS + 1) + prow
        srt = np.argsort(key, kind="stable")
        skey = key[srt]
        want = key[:, None] + np.arange(1, FUTURE_STEPS + 1)[None, :]
        j = np.clip(np.searchsorted(skey, want), 0, max(len(skey) - 1, 0))
        found = (skey[j] == want) if len(skey) else np.zeros(want.shape, bool)
        found &= pool.ego_fut_mask[prow]
        src = srt[j] if len(skey) else np.zeros(want.shape, np.int64)
        fut_g = trans[src, :2]                                    # (A, 6, 2) global
        fut = to_ego_frame(fut_g, ego_xy, eyaw)
        fut_yaw = wrap_pi(gyaw[src] - eyaw[:, None])
        fut = np.where(found[..., None], fut, 0.0)
        fut_yaw = np.where(found, fut_yaw, 0.0)
        xy = to_ego_frame(trans[:, None, :2], ego_xy, eyaw)[:, 0]
        counts = np.bincount(pos, minlength=len(rows))
        per_clip = np.add.reduceat(counts, np.r_[0, np.cumsum([pool.clips.at[c, "n_frames"] for c in clip_ids])[:-1]]) \
            if len(clip_ids) else []
        self._boxes.update(zip(clip_ids, (int(x) for x in per_clip), strict=True))
        return Labels(sample_token=tokens, offsets=np.concatenate([[0], np.cumsum(counts)]), cls=cls,
                      category=cat, instance=a_inst, xy=xy, size=size[:, [1, 0]], yaw=wrap_pi(gyaw - eyaw),
                      fut=fut, fut_mask=found, fut_yaw=fut_yaw, num_lidar_pts=nlp, translation=trans, rotation=rot,
                      wlh=size, chain_translation=trans[np.maximum(chain, 0)],
                      chain_rotation=rot[np.maximum(chain, 0)], chain_mask=chain >= 0)

    def _instance_categories(self, inst_tokens: np.ndarray) -> np.ndarray:
        if self._categories is None:
            self._categories = {c["token"]: c["name"] for c in read_small(self._table("category"), ("token", "name"))}
        need = pa.array(list(np.unique(inst_tokens)), type=pa.string())
        path = self._table("instance")
        inst = read_columns(path, _INST, keep=lambda t: pc.is_in(t.column("token"), value_set=need))
        itok = inst.column("token").to_numpy(zero_copy_only=False).astype(str)
        ctok = inst.column("category_token").to_numpy(zero_copy_only=False).astype(str)
        idx = pd.Index(itok).get_indexer(pd.Index(inst_tokens))
        if (idx < 0).any():
            i = int(np.flatnonzero(idx < 0)[0])
            raise PoolError(f"points to '{inst_tokens[i]}', which does not exist",
                            path=self._table("sample_annotation"), field="instance_token")
        names = [self._categories.get(c) for c in ctok]
        if any(n is None for n in names):
            i = next(k for k, n in enumerate(names) if n is None)
            raise PoolError(f"points to '{ctok[i]}', which does not exist", path=path, token=itok[i],
                            field="category_token")
        return np.asarray(names, dtype=str)[idx] if len(idx) else np.zeros(0, dtype=str)


def _next_chain(tokens: np.ndarray, nxt: np.ndarray, steps: int = FUTURE_STEPS) -> np.ndarray:
    """(A, steps) rows of the next ``steps`` annotations along the ``next`` links, -1 past the
    chain's end (a link to an annotation that was not loaded also ends it)."""
    idx = pd.Index(tokens).get_indexer(pd.Index(nxt))      # '' and unknown tokens -> -1
    out = np.full((len(tokens), steps), -1, dtype=np.int64)
    cur = np.arange(len(tokens), dtype=np.int64)
    for j in range(steps):
        cur = np.where(cur >= 0, idx[np.maximum(cur, 0)], -1) if len(tokens) else cur
        out[:, j] = cur
    return out


def _fixed(table: pa.Table, name: str, width: int, path: str, tokens: np.ndarray) -> np.ndarray:
    col = table.column(name).combine_chunks()
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(lengths != width)
    if bad.size:
        raise PoolError(f"has {lengths[bad[0]]} values, expected {width}", path=path, token=str(tokens[bad[0]]),
                        field=name)
    return pc.list_flatten(col).to_numpy(zero_copy_only=False).reshape(-1, width).astype(np.float64)
