"""Reading nuScenes JSON tables: small ones with ``json``, large ones streamed into Arrow.

nuScenes tables are JSON arrays of flat records. The large ones (sample_data, ego_pose: millions of
rows in trainval) are read in byte chunks, each rewritten to newline-delimited JSON and parsed by
Arrow's C++ reader with an explicit schema, so only the needed columns and rows are ever
materialised and no Python object is made per record.
"""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Callable

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as paj

from curation.errors import PoolError

CHUNK_BYTES = 32 << 20
_RECORD_SEP = re.compile(rb"\}\s*,\s*\{")


def _decode_error(path: str, exc: json.JSONDecodeError) -> PoolError:
    return PoolError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path=path)


def read_small(path: str, required: tuple[str, ...]) -> list[dict]:
    """A whole table as a list of dicts; every record must hold every ``required`` field."""
    if not os.path.exists(path):
        raise PoolError("table not found", path=path)
    try:
        with open(path, "rb") as f:
            records = json.load(f)
    except json.JSONDecodeError as e:
        raise _decode_error(path, e) from None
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


def _chunks(path: str, chunk_bytes: int):
    """Yield byte runs of the array's body that each end at a record's closing brace."""
    with open(path, "rb") as f:
        buf = f.read(chunk_bytes).lstrip()
        if not buf.startswith(b"["):
            raise PoolError("expected a JSON array of records", path=path)
        buf = buf[1:]
        while True:
            data = f.read(chunk_bytes)
            if data:
                buf += data
            cut = buf.rfind(b"}")
            if cut >= 0 and (data or buf[cut + 1:].strip() in (b"]", b"")):
                yield buf[: cut + 1]
                buf = buf[cut + 1:]
            if not data:
                break
        tail = buf.strip()
        if tail != b"]":
            raise PoolError(f"malformed JSON: the array does not end with ']' "
                            f"(ends with {tail[-40:]!r})", path=path)


def read_columns(path: str, schema: pa.Schema, keep: Callable[[pa.Table], pa.Array] | None = None,
                 chunk_bytes: int = CHUNK_BYTES) -> pa.Table:
    """Stream a large table: only ``schema``'s columns, only the rows where ``keep`` is true.

    Every record must hold every field of ``schema``; a missing one raises naming the token.
    """
    if not os.path.exists(path):
        raise PoolError("table not found", path=path)
    opts = paj.ParseOptions(explicit_schema=schema, unexpected_field_behavior="ignore")
    ropts = paj.ReadOptions(block_size=1 << 24, use_threads=True)
    parts: list[pa.Table] = []
    try:
        for raw in _chunks(path, chunk_bytes):
            body = raw.translate(None, b"\r\n").lstrip(b" \t,")
            if not body:
                continue
            ndjson = _RECORD_SEP.sub(b"}\n{", body)
            t = paj.read_json(io.BytesIO(ndjson), read_options=ropts, parse_options=opts)
            for name in schema.names:
                col = t.column(name)
                if col.null_count:
                    first = pc.index(pc.is_null(col), True).as_py()
                    tok = t.column("token")[first].as_py() if "token" in schema.names else f"#{first}"
                    raise PoolError("record lacks a required field", path=path, token=tok, field=name)
            if keep is not None:
                t = t.filter(keep(t))
            parts.append(t)
    except pa.ArrowInvalid as e:
        raise _explain(path, e) from None
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts)


def _explain(path: str, exc: Exception) -> PoolError:
    """Turn an Arrow parse error into a located one (re-parsing with ``json`` only on this path)."""
    try:
        with open(path, "rb") as f:
            json.load(f)
    except json.JSONDecodeError as e:
        return _decode_error(path, e)
    return PoolError(f"a record does not fit the nuScenes schema: {exc}", path=path)
