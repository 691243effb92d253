"""Mutated wire messages and the contract a decoder keeps on them: every input is decoded or
refused with a DecodeError, and what is decoded can be applied without further checks (cell
indices strictly increasing inside their box, arrays of the declared length, bounded sizes).

The suite runs a few thousand inputs (tests/test_messages.py); the campaign runs 100,000 per
decoder: `python -m fleetmap.experiments.studies.decoder_campaign`.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field

import msgpack
import numpy as np
import zstandard

from fleetmap.transport.codec import DecodeError
from fleetmap.transport.encodings import ENCODINGS
from fleetmap.transport.messages import (
    DECODERS,
    LATTICE_LIMIT,
    MAX_BEAMS,
    MAX_BOX_CELLS,
    MAX_POSE_M,
    MAX_SNAPSHOT_CHUNKS,
    MAX_SUBMAPS,
    Ack,
    Clock,
    Command,
    Control,
    Delta,
    Done,
    Entry,
    EntryAsk,
    ForwardedScan,
    Goal,
    LinkState,
    MapUpdate,
    PoseEstimate,
    ResumeChunk,
    Scan,
    SnapshotChunk,
    Status,
    TickMarker,
)

ALL_DECODERS = {
    **DECODERS,
    "snapshot": SnapshotChunk.decode,
    "fscan": ForwardedScan.decode,
    "enter_ask": EntryAsk.decode,
    "entry": Entry.decode,
    "resume": ResumeChunk.decode,
}


def nested(depth: int) -> object:
    """A list nested depth deep (a decoder that recurses on it would overflow the stack)."""
    v: object = 1
    for _ in range(depth):
        v = [v]
    return v


def sample_delta(encoding: str = "sparse-z", **fields) -> Delta:
    base = dict(
        robot="r1",
        seq=4,
        tick=30,
        pose=(1.0, -2.0, 0.5),
        i_min=-10,
        j_min=5,
        width=6,
        height=4,
        index=np.array([0, 3, 7, 23]),
        value=np.array([-64, 27, 112, -13], np.int8),
        known=np.array([True, True, False, True]),
        encoding=encoding,
    )
    base.update(fields)
    if ENCODINGS[base["encoding"]].layout == "dense":  # a dense delta holds its whole box
        n = base["width"] * base["height"]
        value = np.zeros(n, np.int8)
        known = np.zeros(n, bool)
        value[base["index"]] = base["value"]
        known[base["index"]] = base["known"]
        base.update(index=np.arange(n), value=value, known=known)
    return Delta(**base)


def basic_messages() -> list:
    """One valid message of each fixed-size kind (two clocks)."""
    return [
        Clock(3, 0.3, {"r0": 2}, False, ""),
        Clock(9, 0.9, {}, True, "explored"),
        Scan(
            "r0",
            2,
            np.linspace(0.2, 9.9, 360).astype(np.float32),
            -math.pi,
            0.01745,
            10.0,
            (1.0, 2.0, -0.3),
        ),
        Command("r2", 5, 0.4, -1.2),
        PoseEstimate("r0", 7, (0.1, 0.2, 0.3), ((1.5, -2.0), (4.25, 0.5))),
        Status("r0", 7, "blocked", 3),
        TickMarker("r0", 7, 42),
        Goal("r1", 8, 2, 3.5, -1.25),
        Ack("r1", 8, np.array([0, 1, 5])),
        Done(8, {"r0": 3, "r1": 0}, True),
        Control(True),
    ]


def sample_messages() -> list:
    """Valid messages of every kind the wire carries, deltas in every map encoding."""
    deltas = [sample_delta(e) for e in ("full", "full-z", "patch", "sparse", "sparse-z")]
    poses = np.array([[0.0, 0.0, 0.0], [3.5, -1.25, 0.75]])
    deltas.append(sample_delta(submap=1, submap_poses=poses))  # a submap, with the poses
    return [
        *basic_messages(),
        ForwardedScan(
            "r0",
            2,
            (1.0, 2.0, -0.25),
            np.arange(100, 460, dtype=np.uint16) * 10,
            -math.pi,
            0.01745,
            10.0,
        ),
        LinkState("r0", 4, True, 12.5),
        MapUpdate(
            10,
            -3,
            -2,
            5,
            4,
            np.array([0, 4, 19]),
            np.array([-20, 0, 90], np.int8),
            np.array([True, False, True]),
            {"r0": [10, 20, "driving", 9]},
        ),
        SnapshotChunk(TickMarker("r1", 7, 42), 3, Status("r1", 7, "idle", -1), 0, 4, deltas[-1]),
        EntryAsk("r1", 120),
        Entry("r1", 900, (0.5, -1.0, 0.25)),
        Entry("r3", 1200),
        ResumeChunk("r1", (2.0, 1.0, -0.5), 595, 61, 300, 120, 1, 3, deltas[-1]),
        *deltas,
    ]


class Mutator:
    """Seeded mutations of valid payloads: bit flips, truncations, msgpack type bytes that
    declare huge sizes, and fields swapped for values of other types, nested 1,000 deep, huge
    strings or zstd frames."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)
        self.odd_values = [
            None,
            True,
            -1,
            2**63 - 1,
            -(2**63),
            1.5e308,
            float("nan"),
            "x" * 5,
            [1, 2],
            {"a": 1},
            b"\0" * 3,
            nested(1000),
            "y" * 100_000,
            zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * 100_000),
            [2**21 - 1, 2**21 - 1, 2**21 - 1, 2**21 - 1],
            [0, 0, 8000, 8000],
            2**62,
        ]

    def __call__(self, payload: bytes) -> bytes:
        rng = self.rng
        b = bytearray(payload)
        kind = rng.randrange(4)
        if kind == 0:
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif kind == 1:
            b = b[: rng.randrange(len(b))]
        elif kind == 2:
            b[rng.randrange(len(b))] = rng.choice([0xC0, 0xC1, 0xCF, 0xD3, 0xDC, 0xDD, 0xDF, 0xFF])
        else:
            d = msgpack.unpackb(bytes(b), raw=False)
            d[rng.choice(list(d))] = rng.choice(self.odd_values)
            b = bytearray(msgpack.packb(d, use_bin_type=True))
        return bytes(b)


