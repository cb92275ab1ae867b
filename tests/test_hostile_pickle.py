"""PandaSet pickles built only from allow-listed globals that steer numpy into memory (issue 15 item 1).

The attack: a ``numpy.dtype`` pickled with its flags zeroed makes an OBJECT dtype look like plain bytes;
``_reconstruct`` + ``ndarray.__setstate__`` then rebuilds an object array whose "pointers" are bytes the
file chose. Before the fix, ``convert pandaset`` died with SIGSEGV (exit 139). Each variant below must be
a BadInputError naming the file, and the CLI run (in a subprocess, so a crash cannot take pytest down)
must exit with a message, not a signal.
"""

from __future__ import annotations

import gzip
import io
import os
import pickle
import struct
import subprocess
import sys

import numpy as np
import pytest

from cola_etl.converters import pandaset
from cola_etl.converters.base import ConvertOptions
from cola_etl.converters.safe_pickle import dumps_legacy, load_dataframe
from cola_etl.pipeline.native import pandaset as native_pandaset
from cola_etl.schema.errors import BadInputError
from tests.test_pandaset import simulated_scan

pd = pytest.importorskip("pandas")
from numpy._core.multiarray import _reconstruct  # noqa: E402 - after the pandas skip, like the reader


class _Dtype:
    """Pickles as ``numpy.dtype(spec)`` with the given BUILD state (flags as the file likes)."""

    def __init__(self, spec, state):
        self.spec, self.state = spec, state

    def __reduce__(self):
        return np.dtype, (self.spec, False, True), self.state


FLAGS_ZEROED_OBJECT = _Dtype("O8", (3, "|", None, None, None, -1, -1, 0))
HONEST_OBJECT = _Dtype("O8", (3, "|", None, None, None, -1, -1, 63))


class _Array:
    """Pickles as ``_reconstruct(ndarray, (0,), b'b')`` + BUILD (1, shape, dtype, False, data)."""

    def __init__(self, shape, dtype, data):
        self.state = (1, shape, dtype, False, data)

    def __reduce__(self):
        return _reconstruct, (np.ndarray, (0,), b"b"), self.state


