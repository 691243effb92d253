"""Wire messages: every message round-trips; every decoder rejects malformed input by name."""

import msgpack
import numpy as np
import pytest

from fleetmap.transport.codec import DecodeError, decode_varints, encode_varints
from fleetmap.transport.fuzzing import basic_messages, nested, sample_delta
from fleetmap.transport.messages import (
    Ack,
    Clock,
    Command,
    Delta,
    Done,
    Goal,
    MapUpdate,
    Scan,
    Status,
    TickMarker,
)

MESSAGES = basic_messages()  # Clock, Clock, Scan, Command, PoseEstimate, Status, ...


def _equal(a, b):
    assert type(a) is type(b)
    for k, v in a.__dict__.items():
        w = b.__dict__[k]
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(v, w)
        else:
            assert v == w, k


EMPTY_DELTA = sample_delta(
    index=np.zeros(0, np.int64), value=np.zeros(0, np.int8), known=np.zeros(0, bool)
)


@pytest.mark.parametrize(
    "msg", MESSAGES + [sample_delta(), EMPTY_DELTA], ids=lambda m: type(m).__name__
)
def test_every_message_round_trips(msg):
    _equal(msg, type(msg).decode(msg.encode()))


def test_map_update_round_trips():
    d = sample_delta()
    m = MapUpdate(
        5,
        d.i_min,
        d.j_min,
        d.width,
        d.height,
        d.index,
        d.value,
        d.known,
        {"r0": [10, 2, "driving", 4]},
    )
    _equal(m, MapUpdate.decode(m.encode()))


def _raw(msg) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda d: d.update(v=2), "version"),
        (lambda d: d.update(type="pose"), "type"),
        (lambda d: d.pop("seq"), "missing_field"),
        (lambda d: d.update(seq="4"), "field_type"),
        (lambda d: d.update(seq=True), "field_type"),
        (lambda d: d.update(seq=-1), "out_of_range"),
        (lambda d: d.update(pose=[1.0, float("nan"), 0.0]), "non_finite"),
        (lambda d: d.update(pose=[1.0, 2.0]), "field_type"),
        (lambda d: d.update(box=[2**20, 0, 5, 5]), "box_bounds"),
        (lambda d: d.update(box=[0, -(2**20), 5, 5]), "box_bounds"),
        (lambda d: d.update(box=[0, 0, 0, 5]), "box_bounds"),
        (lambda d: d.update(box=[0, 0, 2, 2]), "out_of_range"),  # 4 cells cannot hold n=4 at 23
        (lambda d: d.update(n=5), "varint_length"),
        (lambda d: d.update(cells=d["cells"][:-3]), "zstd"),
        (lambda d: d.update(cells=b"not zstd at all"), "zstd"),
        (lambda d: d.update(sm=4096), "out_of_range"),  # submap ids end at MAX_SUBMAPS
        (lambda d: d.update(sm=-2), "out_of_range"),
        (lambda d: d.update(sm="1"), "field_type"),
        (lambda d: d.update(sp=bytes(25)), "array_length"),  # 24 bytes a pose
        (lambda d: d.update(sp=bytes(24 * 4097)), "array_length"),
        (lambda d: d.update(sp=np.array([0.0, np.nan, 0.0]).tobytes()), "non_finite"),
        (lambda d: d.update(sp=np.array([2e4, 0.0, 0.0]).tobytes()), "out_of_range"),
        (lambda d: d.update(sp=[0.0, 0.0, 0.0]), "field_type"),
    ],
    ids=lambda x: x if isinstance(x, str) else "",
)
def test_delta_decoder_rejects_malformed_input_by_name(mutate, reason):
    d = _raw(sample_delta())
    mutate(d)
    with pytest.raises(DecodeError) as e:
        Delta.decode(_pack(d))
    if reason == "out_of_range":
        assert e.value.reason in ("out_of_range", "index_bounds")
    else:
        assert e.value.reason == reason


