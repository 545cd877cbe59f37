"""A pickle reader for untrusted files (VAD results and infos) that can neither run code nor crash.

It is Python's own pure-Python unpickler with its dispatch table narrowed:

- Globals resolve only to stand-ins (:meth:`SafeUnpickler.find_class`): numpy arrays, dtypes and
  scalars, torch tensors (their storage read by ``torch.load(weights_only=True)``), builtin
  containers and mmdet3d's box classes (as :class:`BoxHolder`); any other global is refused, named.
- Nothing of numpy's or torch's is ever handed a pickled state. A dtype is made fresh from a code on
  an allow-list of plain numeric and fixed-length string kinds (``b i u f c U S``: no objects, no
  records, no void), never through ``dtype.__setstate__`` (whose flags a hostile state can set);
  an array is made with ``np.frombuffer`` only after its shape × itemsize equals its byte length.
- ``BUILD`` (which calls ``__setstate__``) is applied only to those stand-ins; ``REDUCE`` only to
  callables this reader handed out; ``NEWOBJ`` only to :class:`BoxHolder`.
- Opcodes are counted (:data:`MAX_OPS`), and the loaded graph is walked once: no cycles, at most
  :data:`MAX_DEPTH` levels and :data:`MAX_OBJECTS` references, so that no consumer recurses forever.

Every refusal raises the caller's error class (an :class:`~curation.errors.ActiveADError`) naming the
file and the reason.
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
import re
import warnings
from collections import OrderedDict

import numpy as np

from curation.errors import ActiveADError
from curation.io import input_file

MAX_OPS = 200_000_000       # opcodes per file
MAX_DEPTH = 100             # nesting levels of the loaded object
MAX_OBJECTS = 50_000_000    # references in the loaded object
MAX_NDIM = 32
_DTYPE_CODE = re.compile(r"(b1|\?|[iu][1248]|f(2|4|8|16)|c(8|16|32)|[US][0-9]{1,9})")
_BOX_CLASSES = ("LiDARInstance3DBoxes", "CameraInstance3DBoxes", "DepthInstance3DBoxes", "BaseInstance3DBoxes",
                "CustomLiDARInstance3DBoxes")


class UnsafePickleError(ActiveADError):
    """A pickle that is unsafe or malformed."""


class _Refused(Exception):
    """Raised inside the reader; turned into the caller's error class with the file name."""


class _Stub:
    """A stand-in built by this reader; the only kind of object ``BUILD`` may reach."""

    def _build(self, state):
        raise _Refused(f"refused a state for {type(self).__name__}")


class BoxHolder(_Stub):
    """Stand-in for mmdet3d's box classes: keeps their plain state, ``tensor`` (N, 7 or 9)."""

    def _build(self, state):
        if not isinstance(state, dict):
            state = {"tensor": state}
        if not all(isinstance(k, str) for k in state):
            raise _Refused("refused a box state whose keys are not strings")
        self.__dict__.update(state)

    def __setstate__(self, state):  # for callers that unpickle with the standard library
        self._build(state)

    @property
    def array(self) -> np.ndarray:
        """The box tensor as an array; refuses anything but an array or a tensor."""
        t = self.__dict__.get("tensor")
        if isinstance(t, np.ndarray):
            return t
        if type(t).__module__.startswith("torch") and hasattr(t, "detach"):
            return t.detach().cpu().numpy()
        raise UnsafePickleError(f"a box holder's 'tensor' is a {type(t).__name__}, not an array or a tensor")


class _DTypeStub(_Stub):
    """``numpy.dtype(code, align, copy)`` followed by its state; resolved to a fresh plain dtype."""

    def __init__(self, code, *_):
        if not isinstance(code, str) or not _DTYPE_CODE.fullmatch(code):
            raise _Refused(f"refused numpy dtype {str(code)[:40]!r} (only plain numeric and fixed-length "
                           f"string dtypes are admitted)")
        self.code, self.order, self.elsize, self.built = code, None, None, False

    def _build(self, state):
        if self.built:
            raise _Refused("refused a second state for a numpy dtype")
        self.built = True
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise _Refused("refused a numpy dtype state of an unknown layout")
        order, subarray, names, fields, elsize = state[1:6]
        if order not in ("<", ">", "|", "="):
            raise _Refused(f"refused numpy dtype byte order {str(order)[:10]!r}")
        if subarray is not None or names is not None or fields is not None or (len(state) == 9 and state[8]):
            raise _Refused("refused a structured or sub-array numpy dtype")
        flags = state[7]
        if not isinstance(elsize, int) or isinstance(elsize, bool) or not isinstance(flags, int):
            raise _Refused("refused a numpy dtype state with a non-integer size or flags")
        self.order, self.elsize = order, elsize
        expect = self.resolve().flags
        if flags != expect:  # the flags are never applied; a state that sets others is hostile
            raise _Refused(f"refused numpy dtype flags {flags:#x} for {self.code} (a plain dtype has {expect:#x})")

    def resolve(self) -> np.dtype:
        code = self.code
        if code[0] in "US" and self.elsize is not None and self.elsize > 0:  # the state's size wins
            n = self.elsize // 4 if code[0] == "U" else self.elsize
            if code[0] == "U" and self.elsize % 4:
                raise _Refused(f"refused a unicode dtype of {self.elsize} bytes")
            code = f"{code[0]}{n}"
        dt = np.dtype(code)
        if self.order in ("<", ">") and dt.itemsize > 1 and dt.kind != "S":
            dt = dt.newbyteorder(self.order)
        if dt.hasobject or dt.kind not in "biufcUS" or dt.fields is not None:
            raise _Refused(f"refused numpy dtype {dt}")
        return dt


