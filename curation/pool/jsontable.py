"""Reading nuScenes JSON tables: small ones with ``json``, large ones streamed into Arrow.

nuScenes tables are JSON arrays of flat records. The large ones (sample_data, ego_pose: millions of
rows in trainval) are read in byte chunks, each rewritten to newline-delimited JSON and parsed by
Arrow's C++ reader with an explicit schema, so only the needed columns and rows are ever
materialised and no Python object is made per record.
"""

from __future__ import annotations

import io
import json
import mmap
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as paj

from curation.errors import PoolError

CHUNK_BYTES = 32 << 20
_RECORD_SEP = re.compile(rb"\}\s*,\s*\{")


def _decode_error(path: str, exc: json.JSONDecodeError) -> PoolError:
    return PoolError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path=path)


def _no_constant(name: str):
    raise ValueError(f"non-standard JSON constant {name}")


def load_json(path: str, what: str = "file", data: bytes | None = None):
    """A whole JSON document (standard JSON: ``NaN``/``Infinity`` refused); every failure (missing,
    a directory, malformed, nested too deep, not UTF-8, unreadable) is one PoolError naming the file.
    ``data``: the file's bytes, where the caller has read them already (then ``path`` only names it)."""
    if data is None and not os.path.exists(path):
        raise PoolError(f"{what} not found", path=path)
    if data is None and os.path.isdir(path):
        raise PoolError(f"is a directory, not a JSON {what}", path=path)
    try:
        if data is not None:
            return json.loads(data, parse_constant=_no_constant)
        with open(path, "rb") as f:
            return json.load(f, parse_constant=_no_constant)
    except json.JSONDecodeError as e:
        raise _decode_error(path, e) from None
    except RecursionError:
        raise PoolError("malformed JSON: nested too deeply to read", path=path) from None
    except UnicodeDecodeError as e:
        raise PoolError(f"not UTF-8 JSON ({e.reason} at byte {e.start})", path=path) from None
    except ValueError as e:
        raise PoolError(f"malformed JSON: {e}", path=path) from None
    except OSError as e:
        raise PoolError(f"cannot read ({e.strerror})", path=path) from None


def read_small(path: str, required: tuple[str, ...]) -> list[dict]:
    """A whole table as a list of dicts; every record must hold every ``required`` field."""
    records = load_json(path, "table")
    if not isinstance(records, list):
        raise PoolError(f"expected a JSON array of records, got {type(records).__name__}", path=path)
    for i, r in enumerate(records):
        if not isinstance(r, dict):
            raise PoolError(f"record {i} is a {type(r).__name__}, not an object", path=path)
        for k in required:
            if k not in r:
                raise PoolError("record lacks a required field", path=path,
                                token=r.get("token", f"#{i}"), field=k)
    return records


_WS = b" \t\r\n"