def _cells_broken(
    index: np.ndarray,
    value: np.ndarray,
    known: np.ndarray,
    width: int,
    height: int,
    i_min: int,
    j_min: int,
) -> str:
    if width * height > MAX_BOX_CELLS or max(abs(i_min), abs(j_min)) > LATTICE_LIMIT:
        return "box beyond the bounds"
    n = index.shape[0]
    if value.shape != (n,) or known.shape != (n,):
        return "arrays of other lengths"
    if n and (index[0] < 0 or index[-1] >= width * height):
        return "index outside its box"
    if n > 1 and not np.all(np.diff(index) > 0):
        return "indices not strictly increasing"
    return ""


def contract_broken(message: object) -> str:
    """Why a decoded message breaks its decoder's contract, or "" if it keeps it."""
    if isinstance(message, SnapshotChunk | ResumeChunk):
        if not 0 <= message.chunk < message.chunks <= MAX_SNAPSHOT_CHUNKS:
            return "chunk outside its count"
        return contract_broken(message.delta)
    if isinstance(message, Delta) and (broken := _submaps_broken(message)):
        return broken
    if isinstance(message, Delta | MapUpdate):
        return _cells_broken(
            message.index,
            message.value,
            message.known,
            message.width,
            message.height,
            message.i_min,
            message.j_min,
        )
    if isinstance(message, Scan | ForwardedScan):
        ranges = message.ranges_m if isinstance(message, Scan) else message.ranges_mm
        if ranges.shape[0] > MAX_BEAMS:
            return "more beams than the bound"
    return ""


def _submaps_broken(d: Delta) -> str:
    """Why a delta's submap id or poses break the bounds, or ""."""
    if not -1 <= d.submap < MAX_SUBMAPS:
        return "submap id outside the bound"
    poses = d.submap_poses
    if poses is None:
        return ""
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] > MAX_SUBMAPS:
        return "submap poses not (n <= MAX_SUBMAPS, 3)"
    if not np.isfinite(poses).all() or np.abs(poses[:, :2]).max(initial=0.0) > MAX_POSE_M:
        return "a submap pose non-finite or beyond the bound"
    return ""


@dataclass
class DecoderFigures:
    """What one decoder did with a campaign's inputs."""

    inputs: int = 0
    decoded: int = 0
    refused: int = 0
    other_exceptions: int = 0
    contract_broken: int = 0
    max_decode_ms: float = 0.0
    examples: list[str] = field(default_factory=list)  # the first few failures, in short

    def note(self, what: str) -> None:
        if len(self.examples) < 5:
            self.examples.append(what[:200])


def campaign(
    inputs_per_decoder: int, seed: int = 1, decoders: dict | None = None
) -> dict[str, DecoderFigures]:
    """Run every decoder on inputs_per_decoder mutated valid messages."""
    decoders = ALL_DECODERS if decoders is None else decoders
    mutate = Mutator(seed)
    samples = [m.encode() for m in sample_messages()]
    figures = {name: DecoderFigures() for name in decoders}
    for _ in range(inputs_per_decoder):
        payload = mutate(mutate.rng.choice(samples))
        for name, decode in decoders.items():
            f = figures[name]
            f.inputs += 1
            t0 = time.perf_counter()
            try:
                message = decode(payload)
            except DecodeError:
                f.refused += 1
            except Exception as e:  # the defect this campaign looks for
                f.other_exceptions += 1
                f.note(f"{type(e).__name__}: {e}")
            else:
                f.decoded += 1
                broken = contract_broken(message)
                if broken:
                    f.contract_broken += 1
                    f.note(broken)
            f.max_decode_ms = max(f.max_decode_ms, (time.perf_counter() - t0) * 1e3)
    return figures