class _ArrayStub(_Stub):
    """``numpy.core.multiarray._reconstruct(ndarray, ...)`` followed by its state."""

    def __init__(self):
        self.array = None

    def _build(self, state):
        if self.array is not None:
            raise _Refused("refused a second state for a numpy array")
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _Refused("refused a numpy array state of an unknown layout")
        shape, dtype, fortran, raw = state[-4:]
        self.array = _make_array(raw, dtype, shape, "F" if fortran is True else "C")


def _dtype(d) -> np.dtype:
    if not isinstance(d, _DTypeStub):
        raise _Refused(f"refused a numpy dtype given as {type(d).__name__}")
    return d.resolve()


def _make_array(raw, dtype, shape, order: str) -> np.ndarray:
    """An array from validated parts: a plain dtype, a shape of non-negative ints whose size times the
    itemsize is exactly the byte length."""
    dt = _dtype(dtype)
    if not isinstance(shape, tuple) or len(shape) > MAX_NDIM or \
            not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise _Refused(f"refused a numpy array shape {str(shape)[:60]}")
    if isinstance(raw, (pickle.PickleBuffer, memoryview, bytearray)):
        raw = memoryview(raw).tobytes()
    if not isinstance(raw, bytes):
        raise _Refused(f"refused numpy array data given as {type(raw).__name__} (object arrays are not admitted)")
    n = 1
    for s in shape:
        n *= s
    if n * dt.itemsize != len(raw):
        raise _Refused(f"refused a numpy array of shape {shape} and dtype {dt}: {n * dt.itemsize} bytes expected, "
                       f"{len(raw)} given")
    if order not in ("C", "F"):
        raise _Refused(f"refused numpy array order {str(order)[:10]!r}")
    return np.frombuffer(raw, dtype=dt).reshape(shape, order=order).copy(order=order)


# ------------------------------------------------------------------ the stand-in callables
_NDARRAY = object()  # the token that find_class returns for numpy.ndarray


def _reconstruct(cls, shape=None, code=None):
    if cls is not _NDARRAY:
        raise _Refused("refused numpy _reconstruct of anything but a plain ndarray")
    return _ArrayStub()


def _scalar(dtype, data=None):
    dt = _dtype(dtype)
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        raise _Refused(f"refused a numpy {dt} scalar of {len(data) if isinstance(data, bytes) else '?'} bytes")
    return np.frombuffer(data, dtype=dt)[0]


def _frombuffer(buf, dtype, shape, order):
    return _make_array(buf, dtype, shape, order)


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    if encoding not in ("latin1", "latin-1") or not isinstance(obj, str):
        raise _Refused(f"refused _codecs.encode of {type(obj).__name__} with encoding {str(encoding)[:20]!r}")
    return obj.encode("latin1")


def _reconstructor(cls, base, state=None):
    if cls is not BoxHolder or base is not object:
        raise _Refused("refused copyreg._reconstructor of anything but an mmdet3d box")
    return BoxHolder.__new__(BoxHolder)


def _load_from_bytes(b):
    """``torch.storage._load_from_bytes`` through torch's own weights-only loader."""
    import torch
    if not isinstance(b, bytes):
        raise _Refused("refused an embedded torch payload that is not bytes")
    try:
        return torch.load(io.BytesIO(b), weights_only=True, map_location="cpu")
    except Exception as e:
        raise _Refused(f"refused an embedded torch payload ({type(e).__name__}: {str(e)[:200]})") from None


