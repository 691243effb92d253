"""Compact coding of cell patches: delta-coded indices as LEB128 varints, int8 values and
packed known flags, zstd-compressed together."""

from __future__ import annotations

import numpy as np
import zstandard

MAX_VARINT_BYTES = 7  # indices inside a box of at most 2^21 x 2^21 cells
_ZSTD_LEVEL = 3


class DecodeError(ValueError):
    """A malformed payload; .reason is a short stable name used to count drops."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode_varints(values: np.ndarray) -> bytes:
    """LEB128 varints of non-negative integers < 2^49."""
    v = np.asarray(values, dtype=np.uint64)
    if v.size == 0:
        return b""
    nbytes = np.ones(v.size, dtype=np.int64)
    for k in range(1, MAX_VARINT_BYTES):
        nbytes += v >= np.uint64(1 << (7 * k))
    if int(nbytes.max()) > MAX_VARINT_BYTES:
        raise ValueError("varint value too large")
    starts = np.cumsum(nbytes) - nbytes
    out = np.empty(int(nbytes.sum()), dtype=np.uint8)
    for k in range(int(nbytes.max())):
        sel = nbytes > k
        byte = (v[sel] >> np.uint64(7 * k)) & np.uint64(0x7F)
        cont = np.where(nbytes[sel] > k + 1, 0x80, 0).astype(np.uint64)
        out[starts[sel] + k] = (byte | cont).astype(np.uint8)
    return out.tobytes()


def decode_varints(buf: bytes, count: int) -> np.ndarray:
    """Inverse of encode_varints; exactly count values must fill buf. Returns int64."""
    b = np.frombuffer(buf, dtype=np.uint8)
    if count == 0:
        if b.size:
            raise DecodeError("varint_length", f"{b.size} bytes for 0 values")
        return np.zeros(0, dtype=np.int64)
    term = (b & 0x80) == 0
    if int(term.sum()) != count or b.size == 0 or not term[-1]:
        raise DecodeError("varint_length", f"{int(term.sum())} values in buffer, expected {count}")
    ends = np.flatnonzero(term)
    starts = np.concatenate([[0], ends[:-1] + 1])
    lengths = ends - starts + 1
    if int(lengths.max()) > MAX_VARINT_BYTES:
        raise DecodeError("varint_overflow", f"a varint of {int(lengths.max())} bytes")
    value_of_byte = np.repeat(np.arange(count), lengths)
    pos = np.arange(b.size) - starts[value_of_byte]
    parts = (b & 0x7F).astype(np.int64) << (7 * pos)
    return np.bincount(value_of_byte, weights=parts, minlength=count).astype(np.int64)


def encode_cells(index: np.ndarray, value: np.ndarray, known: np.ndarray) -> bytes:
    """zstd(varint gaps of sorted indices || int8 values || packed known bits)."""
    if index.size and np.any(np.diff(index) <= 0):
        raise ValueError("cell indices must be strictly increasing")
    gaps = np.diff(np.asarray(index, dtype=np.int64), prepend=0)
    raw = (encode_varints(gaps) + np.asarray(value, dtype=np.int8).tobytes()
           + np.packbits(np.asarray(known, dtype=bool)).tobytes())
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(raw)


def decode_cells(blob: bytes, count: int, box_cells: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of encode_cells, validating every length and bound.

    Returns (index int64, value int8, known bool), index strictly increasing in [0, box_cells).
    """
    if count < 0 or count > box_cells:
        raise DecodeError("cell_count", f"{count} cells in a box of {box_cells}")
    limit = count * (MAX_VARINT_BYTES + 1) + (count + 7) // 8 + 16
    try:
        raw = zstandard.ZstdDecompressor().decompress(blob, max_output_size=limit)
    except zstandard.ZstdError as e:
        raise DecodeError("zstd", str(e)) from e
    tail = count + (count + 7) // 8
    if len(raw) < tail:
        raise DecodeError("truncated", f"{len(raw)} bytes, need at least {tail}")
    gaps = decode_varints(raw[:len(raw) - tail], count)
    index = np.cumsum(gaps)
    if count and (np.any(gaps[1:] <= 0) or index[-1] >= box_cells):
        raise DecodeError("index_bounds", "indices not increasing or outside the box")
    vstart = len(raw) - tail
    value = np.frombuffer(raw, dtype=np.int8, count=count, offset=vstart).copy()
    bits = np.frombuffer(raw, dtype=np.uint8, offset=vstart + count)
    known = np.unpackbits(bits, count=count).astype(bool)
    return index, value, known
