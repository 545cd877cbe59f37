"""Atomic file writes and strict JSON, the one implementation the whole project uses.

Every write goes to a temporary file created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` under an
unpredictable name (``.<name>.tmp-<random>``) in the target's folder, is flushed and fsynced, and is
then renamed over the target. A planted file or symlink at a temporary name is never followed
(the name is random and the create is exclusive), a symlink at the target is replaced rather than
written through, and on any error (disk full, a killed serialiser, a directory at the target) the
temporary file is removed and the target is left as it was. A temporary file left by a writer
that was killed (``kill -9``) is removed by the next write of the same target; so is the temporary
folder of a killed :func:`atomic_dir`.

JSON is written without NaN or Infinity (``allow_nan=False``): a non-finite value is refused with
its location, or mapped to ``None`` by :func:`json_safe` where a value is missing.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import re
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, BinaryIO

from curation.errors import ActiveADError

if TYPE_CHECKING:
    import numpy as np

TMP_TAG = ".tmp-"  # every temporary name holds this (loop resumption and tests look for it)
ORPHAN_MIN_AGE_S = 2.0  # an unlocked temporary file at least this old is a dead writer's


class WriteError(ActiveADError):
    """An output that cannot be written (a directory at the target, disk full, non-finite JSON)."""


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _not_regular(mode: int, what: str) -> str | None:
    """Why a file of ``mode`` is not one to read as ``what`` (a directory; a FIFO, device or socket), else None."""
    if stat.S_ISDIR(mode):
        return f"is a directory, not a {what}"
    if not stat.S_ISREG(mode):
        return f"is a FIFO, device or socket, not a {what}"
    return None


def input_file(path: str, error: type[ActiveADError], what: str) -> None:
    """Refuse, before anything opens it, a path to read that is missing, a directory, or not a regular
    file (a FIFO would block the reader forever, a device never end): one ``error`` naming the path
    and ``what`` was expected there ("manifest file", "checkpoint"). A symlink is followed."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror})") from None
    if why := _not_regular(mode, what):
        raise error(f"{path}: {why}")


def open_regular(path: str, what: str, refuse: Callable[[str], ActiveADError]) -> BinaryIO:
    """``path`` opened for reading without blocking and checked, once open, to be a regular file, so
    that a FIFO or device put there after any earlier check is refused, never waited on (reads of a
    regular file are unaffected by the flag). Failures are ``refuse(message)``: missing, unreadable,
    a directory, a FIFO/device/socket (:func:`input_file`'s words)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise refuse(f"{what} not found") from None
    except OSError as e:
        raise refuse(f"cannot read ({e.strerror})") from None
    try:
        if why := _not_regular(os.fstat(fd).st_mode, what):
            raise refuse(why)
        return os.fdopen(fd, "rb")
    except OSError as e:
        os.close(fd)
        raise refuse(f"cannot read ({e.strerror})") from None
    except ActiveADError:
        os.close(fd)
        raise


def npy_header(f: BinaryIO) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of the ``.npy`` stream ``f``, read from its header only (versions
    1.0 to 3.0); ``f`` is left at the first data byte. numpy's own errors (ValueError) on a bad header."""
    from numpy.lib import format as npformat

    version = npformat.read_magic(f)
    if version == (1, 0):
        return npformat.read_array_header_1_0(f)
    if version in ((2, 0), (3, 0)):
        return npformat.read_array_header_2_0(f)
    raise ValueError(f"unsupported .npy version {version}")