def _ints(x, what: str) -> tuple:
    if not isinstance(x, tuple) or len(x) > MAX_NDIM or \
            not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in x):
        raise _Refused(f"refused a torch tensor {what} {str(x)[:60]}")
    return x


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    """``torch._utils._rebuild_tensor_v2`` after checking that the view lies inside its storage."""
    import torch
    if not isinstance(storage, torch.storage.TypedStorage):
        raise _Refused(f"refused a torch tensor on a {type(storage).__name__}")
    if not isinstance(offset, int) or isinstance(offset, bool) or offset < 0:
        raise _Refused(f"refused a torch tensor offset {str(offset)[:20]}")
    size, stride = _ints(size, "size"), _ints(stride, "stride")
    if len(size) != len(stride):
        raise _Refused("refused a torch tensor whose size and stride differ in length")
    if all(size):
        last = offset + sum((s - 1) * st for s, st in zip(size, stride, strict=True))
        with warnings.catch_warnings():  # TypedStorage.size() warns that TypedStorage is deprecated
            warnings.simplefilter("ignore")
            n = storage.size()
        if last >= n:
            raise _Refused(f"refused a torch tensor that reaches element {last} of a storage of {n}")
    if metadata is not None or (hooks is not None and not (isinstance(hooks, OrderedDict) and not hooks)):
        raise _Refused("refused a torch tensor with hooks or metadata")
    import torch._utils
    return torch._utils._rebuild_tensor_v2(storage, offset, torch.Size(size), tuple(stride), False, OrderedDict())


def _rebuild_parameter(data, requires_grad=False, hooks=None):
    import torch
    if not isinstance(data, torch.Tensor):
        raise _Refused("refused a torch parameter without a tensor")
    return data.detach()


def _bytes(*args):
    if args and not (len(args) == 1 and isinstance(args[0], bytes)):
        raise _Refused("refused bytes() of anything but bytes")
    return bytes(*args)


def _builtin(kind):
    def make(*args):
        return kind(*args)
    make.__name__ = kind.__name__
    return make


_GLOBALS = {}
for _m in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _GLOBALS[(_m, "_reconstruct")] = _reconstruct
    _GLOBALS[(_m, "scalar")] = _scalar
for _m in ("numpy.core.numeric", "numpy._core.numeric"):
    _GLOBALS[(_m, "_frombuffer")] = _frombuffer
_GLOBALS.update({
    ("numpy", "ndarray"): _NDARRAY, ("numpy", "dtype"): _DTypeStub,
    ("collections", "OrderedDict"): _builtin(OrderedDict),
    ("builtins", "set"): _builtin(set), ("builtins", "frozenset"): _builtin(frozenset),
    ("builtins", "complex"): _builtin(complex), ("builtins", "slice"): _builtin(slice),
    ("builtins", "object"): object, ("builtins", "bytes"): _bytes, ("copyreg", "_reconstructor"): _reconstructor,
    ("_codecs", "encode"): _codecs_encode,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor, ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch.storage", "_load_from_bytes"): _load_from_bytes,
})
_CALLABLES = {id(v) for v in _GLOBALS.values() if v is not _NDARRAY and v is not object} | {id(BoxHolder)}