class _Call:
    """Pickles as ``func(*args)``."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


class _SwapObjectBlocks(pickle.Pickler):
    """Pickles a DataFrame with every 2-D object block replaced by ``make(block)``."""

    def __init__(self, buffer, protocol, make):
        super().__init__(buffer, protocol=protocol)
        self.make = make

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray) and obj.dtype == object and obj.ndim == 2:
            return self.make(obj).__reduce__()
        return NotImplemented


def _frame_with_object_block(n=4):
    # every lidar column in one object block: the reader's to_numpy() walks the forged "pointers"
    return pd.DataFrame({c: np.zeros(n) for c in "xyzitd"}).astype(object)


def _attack_blob(protocol, make, n=4):
    buffer = io.BytesIO()
    _SwapObjectBlocks(buffer, protocol, make).dump(_frame_with_object_block(n))
    return gzip.compress(buffer.getvalue())


def flags_zeroed(block):  # the reported attack
    return _Array(block.shape, FLAGS_ZEROED_OBJECT, b"\x41" * (8 * block.size))


def honest_object_dtype_raw_bytes(block):  # a genuine object dtype fed bytes instead of a list
    return _Array(block.shape, HONEST_OBJECT, b"\x41" * (8 * block.size))


def frombuffer_object(block):  # protocol-5 style reconstruction with an object dtype
    from numpy._core.numeric import _frombuffer

    return _Call(_frombuffer, b"\x41" * (8 * block.size), FLAGS_ZEROED_OBJECT, block.shape, "C")


def ndarray_constructor(block):  # ndarray(shape, dtype, buffer): no _reconstruct at all
    return _Call(np.ndarray, block.shape, FLAGS_ZEROED_OBJECT, b"\x41" * (8 * block.size))


def short_data(block):  # a float block whose bytes do not cover its shape (read past the buffer)
    return _Array(block.shape, _Dtype("f8", (3, "<", None, None, None, -1, -1, 0)), b"\x00" * 8)


def huge_shape_zero_width(block):  # 10^18 elements of a zero-width dtype: no bytes, endless loops
    return _Array((10**9, 10**9), _Dtype("S0", (3, "|", None, None, None, 0, 1, 0)), b"")


def structured_dtype(block):  # a dtype with fields smuggles an object field inside a record
    return _Array(block.shape, _Dtype("V16", (3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 16, 8, 63)),
                  b"\x41" * (16 * block.size))


ATTACKS = [flags_zeroed, honest_object_dtype_raw_bytes, frombuffer_object, ndarray_constructor, short_data,
           huge_shape_zero_width, structured_dtype]


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
@pytest.mark.parametrize("make", ATTACKS, ids=lambda f: f.__name__)
def test_numpy_steering_pickles_are_bad_input(tmp_path, protocol, make):
    path = tmp_path / "00.pkl.gz"
    path.write_bytes(_attack_blob(protocol, make))
    with pytest.raises(BadInputError) as err:
        load_dataframe(path)
    assert str(path) in str(err.value)


def test_a_state_set_twice_is_refused(tmp_path):
    # One array BUILT, then re-BUILT through its memo entry: it could reshape an array pandas already holds.
    good = pickle.dumps(np.zeros(3), protocol=2)
    ops = good[:-1]  # drop STOP: the built array is on the stack
    again = pickle.dumps((1, (1000,), np.dtype("f8"), False, b"\x00" * 8000), protocol=2)[2:-1]
    path = tmp_path / "twice.pkl"
    path.write_bytes(ops + again + pickle.BUILD + pickle.STOP)
    with pytest.raises(BadInputError, match="sets it twice|did not just create"):
        load_dataframe(path)


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_legitimate_frames_of_every_protocol_still_load(tmp_path, protocol):
    frame = pd.DataFrame({"x": np.arange(5.0), "d": np.arange(5) % 2, "s": np.array([b"ab"] * 5, "S2"),
                          "u": np.array(["é"] * 5, "U1")}, columns=pd.Index(["x", "d", "s", "u"], dtype=object))
    for blob in (pickle.dumps(frame, protocol=protocol), dumps_legacy(frame, protocol)):
        path = tmp_path / "f.pkl.gz"
        path.write_bytes(gzip.compress(blob))
        got = load_dataframe(path)
        assert got["x"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
        assert got["d"].tolist() == [0, 1, 0, 1, 0]
        assert got.columns.tolist() == ["x", "d", "s", "u"]


def test_a_gzip_bomb_is_refused_before_it_is_inflated(tmp_path):
    path = tmp_path / "00.pkl.gz"
    path.write_bytes(gzip.compress(b"\x00" * (300 * 1024 * 1024), compresslevel=1))  # ~300 KB on disk
    with pytest.raises(BadInputError, match="inflates past"):
        load_dataframe(path)


def _tree_with_attack(tmp_path):
    root = tmp_path / "pandaset"
    rng = np.random.default_rng(4)
    native_pandaset.write(root, [simulated_scan("001", f, rng, n64=50, ngt=10) for f in (0, 1)])
    bad = root / "001" / "lidar" / "01.pkl.gz"
    bad.write_bytes(_attack_blob(5, flags_zeroed, n=60))  # only globals the old allow-list held
    assert [r.frame for r in pandaset.discover(root, ConvertOptions())] == [0, 1]
    return root, bad


def _convert(root, out, *extra):
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    return subprocess.run([sys.executable, "-m", "cola_etl.pipeline.cli", "convert", "pandaset", "--src",
                           str(root), "--out", str(out), *extra], capture_output=True, text=True, env=env,
                          timeout=300)


def test_convert_of_the_attack_exits_with_a_message_not_a_signal(tmp_path):
    root, bad = _tree_with_attack(tmp_path)
    run = _convert(root, tmp_path / "out")
    assert run.returncode == 1, (run.returncode, run.stderr[-2000:])  # 139 (SIGSEGV) before the fix
    assert "01.pkl.gz" in run.stderr and "dtype" in run.stderr
    assert "Traceback" not in run.stderr and "Fatal Python error" not in run.stderr
    # and under --on-bad-scan skip the good frame converts, the bad one is listed by name
    run = _convert(root, tmp_path / "out2", "--on-bad-scan", "skip", "--report", str(tmp_path / "r.json"))
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    report = (tmp_path / "r.json").read_text()
    assert "01.pkl.gz" in report


def test_a_declared_huge_bytearray_is_refused_before_allocation(tmp_path):
    # BYTEARRAY8 with a 2^40 length: the stock unpickler allocates it before reading (fuzz suite finding)
    path = tmp_path / "00.pkl"
    path.write_bytes(b"\x80\x05" + pickle.BYTEARRAY8 + struct.pack("<Q", 2**40) + b"abc" + pickle.STOP)
    with pytest.raises(BadInputError, match="declares a 1099511627776-byte bytearray"):
        load_dataframe(path)