def _chunks(path: str, chunk_bytes: int):
    """Yield zero-copy memoryviews of the array's body (a memory-mapped file), each ending at a
    record's closing brace and holding about ``chunk_bytes``."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        if size == 0:
            raise PoolError("expected a JSON array of records, the file is empty", path=path)
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        view = memoryview(mm)
        start = 0
        while start < size and mm[start] in _WS:
            start += 1
        if start >= size or mm[start] != ord("["):
            raise PoolError("expected a JSON array of records", path=path)
        start += 1
        end = size
        while end > start and mm[end - 1] in _WS:
            end -= 1
        if end <= start or mm[end - 1] != ord("]"):
            tail = bytes(mm[max(start, end - 40):end])
            raise PoolError(f"malformed JSON: the array does not end with ']' (ends with {tail!r})", path=path)
        end -= 1
        last = mm.rfind(b"}", start, end)
        if last < 0 and bytes(mm[start:end]).strip(_WS):  # e.g. [1, 2] or [[[...]]]: no record in it
            head = bytes(mm[start:min(end, start + 40)])
            raise PoolError(f"expected a JSON array of records (objects), found {head!r}...", path=path)
        if last >= 0 and bytes(mm[last + 1:end]).strip(_WS):
            tail = bytes(mm[max(start, end - 40):end + 1])
            raise PoolError(f"malformed JSON: the array does not end with ']' (ends with {tail!r})", path=path)
        pos = start
        while last >= 0 and pos <= last:
            cut = last if pos + chunk_bytes >= last else mm.rfind(b"}", pos, pos + chunk_bytes)
            if cut < 0:
                cut = mm.find(b"}", pos + chunk_bytes, last + 1)
            yield view[pos:cut + 1]
            # drop the pages before this chunk from the RSS (the consumer keeps at most this chunk
            # and the next one in flight)
            done = (pos // mmap.PAGESIZE) * mmap.PAGESIZE
            if done and hasattr(mm, "madvise"):
                mm.madvise(mmap.MADV_DONTNEED, 0, done)
            pos = cut + 1
        view.release()
    finally:
        try:
            mm.close()
        except BufferError:  # a caller still holds a view; the map closes when it is collected
            pass


def _lstrip_view(v: memoryview) -> memoryview:
    i, n = 0, len(v)
    while i < n and v[i] in b" \t\r\n,":
        i += 1
    return v[i:]


class Prefilter:
    """A vectorised byte-level record filter applied before Arrow parses a chunk.

    ``flag=(key, literal)`` keeps records holding ``"key": literal`` (e.g. ``("is_key_frame", b"true")``);
    ``tokens=(key, values)`` keeps records whose string ``key`` is one of ``values`` (32-character
    nuScenes tokens). Records are lines of the newline-delimited chunk; nothing loops per record
    in Python. A chunk the filter cannot read (an unexpected layout) is passed through whole, so
    the result never depends on the filter, only the speed does.
    """

    def __init__(self, flag: tuple[str, bytes] | None = None, tokens: tuple[str, object] | None = None):
        self.flag = flag
        self.token_key = None
        if tokens is not None:
            key, values = tokens
            import pandas as pd
            vals = np.unique(np.asarray([str(v) for v in values], dtype="S32"))
            self.token_key, self.token_values = key, vals
            head = np.frombuffer(vals.tobytes(), dtype=np.uint8).reshape(-1, 32)[:, :16] if len(vals) else \
                np.zeros((0, 16), np.uint8)
            self._index = pd.Index(np.unique(_token_keys(head)))

    def __call__(self, body) -> bytes:
        """Keep the matching records of an array body (bytes or memoryview; records end at their
        closing brace); returns bytes. The flag stage runs first and the token stage only on the
        records it kept."""
        arr = np.frombuffer(body, dtype=np.uint8)
        for stage in (self._flag_stage, self._token_stage):
            if not len(arr):
                break
            ends = np.flatnonzero(arr == ord("}"))
            if not len(ends):
                break
            starts = np.concatenate([[0], ends[:-1] + 1])
            keep = stage(arr, starts, ends)
            if keep is None or keep.all():
                continue
            arr = arr[: ends[-1] + 1][np.repeat(keep, ends - starts + 1)]
        return arr.tobytes()

    def _flag_stage(self, arr, starts, ends):
        if self.flag is None:
            return None
        key, lit = self.flag
        pos = np.concatenate([_find(arr, pat) for pat in _variants(arr, key, lit)])
        hit = np.zeros(len(starts), dtype=bool)
        hit[np.searchsorted(ends, pos)] = True
        return hit

    def _token_stage(self, arr, starts, ends):
        if self.token_key is None:
            return None
        pos = np.sort(np.concatenate([_find(arr, pat) + len(pat) for pat in _variants(arr, self.token_key, b'"')]))
        rec = np.searchsorted(ends, pos)
        if len(pos) != len(starts) or (rec != np.arange(len(starts))).any() or \
                (pos + 32 >= len(arr)).any() or (arr[np.minimum(pos + 32, len(arr) - 1)] != ord('"')).any():
            return None  # not one 32-character token per record: let Arrow read everything
        # a 64-bit key of each token's first 16 characters: a superset test (Arrow's exact
        # filter runs after), with a hash table instead of a sort
        keys = _token_keys(arr[pos[:, None] + np.arange(16)[None, :]])
        return self._index.get_indexer(keys) >= 0


def _token_keys(chars: np.ndarray) -> np.ndarray:
    """(N, 16) uint8 characters -> (N,) uint64 (two 8-byte words mixed)."""
    w = np.ascontiguousarray(chars).view(np.uint64).reshape(-1, 2)
    return w[:, 0] ^ (w[:, 1] * np.uint64(0x9E3779B97F4A7C15))


def _variants(body, key: str, lit: bytes) -> list[bytes]:
    """The spellings of ``"key": lit`` (with and without a space) seen in the first records of
    ``body``; both when neither is seen there."""
    pats = [f'"{key}": '.encode() + lit, f'"{key}":'.encode() + lit]
    head = bytes(body[: 1 << 16]) if not isinstance(body, np.ndarray) else body[: 1 << 16].tobytes()
    seen = [p for p in pats if head.find(p) >= 0]
    return seen if len(seen) == 1 else pats


def _find(arr: np.ndarray, pat: bytes) -> np.ndarray:
    """Start offsets of every occurrence of ``pat`` in the byte array, vectorised (anchored on its
    rarest byte)."""
    if len(arr) < len(pat):
        return np.zeros(0, dtype=np.int64)
    p = np.frombuffer(pat, dtype=np.uint8)
    freq = np.bincount(arr[:: max(1, len(arr) // 1_000_000)], minlength=256)[p]
    a = int(np.argmin(freq))
    cand = np.flatnonzero(arr == p[a]) - a
    cand = cand[(cand >= 0) & (cand + len(p) <= len(arr))]
    for i, b in enumerate(p):
        if i != a and len(cand):
            cand = cand[arr[cand + i] == b]
    return cand.astype(np.int64)


def read_columns(path: str, schema: pa.Schema, keep: Callable[[pa.Table], pa.Array] | None = None,
                 chunk_bytes: int = CHUNK_BYTES, prefilter: Prefilter | None = None) -> pa.Table:
    """Stream a large table: only ``schema``'s columns, only the rows where ``keep`` is true.

    ``prefilter`` drops records before parsing (speed only: ``keep`` must select the same rows or
    fewer). Every parsed record must hold every field of ``schema``; a missing one raises naming the
    token.
    """
    if not os.path.exists(path):
        raise PoolError("table not found", path=path)
    if not os.path.isfile(path):
        raise PoolError("is not a regular file, not a JSON table", path=path)
    opts = paj.ParseOptions(explicit_schema=schema, unexpected_field_behavior="ignore")
    ropts = paj.ReadOptions(block_size=1 << 24, use_threads=True)

    def parse(raw: memoryview) -> pa.Table | None:
        body = _lstrip_view(raw)
        if not len(body):
            return None
        small = prefilter(body) if prefilter is not None else bytes(body)
        if not small.strip(b" \t\r\n,"):
            return None
        try:
            t = paj.read_json(io.BytesIO(_ndjson(small)), read_options=ropts, parse_options=opts)
        except pa.ArrowInvalid:
            if prefilter is None:
                raise
            t = paj.read_json(io.BytesIO(_ndjson(bytes(body))), read_options=ropts, parse_options=opts)
        for name in schema.names:
            col = t.column(name)
            if col.null_count:
                first = pc.index(pc.is_null(col), True).as_py()
                tok = t.column("token")[first].as_py() if "token" in schema.names else f"#{first}"
                raise PoolError("record lacks a required field", path=path, token=tok, field=name)
        return t.filter(keep(t)) if keep is not None else t

    parts: list[pa.Table] = []
    try:
        # two chunks in flight: numpy and Arrow release the GIL, so the two cores share the work
        with ThreadPoolExecutor(max_workers=2) as ex:
            pending: list = []
            for raw in _chunks(path, chunk_bytes):
                pending.append(ex.submit(parse, raw))
                if len(pending) == 2:
                    parts.append(pending.pop(0).result())
            parts.extend(f.result() for f in pending)
    except pa.ArrowInvalid as e:
        raise _explain(path, e) from None
    parts = [t for t in parts if t is not None]
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts)


def _ndjson(body: bytes) -> bytes:
    """An array body of flat records as newline-delimited JSON (raw newlines never occur in JSON
    strings, so removing them is safe)."""
    nd = body.translate(None, b"\r\n").lstrip(b" \t,").replace(b"},{", b"}\n{")
    if b"}," in nd:  # separators with whitespace: the general (slower) rewrite
        nd = _RECORD_SEP.sub(b"}\n{", nd)
    return nd


def _explain(path: str, exc: Exception) -> PoolError:
    """Turn an Arrow parse error into a located one (re-parsing with ``json`` only on this path)."""
    try:
        load_json(path, "table")
    except PoolError as e:
        return e
    return PoolError(f"a record does not fit the nuScenes schema: {exc}", path=path)