# ------------------------------------------------------------------ the unpickler
class SafeUnpickler(pickle._Unpickler):
    """The pure-Python unpickler with ``find_class``, ``BUILD``, ``REDUCE``, ``NEWOBJ``, ``INST`` and
    ``OBJ`` narrowed (see the module docstring) and every opcode counted."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, max_ops: int = MAX_OPS):
        super().__init__(file, encoding="ASCII")
        self.ops_left = max_ops

    def find_class(self, module, name):
        if self.proto < 3 and isinstance(module, str) and isinstance(name, str):  # Python 2 names
            module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in _GLOBALS:
            return _GLOBALS[(module, name)]
        if isinstance(module, str) and module.startswith("mmdet3d.") and name in _BOX_CLASSES:
            return BoxHolder
        raise _Refused(f"refused to load '{module}.{name}' (only numpy arrays, torch tensors, builtin "
                       f"containers and mmdet3d boxes are admitted)")

    def persistent_load(self, pid):
        raise _Refused("refused a persistent id (not a plain pickle)")

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if not isinstance(inst, _Stub):
            raise _Refused(f"refused to set the state of a {type(inst).__name__}")
        inst._build(state)

    def load_reduce(self):
        args = self.stack.pop()
        func = self.stack[-1]
        if id(func) not in _CALLABLES or not isinstance(args, tuple):
            raise _Refused(f"refused to call a {type(func).__name__}")
        try:
            self.stack[-1] = func(*args)
        except _Refused:
            raise
        except (TypeError, ValueError, OverflowError) as e:
            raise _Refused(f"refused a call of {getattr(func, '__name__', '?')} ({type(e).__name__}: "
                           f"{str(e)[:100]})") from None

    def load_newobj(self):
        self.stack.pop()  # the arguments: a box holder takes none
        cls = self.stack.pop()
        if cls is not BoxHolder:
            raise _Refused(f"refused to create a {getattr(cls, '__name__', type(cls).__name__)}")
        self.append(BoxHolder.__new__(BoxHolder))

    def load_newobj_ex(self):
        self.stack.pop()
        self.load_newobj()

    def _instantiate(self, klass, args):
        if klass is not BoxHolder or args:
            raise _Refused(f"refused to instantiate {getattr(klass, '__name__', type(klass).__name__)}")
        self.append(BoxHolder.__new__(BoxHolder))


def _counted(f):
    def op(self):
        self.ops_left -= 1
        if self.ops_left < 0:
            raise _Refused(f"refused: more than {MAX_OPS} pickle opcodes")
        f(self)
    return op


for _k, _f in list(SafeUnpickler.dispatch.items()):
    _name = getattr(_f, "__name__", "")
    _f = getattr(SafeUnpickler, _name, _f) if _name.startswith("load_") else _f
    SafeUnpickler.dispatch[_k] = _counted(_f)


# ------------------------------------------------------------------ the loaded graph
_LEAVES = (str, bytes, int, float, bool, complex, type(None), np.generic, np.ndarray)


def _resolve(obj, depth: int, memo: dict, active: set, budget: list):
    """Replace every stub by what it stands for; refuse cycles, depth over MAX_DEPTH and more than
    MAX_OBJECTS references."""
    budget[0] -= 1
    if budget[0] < 0:
        raise _Refused(f"refused: more than {MAX_OBJECTS} objects")
    if isinstance(obj, _LEAVES):
        return obj
    key = id(obj)
    if key in memo:
        return memo[key]
    if depth > MAX_DEPTH:
        raise _Refused(f"refused: nested deeper than {MAX_DEPTH} levels")
    if key in active:
        raise _Refused(f"refused a {type(obj).__name__} that contains itself")
    active.add(key)
    try:
        out = _resolve_one(obj, depth, memo, active, budget)
    finally:
        active.discard(key)
    memo[key] = out
    return out


_KEYS = (str, bytes, int, float, bool, complex, type(None), np.generic)


def _plain_key(k) -> None:
    """Dict keys and set members: plain scalars or flat tuples of them (nothing left to resolve)."""
    if isinstance(k, _KEYS) or (isinstance(k, tuple) and len(k) <= MAX_NDIM and all(isinstance(v, _KEYS) for v in k)):
        return
    raise _Refused(f"refused a dict key or set member of type {type(k).__name__}")


def _resolve_one(obj, depth, memo, active, budget):
    def r(x):
        return _resolve(x, depth + 1, memo, active, budget)

    if isinstance(obj, _ArrayStub):
        if obj.array is None:
            raise _Refused("refused a numpy array without data")
        return obj.array
    if isinstance(obj, _DTypeStub):
        return obj.resolve()
    if isinstance(obj, BoxHolder):
        for k, v in list(obj.__dict__.items()):
            obj.__dict__[k] = r(v)
        return obj
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            obj[i] = r(v)
        return obj
    if isinstance(obj, tuple):
        return tuple(r(v) for v in obj)
    if isinstance(obj, dict):  # dict and OrderedDict, in place
        for k in list(obj):
            _plain_key(k)
            obj[k] = r(obj[k])
        return obj
    if isinstance(obj, (set, frozenset)):
        for v in obj:
            _plain_key(v)
        budget[0] -= len(obj)
        return obj
    if isinstance(obj, slice):
        return slice(r(obj.start), r(obj.stop), r(obj.step))
    tname = type(obj).__module__
    if tname.startswith("torch"):  # tensors and storages made by torch's own loaders above
        return obj
    if type(obj) is object:
        return obj
    raise _Refused(f"refused an object of type {type(obj).__name__}")


def loads(data: bytes, where: str = "<pickle>", error: type[ActiveADError] = UnsafePickleError):
    """Unpickle untrusted bytes (see the module docstring); refusals raise ``error``."""
    try:
        obj = SafeUnpickler(io.BytesIO(data)).load()
        return _resolve(obj, 0, {}, set(), [MAX_OBJECTS])
    except _Refused as e:
        raise error(f"{where}: {e}") from None
    except ActiveADError:
        raise
    except RecursionError:
        raise error(f"{where}: refused: nested too deeply") from None
    except MemoryError:
        raise error(f"{where}: refused: too large to unpickle") from None
    except Exception as e:
        raise error(f"{where}: not a readable pickle ({type(e).__name__}: {str(e)[:200]})") from None


def load(path: str, error: type[ActiveADError] = UnsafePickleError):
    """Read an untrusted pickle file through :class:`SafeUnpickler`."""
    input_file(path, error, "pickle")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror})") from None
    return loads(data, path, error)