def read_npy(path: str, error: type[ActiveADError], what: str, dtype=None,
             shape: tuple[int | None, ...] | None = None, max_bytes: int = 1 << 36) -> np.ndarray:
    """One ``.npy`` array read without trusting the file: opened by :func:`open_regular`, its header
    read before anything is allocated, a plain numeric dtype (no objects, so no pickle), at most 64
    axes of non-negative length, the header's shape × itemsize equal to the bytes that follow it and
    at most ``max_bytes``, and, where given, ``dtype`` (compared in native byte order) and ``shape``
    (``None``: any length on that axis). Anything else is one ``error`` naming ``path`` and ``what``
    it should hold. Returns a writable, native-endian, C-ordered array."""
    import numpy as np  # here, not at the top: most writers of this module never read an array

    def refuse(msg: str) -> ActiveADError:
        return error(f"{path}: " + " ".join(msg.split()))  # one line, whatever numpy's message holds

    f = open_regular(path, what, refuse)
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
        except OSError as e:
            raise refuse(f"cannot read the {what} ({e.strerror})") from None
        try:
            shp, fortran, dt = npy_header(f)
        except Exception as e:  # numpy's header parser: ValueError, or worse on a crafted header
            raise refuse(f"not a readable .npy {what} ({type(e).__name__}: {str(e)[:160]})") from None
        if dt.hasobject or dt.kind not in "biuf":
            raise refuse(f"the {what} has dtype {dt}, not a plain numeric dtype")
        if dtype is not None and dt.newbyteorder("=") != np.dtype(dtype).newbyteorder("="):
            raise refuse(f"the {what} has dtype {dt}, expected {np.dtype(dtype)}")
        if len(shp) > 64 or any(not 0 <= d < 2**63 for d in shp):
            raise refuse(f"the {what} claims shape {tuple(shp)[:8]}{'...' if len(shp) > 8 else ''}, "
                         f"not an array's (at most 64 axes, each of length 0 to 2^63 - 1)")
        if shape is not None and (len(shp) != len(shape)
                                  or any(w is not None and d != w for d, w in zip(shp, shape, strict=True))):
            want = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
            raise refuse(f"the {what} has shape {tuple(shp)}, expected {want}")
        n = 1
        for d in shp:
            n *= d
        nbytes, held = n * dt.itemsize, size - f.tell()
        if nbytes > max_bytes:
            raise refuse(f"the {what} claims shape {tuple(shp)} of {dt} ({nbytes} bytes), over {max_bytes}")
        if nbytes != held:
            raise refuse(f"the {what} claims shape {tuple(shp)} of {dt} ({nbytes} bytes) but holds {held}")
        try:
            buf = bytearray(nbytes)
            got = f.readinto(buf)
        except (OSError, MemoryError) as e:
            raise refuse(f"cannot read the {what} ({getattr(e, 'strerror', None) or type(e).__name__})") from None
        if got != nbytes:  # the file shrank since its size was read
            raise refuse(f"the {what} ended early")
    try:
        arr = np.frombuffer(buf, dtype=dt).reshape(shp, order="F" if fortran else "C")
        if not dt.isnative:
            arr = arr.astype(dt.newbyteorder("="))
        return np.ascontiguousarray(arr)
    except (ValueError, MemoryError) as e:
        raise refuse(f"the {what} cannot be read as shape {tuple(shp)} of {dt} ({type(e).__name__})") from None


def _check_target(path: str) -> str:
    """The absolute target path, refusing an empty path, a directory there, and anything there that
    is not a regular file or a symlink (a device such as /dev/null, a FIFO, a socket: the rename
    would replace it), each in one line before anything is written."""
    if not str(path).strip():
        raise WriteError("an empty path (it would name the current folder); name a file to write")
    p = os.path.abspath(os.path.expanduser(str(path)))
    if os.path.isdir(p) and not os.path.islink(p):
        raise WriteError(f"{path}: is a directory; name a file to write")
    try:
        mode = os.lstat(p).st_mode
    except OSError:
        return p
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        raise WriteError(f"{path}: exists and is not a regular file (a device, FIFO or socket); name a file to write")
    return p


def _fsync_dir(d: str) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _cannot(path: str, e: OSError) -> WriteError:
    return WriteError(f"{path}: cannot write ({e.strerror or type(e).__name__})")


def _temp_file(p: str, sweep: bool = True) -> tuple[int, str]:
    """An exclusive new file beside ``p`` (mkstemp: O_EXCL, O_NOFOLLOW, random name), mode per umask,
    held under an exclusive ``flock`` while it is written (so that :func:`_sweep_orphans` of another
    process leaves it alone)."""
    d, base = os.path.dirname(p), os.path.basename(p)
    try:
        os.makedirs(d, exist_ok=True)
        if sweep:
            _sweep_orphans(d, f".{base}{TMP_TAG}")
        fd, tmp = tempfile.mkstemp(prefix=f".{base}{TMP_TAG}", dir=d)
    except OSError as e:
        raise _cannot(p, e) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.fchmod(fd, 0o666 & ~_umask())
    except OSError:
        pass
    return fd, tmp


