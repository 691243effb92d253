"""Coding of cell patches on the wire.

sparse (the default, compressed): delta-coded indices as LEB128 varints, values and packed
known flags, zstd-compressed together; sparse raw: uint32 indices, values, known bits, as they
are. dense: every cell of a box, values and known bits (optionally zstd), as ROS
OccupancyGrid / OccupancyGridUpdate messages carry them.
"""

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


def decompress_bounded(blob: bytes, limit: int) -> bytes:
    """A zstd frame's content, refused (DecodeError) when it is or declares more than limit
    bytes. python-zstandard's max_output_size bounds only frames that do not declare their
    size, so a declared size is checked first and an undeclared one is read as a stream of at
    most limit + 1 bytes."""
    try:
        declared = zstandard.frame_content_size(blob)
    except zstandard.ZstdError as e:
        raise DecodeError("zstd", str(e)) from e
    if declared > limit:
        raise DecodeError("zstd_size", f"frame declares {declared} bytes, at most {limit}")
    try:
        if declared >= 0:
            return zstandard.ZstdDecompressor().decompress(blob, max_output_size=limit)
        with zstandard.ZstdDecompressor().stream_reader(blob) as reader:
            raw = reader.read(limit + 1)
    except zstandard.ZstdError as e:
        raise DecodeError("zstd", str(e)) from e
    if len(raw) > limit:
        raise DecodeError("zstd_size", f"frame holds more than {limit} bytes")
    return raw


VALUE_DTYPES = {"i1": np.dtype("<i1"), "i2": np.dtype("<i2")}  # wire names of value dtypes


LAYOUTS = ("sparse", "dense")


def encode_cells(
    index: np.ndarray,
    value: np.ndarray,
    known: np.ndarray,
    value_type: str = "i1",
    misses: np.ndarray | None = None,
    layout: str = "sparse",
    compress: bool = True,
) -> bytes:
    """[zstd](indices || values || [int16 misses] || packed known bits).

    value_type: "i1" (int8, lossless for log-odds and HIMM) or "i2" (int16, counting models).
    layout "sparse": indices as varint gaps (compressed) or uint32 (raw); "dense": no indices,
    index must be every cell of the box, 0..N-1.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if index.size and np.any(np.diff(index) <= 0):
        raise ValueError("cell indices must be strictly increasing")
    if layout == "dense" and index.size and index[-1] != index.size - 1:
        raise ValueError("a dense patch holds every cell of its box")
    dtype = VALUE_DTYPES[value_type]
    info = np.iinfo(dtype)
    v = np.asarray(value)
    if v.size and (v.min() < info.min or v.max() > info.max):
        raise ValueError(f"cell values outside {value_type}: {v.min()}..{v.max()}")
    raw = b""
    if layout == "sparse":
        idx = np.asarray(index, dtype=np.int64)
        raw = encode_varints(np.diff(idx, prepend=0)) if compress else idx.astype("<u4").tobytes()
    raw += v.astype(dtype).tobytes()
    if misses is not None:
        raw += np.asarray(misses).astype("<i2").tobytes()
    raw += np.packbits(np.asarray(known, dtype=bool)).tobytes()
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(raw) if compress else raw


def decode_cells(
    blob: bytes,
    count: int,
    box_cells: int,
    value_type: str = "i1",
    with_misses: bool = False,
    layout: str = "sparse",
    compressed: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Inverse of encode_cells, validating every length and bound.

    Returns (index int64, value, known bool, misses int16 or None), index strictly increasing
    in [0, box_cells).
    """
    if value_type not in VALUE_DTYPES:
        raise DecodeError("value_type", f"unknown value type {value_type!r}")
    if layout not in LAYOUTS:
        raise DecodeError("layout", f"unknown layout {layout!r}")
    if count < 0 or count > box_cells or (layout == "dense" and count != box_cells):
        raise DecodeError("cell_count", f"{count} cells in a {layout} box of {box_cells}")
    width = VALUE_DTYPES[value_type].itemsize + (2 if with_misses else 0)
    tail = count * width + (count + 7) // 8
    index_bytes = {"dense": 0, "sparse": count * (MAX_VARINT_BYTES if compressed else 4)}
    limit = index_bytes[layout] + tail + 16
    if compressed:
        raw = decompress_bounded(blob, limit)
    else:
        raw = bytes(blob)
    if len(raw) < tail:
        raise DecodeError("truncated", f"{len(raw)} bytes, need at least {tail}")
    if layout == "dense":
        if len(raw) != tail:
            raise DecodeError("length", f"{len(raw)} bytes for a dense box of {count} cells")
        index = np.arange(count, dtype=np.int64)
    elif compressed:
        gaps = decode_varints(raw[: len(raw) - tail], count)
        # Every gap inside the box before they are summed: gaps that wrap int64 would sum to
        # indices that pass a check of the last one alone.
        if count and (int(gaps.max()) >= box_cells or np.any(gaps[1:] <= 0)):
            raise DecodeError("index_bounds", "indices not increasing or outside the box")
        index = np.cumsum(gaps)
        if count and index[-1] >= box_cells:
            raise DecodeError("index_bounds", "indices not increasing or outside the box")
    else:
        if len(raw) != 4 * count + tail:
            raise DecodeError("length", f"{len(raw)} bytes for {count} raw sparse cells")
        index = np.frombuffer(raw, dtype="<u4", count=count).astype(np.int64)
        if count and (np.any(np.diff(index) <= 0) or index[-1] >= box_cells):
            raise DecodeError("index_bounds", "indices not increasing or outside the box")
    at = len(raw) - tail
    dtype = VALUE_DTYPES[value_type]
    value = np.frombuffer(raw, dtype=dtype, count=count, offset=at).copy()
    at += count * dtype.itemsize
    misses = None
    if with_misses:
        misses = np.frombuffer(raw, dtype="<i2", count=count, offset=at).astype(np.int16)
        at += 2 * count
    bits = np.frombuffer(raw, dtype=np.uint8, offset=at)
    known = np.unpackbits(bits, count=count).astype(bool)
    return index, value, known, misses