def test_delta_indices_outside_their_box_are_rejected():
    with pytest.raises(DecodeError) as e:
        Delta.decode(sample_delta(width=4, height=4, index=np.array([0, 3, 7, 16])).encode())
    assert e.value.reason == "index_bounds"


@pytest.mark.parametrize(
    "decode,payload,reason",
    [
        (Scan.decode, lambda: {**_raw(MESSAGES[2]), "ranges": b"\0" * 10}, "array_length"),
        (Scan.decode, lambda: {**_raw(MESSAGES[2]), "rmax": -1.0}, "out_of_range"),
        (Scan.decode, lambda: {**_raw(MESSAGES[2]), "odom": [0, 0, float("inf")]}, "non_finite"),
        (Goal.decode, lambda: {**_raw(MESSAGES[7]), "x": float("nan")}, "non_finite"),
        (Status.decode, lambda: {**_raw(MESSAGES[5]), "state": "flying"}, "out_of_range"),
        (Ack.decode, lambda: {**_raw(MESSAGES[8]), "seqs": b"\0" * 7}, "array_length"),
        (Clock.decode, lambda: {**_raw(MESSAGES[0]), "sent": {"r0": -1}}, "field_type"),
        (Done.decode, lambda: {**_raw(MESSAGES[9]), "explored": 1}, "field_type"),
        (Command.decode, lambda: [1, 2, 3], "not_a_map"),
    ],
    ids=lambda x: x if isinstance(x, str) else "",
)
def test_other_decoders_reject_malformed_input_by_name(decode, payload, reason):
    with pytest.raises(DecodeError) as e:
        decode(_pack(payload()))
    assert e.value.reason == reason


@pytest.mark.parametrize("decode", [m.decode for m in MESSAGES] + [Delta.decode])
def test_garbage_bytes_are_a_decode_error_not_a_crash(decode):
    for junk in (b"", b"\xc1", b"\x93\x01\x02", bytes(range(256))):
        with pytest.raises(DecodeError):
            decode(junk)


def test_varints_round_trip_at_byte_boundaries():
    values = np.array([0, 1, 127, 128, 16383, 16384, 2**35, 2**42 - 1])
    np.testing.assert_array_equal(decode_varints(encode_varints(values), values.size), values)
    assert len(encode_varints(np.array([127]))) == 1 and len(encode_varints(np.array([128]))) == 2


# --- hostile inputs: bounded before anything is allocated, never a crash -----------------
def test_varint_gaps_that_wrap_int64_are_rejected_though_the_last_index_fits():
    """2^15 gaps of 2^49 - 1 sum past 2^64: in int64 the indices between go negative while
    the last one lands at 1, inside a 256 x 256 box (a check of the last index alone passes
    it, and the merger then writes outside its layer)."""
    from fleetmap.transport.codec import decode_cells

    big = (1 << 49) - 1
    gaps = np.array([(1 << 15) + 1] + [big] * (1 << 15), dtype=np.uint64)
    assert int(np.cumsum(gaps.astype(np.int64))[-1]) == 1  # the wrap the decoder must catch
    n = gaps.size
    raw = (
        encode_varints(gaps)
        + np.zeros(n, np.int8).tobytes()
        + np.packbits(np.ones(n, bool)).tobytes()
    )
    import zstandard

    blob = zstandard.ZstdCompressor().compress(raw)
    with pytest.raises(DecodeError) as e:
        decode_cells(blob, n, 256 * 256)
    assert e.value.reason == "index_bounds"