def _sweep_orphans(d: str, prefix: str, folders: bool = False) -> None:
    """Remove the temporary files (or, with ``folders``, the temporary folders) of earlier writes whose
    writer died (killed mid-write): entries of ``d`` named ``<prefix>`` and 8 random characters, regular files (folders),
    older than :data:`ORPHAN_MIN_AGE_S`, that no process holds locked. Symlinks and anything else are
    left alone."""
    now = time.time()
    kind = stat.S_ISDIR if folders else stat.S_ISREG
    try:  # mkstemp's and mkdtemp's names: the prefix and 8 random characters, nothing else
        entries = [e for e in os.scandir(d) if e.name.startswith(prefix)
                   and re.fullmatch(r"[a-z0-9_]{8}", e.name[len(prefix):])]
    except OSError:
        return
    for e in entries:
        try:
            st = e.stat(follow_symlinks=False)
            if not kind(st.st_mode) or now - st.st_mtime < ORPHAN_MIN_AGE_S:
                continue
            fd = os.open(e.path, os.O_RDONLY | os.O_NOFOLLOW | (getattr(os, "O_DIRECTORY", 0) if folders else 0))
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if folders:
                shutil.rmtree(e.path)
            else:
                os.unlink(e.path)
        except OSError:
            pass
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_file(path: str, mode: str = "wb", encoding: str | None = None, bulk: bool = False) -> Iterator:
    """Open a temporary file for ``path``; on a clean exit it is fsynced and renamed over ``path``,
    on any error it is removed (``path`` untouched). OSErrors become :class:`WriteError`.

    ``bulk=True`` skips the fsyncs and the orphan sweep, for the many files of a dataset build
    (fresh folders, the set sealed by a completion marker written last)."""
    p = _check_target(path)
    fd, tmp = _temp_file(p, sweep=not bulk)
    with _renamed_into_place(tmp, p, path):
        with os.fdopen(fd, mode, encoding=encoding) as f:
            yield f
            f.flush()
            if not bulk:
                os.fsync(f.fileno())
    if not bulk:
        _fsync_dir(os.path.dirname(p))


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """A temporary path beside ``path`` for a writer that takes a path, not a file (a planner's
    ``save``): on a clean exit what it wrote there is renamed over ``path``; on any error it is removed
    and ``path`` is untouched. A writer that leaves nothing there is a :class:`WriteError`."""
    p = _check_target(path)
    fd, tmp = _temp_file(p)
    try:  # the descriptor (and its lock, see _temp_file) stays open while the writer writes the path
        with _renamed_into_place(tmp, p, path):
            yield tmp
            if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
                raise WriteError(f"{path}: the writer left nothing to rename into place")
    finally:
        os.close(fd)
    _fsync_dir(os.path.dirname(p))


@contextlib.contextmanager
def _renamed_into_place(tmp: str, p: str, path: str) -> Iterator[None]:
    """Rename ``tmp`` over ``p`` when the block ends cleanly; remove it on any error (an OSError as a
    :class:`WriteError` naming ``path``)."""
    try:
        yield
        os.replace(tmp, p)
    except OSError as e:
        _remove(tmp)
        raise _cannot(path, e) from None
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


