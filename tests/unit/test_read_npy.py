"""curation.io.read_npy, the one reader of .npy files the project does not trust (its caches, a
manifest's embeddings): what np.save writes reads back the same; a planted or damaged file is one
error naming it, before anything is allocated, without unpickling and without blocking."""

import os
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from curation.errors import ActiveADError, ManifestError
from curation.io import read_npy
from tests.builder import npy_header

DTYPES = st.sampled_from(["<f8", ">f8", "<f4", "<i8", ">i4", "|u1", "|b1", "<u2"])


@settings(max_examples=60, deadline=None)
@given(dtype=DTYPES, shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=5),
       fortran=st.booleans(), data=st.data())
def test_what_np_save_writes_reads_back_the_same(tmp_path_factory, dtype, shape, fortran, data):
    a = data.draw(hnp.arrays(np.dtype(dtype), shape))
    if fortran:
        a = np.asfortranarray(a)
    p = str(tmp_path_factory.mktemp("npy") / "a.npy")
    np.save(p, a)
    got = read_npy(p, ActiveADError, "array")
    want = np.load(p, allow_pickle=False)
    assert got.shape == want.shape and got.dtype == want.dtype.newbyteorder("=")
    np.testing.assert_array_equal(got, want)
    assert got.flags.c_contiguous and got.flags.writeable and got.dtype.isnative


def _raw(header: str, version: int = 1) -> bytes:
    """A .npy header of any text, padded as numpy pads it (no check of what it says)."""
    h = header.encode("latin1")
    size = 2 if version == 1 else 4
    pad = -(6 + 2 + size + len(h) + 1) % 64
    h = h + b" " * pad + b"\n"
    return b"\x93NUMPY" + bytes([version, 0]) + len(h).to_bytes(size, "little") + h


class Boom:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


@pytest.mark.parametrize("content, match", [
    (b"", r"not a readable \.npy"),
    (b"\x93NUMPY\x09\x00", r"not a readable \.npy"),
    (npy_header((3, 2**70)), r"claims shape \(3, 1180591620717411303424\)"),
    (npy_header((3, 10**8)) + b"\0" * 24, r"claims shape \(3, 100000000\) of float64 \(2400000000 bytes\) but holds 24"),
    (npy_header((3, 4)) + b"\0" * 95, r"\(96 bytes\) but holds 95"),
    (npy_header((3, 4)) + b"\0" * 97, r"\(96 bytes\) but holds 97"),
    (npy_header((2,), "|O") + pickle.dumps([Boom(), 1]), r"dtype object, not a plain numeric dtype"),
    (npy_header((2,), "<c16") + b"\0" * 32, r"dtype complex128, not a plain numeric dtype"),
    (npy_header((2,), [("x", "<f8")]) + b"\0" * 16, r"not a plain numeric dtype"),
    (_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (-2, -4), }") + b"\0" * 64,
     r"claims shape \(-2, -4\), not an array's"),
    (_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (0, -5), }"), r"claims shape \(0, -5\), not an array's"),
    (_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (18446744073709551616, 0), }"), r"not an array's"),
    (_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (%s), }" % ("1, " * 65)) + b"\0" * 8,
     r"claims shape \(1, 1, 1, 1, 1, 1, 1, 1\)\.\.\., not an array's \(at most 64 axes"),
    (_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (1,), '%s': 0}" % ("x" * 20000), 2) + b"\0" * 8,
     r"not a readable \.npy test array \(ValueError: Header info length"),
])
def test_a_planted_file_is_one_error_naming_it(tmp_path, monkeypatch, content, match):
    monkeypatch.chdir(tmp_path)
    p = tmp_path / "x.npy"
    p.write_bytes(content)
    with pytest.raises(ActiveADError, match=match) as e:
        read_npy(str(p), ActiveADError, "test array")
    assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
    assert not (tmp_path / "pwned").exists()


def test_the_expected_dtype_and_shape(tmp_path):
    big = str(tmp_path / "big.npy")
    np.save(big, np.arange(6, dtype=">f8").reshape(2, 3))  # read in native order, as the dtype asked
    got = read_npy(big, ActiveADError, "a", dtype=np.float64, shape=(2, 3))
    assert got.dtype == np.float64 and got.tolist() == [[0, 1, 2], [3, 4, 5]]
    p = str(tmp_path / "a.npy")
    np.save(p, np.zeros((3, 5), np.float32))
    assert read_npy(p, ActiveADError, "a", dtype=np.float32, shape=(3, None)).shape == (3, 5)
    with pytest.raises(ActiveADError, match=r"has dtype float32, expected float64"):
        read_npy(p, ActiveADError, "a", dtype=np.float64)
    with pytest.raises(ActiveADError, match=r"has shape \(3, 5\), expected \(3, 4\)"):
        read_npy(p, ActiveADError, "a", shape=(3, 4))
    with pytest.raises(ActiveADError, match=r"has shape \(3, 5\), expected \(\*, \*, \*\)"):
        read_npy(p, ActiveADError, "a", shape=(None, None, None))
    with pytest.raises(ActiveADError, match=r"\(60 bytes\), over 59"):
        read_npy(p, ActiveADError, "a", max_bytes=59)


def test_not_a_file(tmp_path):
    with pytest.raises(ManifestError, match=r"missing\.npy: clip embeddings file not found$"):
        read_npy(str(tmp_path / "missing.npy"), ManifestError, "clip embeddings file")
    with pytest.raises(ManifestError, match=r": is a directory, not a clip embeddings file$"):
        read_npy(str(tmp_path), ManifestError, "clip embeddings file")
    fifo = str(tmp_path / "f.npy")
    os.mkfifo(fifo)  # no writer: a blocking open would never return
    with pytest.raises(ManifestError, match=r"f\.npy: is a FIFO, device or socket, not a clip embeddings file$"):
        read_npy(fifo, ManifestError, "clip embeddings file")