@pytest.mark.parametrize("declared", [True, False], ids=["size_declared", "size_undeclared"])
def test_a_zstd_bomb_is_refused_before_it_is_inflated(declared):
    """A frame of 64 MB of zeros (kilobytes on the wire) for a 10-cell delta: refused as too
    large whether or not the frame declares its size, without inflating it."""
    import zstandard

    from fleetmap.transport.codec import decode_cells

    zeros = b"\0" * (64 << 20)
    if declared:
        blob = zstandard.ZstdCompressor(write_content_size=True).compress(zeros)
    else:
        c = zstandard.ZstdCompressor(write_content_size=False).compressobj()
        blob = c.compress(zeros) + c.flush()
    assert len(blob) < 100_000
    assert (zstandard.frame_content_size(blob) > 0) == declared
    with pytest.raises(DecodeError) as e:
        decode_cells(blob, 10, 100)
    assert e.value.reason == "zstd_size"


@pytest.mark.parametrize("field", ["v", "type"])
def test_a_field_nested_a_thousand_deep_is_a_decode_error(field):
    body = {"v": 1, "type": "delta", field: nested(1000)}
    with pytest.raises(DecodeError) as e:
        Delta.decode(msgpack.packb(body, use_bin_type=True))
    assert e.value.reason in ("version", "type") and len(str(e.value)) < 300


def test_a_box_larger_than_any_map_is_refused_before_a_layer_is_sized():
    d = sample_delta(
        i_min=-(1 << 20) + 1,
        j_min=-(1 << 20) + 1,
        width=(1 << 21) - 2,
        height=(1 << 21) - 2,
        index=np.array([0]),
        value=np.array([5], np.int8),
        known=np.array([True]),
    )
    with pytest.raises(DecodeError) as e:
        Delta.decode(d.encode())
    assert e.value.reason == "box_bounds"
    Delta.decode(sample_delta(width=8192, height=8192).encode())  # the largest box still passes


def test_a_snapshot_claiming_2_62_chunks_is_refused():
    from fleetmap.transport.messages import SnapshotChunk

    ok = SnapshotChunk(
        TickMarker("r1", 7, 42), 3, Status("r1", 7, "idle", -1), 0, 4, sample_delta()
    )
    assert SnapshotChunk.decode(ok.encode()).chunks == 4
    bad = SnapshotChunk(
        TickMarker("r1", 7, 42), 3, Status("r1", 7, "idle", -1), 0, 1 << 62, sample_delta()
    )
    with pytest.raises(DecodeError) as e:
        SnapshotChunk.decode(bad.encode())
    assert e.value.reason == "out_of_range"


def test_mutated_payloads_raise_nothing_but_decode_errors():
    """3,000 mutations of valid messages of every kind (bit flips, truncations, msgpack type
    bytes, fields swapped for other types, nesting 1,000 deep, zstd frames, huge boxes)
    through every decoder: each input is refused with a DecodeError or decoded into a message
    that keeps its decoder's contract (indices inside the box, declared lengths)."""
    from fleetmap.transport.fuzzing import ALL_DECODERS, campaign

    figures = campaign(3000, seed=7)
    assert set(figures) == set(ALL_DECODERS)
    for name, f in figures.items():
        assert f.other_exceptions == 0, (name, f.examples)
        assert f.contract_broken == 0, (name, f.examples)
        assert f.refused + f.decoded == 3000
    assert sum(f.refused for f in figures.values()) > 0.9 * 3000 * len(figures)
    assert sum(f.decoded for f in figures.values()) > 100  # mutations that stay valid


def test_the_contract_check_sees_an_index_outside_its_box():
    from fleetmap.transport.fuzzing import contract_broken

    assert contract_broken(sample_delta()) == ""
    outside = sample_delta(index=np.array([0, 3, 7, 24]))  # the box holds 6 x 4 cells
    assert contract_broken(outside) == "index outside its box"
    unsorted = sample_delta(index=np.array([0, 7, 3, 23]))
    assert contract_broken(unsorted) == "indices not strictly increasing"
    assert contract_broken(sample_delta(submap=4096)) == "submap id outside the bound"
    far = sample_delta(submap_poses=np.array([[0.0, 2e4, 0.0]]))
    assert contract_broken(far) == "a submap pose non-finite or beyond the bound"