def atomic_write_bytes(path: str, data: bytes, bulk: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (see the module docstring and :func:`atomic_file`)."""
    with atomic_file(path, bulk=bulk) as f:
        f.write(data)


def atomic_write_text(path: str, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_many(items: list[tuple[str, bytes]]) -> None:
    """Write several files that belong together (a manifest and its CSV twin): every target is
    checked first, every temporary file is complete before the first rename, and the renames run
    in the given order. On any error no temporary file is left and no target has changed."""
    targets = [_check_target(p) for p, _ in items]
    tmps: list[str] = []
    try:
        for p, (orig, data) in zip(targets, items, strict=True):
            fd, tmp = _temp_file(p)
            tmps.append(tmp)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as e:
                raise _cannot(orig, e) from None
        for p, tmp in zip(targets, tmps, strict=True):
            os.replace(tmp, p)
    except OSError as e:
        raise WriteError(f"{items[0][0]}: cannot write ({e.strerror or type(e).__name__})") from None
    finally:
        for tmp in tmps:
            _remove(tmp)
    for d in dict.fromkeys(os.path.dirname(p) for p in targets):
        _fsync_dir(d)


@contextlib.contextmanager
def atomic_dir(path: str, exists: str = "replace") -> Iterator[str]:
    """A fresh private folder ``<path>.tmp-<random>`` beside ``path`` (mkdtemp: exclusive, never a
    planted one); on a clean exit it becomes ``path``, on any error it is removed.

    ``exists`` says what happens when a ``path`` folder is there at publish time: ``"replace"`` removes
    it first; ``"keep"`` keeps it and drops the new folder. ``"keep"`` is for content-addressed folders
    (a cache keyed by a hash of its inputs), where two processes may publish the same key at once and
    either copy is the right one."""
    if exists not in ("replace", "keep"):
        raise ValueError(f"atomic_dir: exists must be 'replace' or 'keep', not {exists!r}")
    if not str(path).strip():
        raise WriteError("an empty path (it would name the current folder); name a folder to write")
    p = os.path.abspath(os.path.expanduser(str(path)))
    cwd = os.getcwd()
    if exists == "replace" and (cwd == p or cwd.startswith(p.rstrip(os.sep) + os.sep)):
        raise WriteError(f"{path}: is the current folder or holds it; name another folder to write")
    parent = os.path.dirname(p)
    prefix = f"{os.path.basename(p)}{TMP_TAG}"
    try:
        os.makedirs(parent, exist_ok=True)
        _sweep_orphans(parent, prefix, folders=True)  # the folders of writers killed before they published
        tmp = tempfile.mkdtemp(prefix=prefix, dir=parent)
        lock = os.open(tmp, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as e:
        raise _cannot(path, e) from None
    try:  # held while the folder is written, so that another process's sweep leaves it alone
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pass
    try:
        yield tmp
        if exists == "replace" and os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
        try:
            os.replace(tmp, p)
        except OSError as e:
            if exists != "keep" or e.errno not in (errno.ENOTEMPTY, errno.EEXIST) or not os.path.isdir(p):
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another writer published the same key first
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _cannot(path, e) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(lock)
    _fsync_dir(parent)


# ------------------------------------------------------------------ JSON
def first_nonfinite(obj, where: str = "") -> str | None:
    """The location (``a.b[3]``) of the first NaN or infinite float in a JSON-like object, else None."""
    stack = [(obj, where)]
    while stack:
        o, w = stack.pop()
        if isinstance(o, float):
            if not math.isfinite(o):
                return w or "<top>"
        elif isinstance(o, dict):
            stack.extend((v, f"{w}.{k}" if w else str(k)) for k, v in reversed(list(o.items())))
        elif isinstance(o, (list, tuple)):
            stack.extend((v, f"{w}[{i}]") for i, v in reversed(list(enumerate(o))))
    return None


def json_safe(obj):
    """A copy of a JSON-like object with every NaN or infinite float replaced by None (missing)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def json_bytes(obj, indent: int | None = None, where: str = "<json>", **kw) -> bytes:
    """Standard JSON (UTF-8, no NaN/Infinity); a non-finite value raises :class:`WriteError` naming it."""
    try:
        return json.dumps(obj, indent=indent, ensure_ascii=False, allow_nan=False, **kw).encode("utf-8")
    except ValueError:
        at = first_nonfinite(obj)
        raise WriteError(f"{where}: refusing to write a non-finite number (NaN or Infinity) as JSON"
                         + (f" at '{at}'" if at else "")) from None


def atomic_write_json(path: str, obj, indent: int | None = 0, bulk: bool = False) -> None:
    """Write ``obj`` as standard JSON to ``path`` atomically."""
    atomic_write_bytes(path, json_bytes(obj, indent=indent, where=str(path)), bulk=bulk)


def dumps(obj, **kw) -> str:
    """One line of standard JSON for a ``--json`` printer: non-finite values become null."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)
