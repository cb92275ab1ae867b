"""TFRecord framing with both masked CRC-32C checks, without TensorFlow.

A record is ``uint64 length (LE) | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data)``
with ``masked = ((crc >> 15) | (crc << 17)) + 0xa282ead8 mod 2^32`` and crc the CRC-32C (Castagnoli)
(formats.md "v1"). CRC-32C comes from the ``google-crc32c`` wheel (hardware-accelerated C) when it is
installed with its C extension, else from a numpy lane-parallel table CRC (about 100x slower than the
wheel, still ~30 MB/s, where a per-byte Python loop would do ~1 MB/s).

What a problem means for the rest of a file: a bad DATA crc spoils only that record (its length was
trusted, so the next record is still found); a bad LENGTH crc or a truncated record leaves no way to
find the next record, so the rest of the file is unreadable while the records before it still count.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from cola_etl.converters.limits import MAX_DECOMPRESSED_BYTES
from cola_etl.schema.errors import BadInputError

MAX_RECORD_BYTES = MAX_DECOMPRESSED_BYTES

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8
_POLY = 0x82F63B78  # CRC-32C, reflected


# ---------------------------------------------------------------------------------------------- CRC-32C

@cache
def _table() -> np.ndarray:
    reg = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        reg = np.where(reg & 1, (reg >> 1) ^ np.uint32(_POLY), reg >> 1).astype(np.uint32)
    return reg


def _zero_byte_op(x: np.ndarray) -> np.ndarray:
    """The CRC register after one zero byte (linear over GF(2), since the table is)."""
    return _table()[x & 0xFF] ^ (x >> 8)


def _apply(columns: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Multiply the GF(2) 32x32 matrix given by its ``columns`` (images of bit i) with each value of x."""
    bits = ((x[:, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool)
    return np.bitwise_xor.reduce(np.where(bits, columns[None, :], np.uint32(0)), axis=1)


@cache
def _shift_columns(n_bytes: int) -> np.ndarray:
    """Columns of the operator "run the register through n zero bytes", by repeated squaring."""
    unit = np.uint32(1) << np.arange(32, dtype=np.uint32)
    if n_bytes == 0:
        return unit
    if n_bytes == 1:
        return _zero_byte_op(unit)
    half = _shift_columns(n_bytes // 2)
    cols = _apply(half, half)  # half o half
    if n_bytes % 2:
        cols = _zero_byte_op(cols)
    return cols


def _raw_crc_serial(reg: int, data: np.ndarray) -> int:
    table = _table()
    for b in data.tolist():
        reg = int(table[(reg ^ b) & 0xFF]) ^ (reg >> 8)
    return reg


def crc32c_numpy(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C with numpy: 2^k lanes run the table CRC side by side, then combine by GF(2) shifts."""
    buf = np.frombuffer(data, dtype=np.uint8)
    n = buf.size
    lanes = 1 if n < 256 else 1 << min(12, int(np.log2(n // 64)))
    if lanes == 1:
        return _raw_crc_serial(0xFFFFFFFF, buf) ^ 0xFFFFFFFF
    length = n // lanes
    main = buf[: lanes * length].reshape(lanes, length)
    table = _table()
    reg = np.zeros(lanes, dtype=np.uint32)
    for j in range(length):  # a loop over byte positions, each step vectorised over every lane
        reg = table[(reg ^ main[:, j]) & 0xFF] ^ (reg >> 8)
    span = length
    while reg.size > 1:  # tree: raw(A || B) = shift(raw(A), len(B)) ^ raw(B)
        reg = _apply(_shift_columns(span), reg[0::2]) ^ reg[1::2]
        span *= 2
    raw = _raw_crc_serial(int(reg[0]), buf[lanes * length:])
    # The init value 0xFFFFFFFF contributes shift(init, n); raw was computed from a zero register.
    init = int(_apply(_shift_columns(n), np.array([0xFFFFFFFF], dtype=np.uint32))[0])
    return (raw ^ init) ^ 0xFFFFFFFF


def _wheel_crc():
    try:
        import google_crc32c
    except ImportError:
        return None
    if getattr(google_crc32c, "implementation", "python") != "c":
        return None  # its pure-Python fallback is slower than the numpy one
    return google_crc32c.value


_WHEEL = _wheel_crc()


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of ``data``."""
    if _WHEEL is not None:
        return int(_WHEEL(bytes(data) if isinstance(data, memoryview) else data))
    return crc32c_numpy(data)


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
    """One TFRecord record around ``data`` (the writer side of ``iter_records``)."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + data + struct.pack("<I", masked_crc32c(data))


# ------------------------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class RecordProblem:
    """A record that could not be read; ``fatal`` means the rest of the file is unreadable too."""

    index: int
    offset: int
    problem: str
    fatal: bool

    def error(self, path: str | Path) -> BadInputError:
        where = f"TFRecord record {self.index} (byte offset {self.offset})"
        return BadInputError(path, f"{where}: {self.problem}")


def read_one(f, size: int, index: int, offset: int) -> tuple[int, bytes | RecordProblem]:
    """``(data length, data or what is wrong)`` for the record at ``offset`` (the file positioned there)."""
    length = _read_header(f, size, index, offset)
    if isinstance(length, RecordProblem):
        return 0, length
    data = f.read(length)
    footer = f.read(_FOOTER.size)
    if len(data) < length or len(footer) < _FOOTER.size:
        return 0, RecordProblem(index, offset, "truncated data", True)
    if masked_crc32c(data) != _FOOTER.unpack(footer)[0]:
        return length, RecordProblem(index, offset, "data CRC mismatch (corrupt record)", False)
    return length, data


def iter_records(path: str | Path) -> Iterator[tuple[int, int, bytes | RecordProblem]]:
    """``(index, byte offset, data or RecordProblem)`` for each record; stops after a fatal problem."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        index, offset = 0, 0
        while offset < size:
            f.seek(offset)
            length, got = read_one(f, size, index, offset)
            yield index, offset, got
            if isinstance(got, RecordProblem) and got.fatal:
                return
            offset += _HEADER.size + length + _FOOTER.size
            index += 1


def _read_header(f, size: int, index: int, offset: int) -> int | RecordProblem:
    """The data length of the record at ``offset`` (length CRC checked, the data not read)."""
    header = f.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return RecordProblem(index, offset, f"truncated header ({len(header)} of 12 bytes)", True)
    length, length_crc = _HEADER.unpack(header)
    if masked_crc32c(header[:8]) != length_crc:
        return RecordProblem(index, offset, "length CRC mismatch (corrupt framing)", True)
    if length > MAX_RECORD_BYTES:  # a Frame with its camera images is ~10-30 MB
        return RecordProblem(index, offset, f"declares {length} data bytes, more than one frame holds "
                             f"({MAX_RECORD_BYTES})", True)
    available = size - offset - _HEADER.size - _FOOTER.size
    if length > available:
        return RecordProblem(index, offset, f"truncated: {length} data bytes declared, "
                             f"{max(available, 0)} present", True)
    return length


def iter_record_spans(f, size: int) -> Iterator[tuple[int, int, int | RecordProblem]]:
    """``(index, offset, data length or RecordProblem)`` from the framing alone: only the 12-byte
    headers are read (data CRCs are left to ``read_record``); stops after a fatal problem. After each
    yield the caller may move ``f`` (e.g. to walk the record's data at ``offset + 12``)."""
    index, offset = 0, 0
    while offset < size:
        f.seek(offset)
        got = _read_header(f, size, index, offset)
        yield index, offset, got
        if isinstance(got, RecordProblem):
            return
        offset += _HEADER.size + got + _FOOTER.size
        index += 1


def read_record(path: str | Path, offset: int, index: int) -> bytes:
    """The data of the record at ``offset``, both CRCs checked; BadInputError naming file and record."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(offset)
        _, got = read_one(f, size, index, offset)
    if isinstance(got, RecordProblem):
        raise got.error(path)
    return got
