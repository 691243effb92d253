"""Wire messages: msgpack maps with schema version "v", arrays as raw little-endian bytes.

Every decode validates version, field types, array lengths, lattice bounds and finite poses and
raises DecodeError with a short reason, which receivers count and log (never a crash).
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass, field

import msgpack
import numpy as np
import zstandard

from fleetmap.transport.codec import DecodeError, decode_cells, decompress_bounded, encode_cells
from fleetmap.transport.encodings import DEFAULT_ENCODING, ENCODINGS, encoding

VERSION = 1
LATTICE_LIMIT = 2**20
# Cells a delta's or map update's box may span (8192 x 8192: 410 m square at 5 cm), so a
# receiver never sizes its layer to a box a message merely claims.
MAX_BOX_CELLS = 2**26
MAX_BEAMS = 100_000
MAX_SNAPSHOT_CHUNKS = 2**16  # of at most 100,000 cells each
MAX_SIGHTINGS = 64  # teammates a pose estimate may say its scan saw
# Submaps a robot may send (ids 0..MAX_SUBMAPS-1): 40 km of path at 10 m per submap.
MAX_SUBMAPS = 4096
MAX_POSE_M = 1e4  # a submap pose further than this from the robot's start is refused
# Values shown in errors are cut short: a field nested 1,000 deep would make repr() recurse
# past Python's limit, and one of megabytes would fill the log.
_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxstring, _SHOWN.maxother, _SHOWN.maxlist, _SHOWN.maxdict = 2, 40, 40, 4, 4
MAX_VALUE_STEP = 64  # coarsest quantization of transmitted cell values
STATES = ("idle", "driving", "blocked", "unreachable", "reached")

Pose = tuple[float, float, float]


def _shown(v: object) -> str:
    """repr(v), bounded in depth and length."""
    return _SHOWN.repr(v)


def _unpack(payload: bytes, kind: str) -> dict:
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as e:
        raise DecodeError("msgpack", f"{kind}: {e}") from e
    if not isinstance(d, dict):
        raise DecodeError("not_a_map", f"{kind}: payload is {type(d).__name__}")
    if d.get("v") != VERSION:
        raise DecodeError("version", f"{kind}: version {_shown(d.get('v'))}, expected {VERSION}")
    if d.get("type") != kind:
        raise DecodeError("type", f"expected a {kind} message, got {_shown(d.get('type'))}")
    return d


def _get(d: dict, key: str, types: type | tuple, kind: str):
    if key not in d:
        raise DecodeError("missing_field", f"{kind}.{key}")
    v = d[key]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise DecodeError("field_type", f"{kind}.{key} is bool")
    if not isinstance(v, types):
        raise DecodeError("field_type", f"{kind}.{key} is {type(v).__name__}")
    return v


def _int(d: dict, key: str, kind: str, lo: int = 0, hi: int = 2**62) -> int:
    v = _get(d, key, int, kind)
    if not lo <= v <= hi:
        raise DecodeError("out_of_range", f"{kind}.{key} = {v} not in [{lo}, {hi}]")
    return v


def _float(d: dict, key: str, kind: str) -> float:
    v = float(_get(d, key, (int, float), kind))
    if not math.isfinite(v):
        raise DecodeError("non_finite", f"{kind}.{key} = {v}")
    return v


def _no_return(d: dict, kind: str) -> float | None:
    """The optional "nr" field: how far a no-return beam (+inf) clears [m]."""
    if "nr" not in d:
        return None
    v = _float(d, "nr", kind)
    if v < 0:
        raise DecodeError("out_of_range", f"{kind}.nr = {v}")
    return v


def _pose(d: dict, key: str, kind: str) -> Pose:
    v = _get(d, key, list, kind)
    if len(v) != 3 or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        raise DecodeError("field_type", f"{kind}.{key} must be 3 numbers")
    if not all(math.isfinite(x) for x in v):
        raise DecodeError("non_finite", f"{kind}.{key} = {v}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _robot(d: dict, kind: str) -> str:
    r = _get(d, "robot", str, kind)
    if not 0 < len(r) <= 64:
        raise DecodeError("field_type", f"{kind}.robot has length {len(r)}")
    return r


def _pack(kind: str, body: dict) -> bytes:
    return msgpack.packb({"v": VERSION, "type": kind, **body}, use_bin_type=True)


@dataclass(frozen=True)
class Clock:
    """Sim -> all: tick k starts. merger_sent[r] = merger->r messages sent up to done k-1."""

    tick: int
    time_s: float
    merger_sent: dict[str, int] = field(default_factory=dict)
    end: bool = False
    end_reason: str = ""
    drain: bool = False  # exploration is over: robots stop mapping, links flush what they hold

    def encode(self) -> bytes:
        return _pack(
            "clock",
            {
                "k": self.tick,
                "t": self.time_s,
                "sent": self.merger_sent,
                "end": self.end,
                "reason": self.end_reason,
                "drain": self.drain,
            },
        )

    @staticmethod
    def decode(p: bytes) -> Clock:
        d = _unpack(p, "clock")
        sent = _get(d, "sent", dict, "clock")
        if not all(isinstance(k, str) and isinstance(v, int) and v >= 0 for k, v in sent.items()):
            raise DecodeError("field_type", "clock.sent must map robot ids to counts")
        return Clock(
            _int(d, "k", "clock"),
            _float(d, "t", "clock"),
            sent,
            _get(d, "end", bool, "clock"),
            _get(d, "reason", str, "clock"),
            _get(d, "drain", bool, "clock"),
        )


@dataclass(frozen=True)
class Scan:
    """Sim -> agent: one lidar scan and the odometry pose at tick k (robot's odom frame)."""

    robot: str
    tick: int
    ranges_m: np.ndarray  # (N,) float32
    angle_min_rad: float
    angle_increment_rad: float
    max_range_m: float
    odom: Pose
    no_return_m: float | None = None  # how far +inf (no-return) beams clear; None: rmax

    def encode(self) -> bytes:
        return _pack(
            "scan",
            {
                "robot": self.robot,
                "k": self.tick,
                "n": int(self.ranges_m.size),
                "ranges": np.asarray(self.ranges_m, dtype="<f4").tobytes(),
                "amin": self.angle_min_rad,
                "ainc": self.angle_increment_rad,
                "rmax": self.max_range_m,
                "odom": list(self.odom),
                **({} if self.no_return_m is None else {"nr": self.no_return_m}),
            },
        )

    @staticmethod
    def decode(p: bytes) -> Scan:
        d = _unpack(p, "scan")
        n = _int(d, "n", "scan", 1, MAX_BEAMS)
        raw = _get(d, "ranges", bytes, "scan")
        if len(raw) != 4 * n:
            raise DecodeError("array_length", f"scan.ranges has {len(raw)} bytes for {n} beams")
        rmax = _float(d, "rmax", "scan")
        if rmax <= 0:
            raise DecodeError("out_of_range", f"scan.rmax = {rmax}")
        return Scan(
            _robot(d, "scan"),
            _int(d, "k", "scan"),
            np.frombuffer(raw, dtype="<f4").astype(np.float32),
            _float(d, "amin", "scan"),
            _float(d, "ainc", "scan"),
            rmax,
            _pose(d, "odom", "scan"),
            _no_return(d, "scan"),
        )

    def angles_rad(self) -> np.ndarray:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.ranges_m.size)


NO_RETURN_MM = 65535  # ForwardedScan's code of a no-return beam


@dataclass(frozen=True)
class ForwardedScan:
    """Agent -> merger (encoding "scan"): a scan as the robot integrated it, ranges in whole
    millimetres (0: no beam, 65535: no return) and its pose estimate in float32, so the merger,
    integrating the same numbers, holds the robot's grid exactly. Payload: zstd(uint16 ranges).
    """

    robot: str
    tick: int
    pose: Pose  # float32-exact values
    ranges_mm: np.ndarray  # (N,) uint16
    angle_min_rad: float
    angle_increment_rad: float
    max_range_m: float
    no_return_m: float | None = None  # as Scan.no_return_m

    def encode(self) -> bytes:
        raw = np.asarray(self.ranges_mm, dtype="<u2").tobytes()
        return _pack(
            "fscan",
            {
                "robot": self.robot,
                "k": self.tick,
                "n": int(self.ranges_mm.size),
                "pose": np.asarray(self.pose, dtype="<f4").tobytes(),
                "ranges": zstandard.ZstdCompressor(level=3).compress(raw),
                "amin": self.angle_min_rad,
                "ainc": self.angle_increment_rad,
                "rmax": self.max_range_m,
                **({} if self.no_return_m is None else {"nr": self.no_return_m}),
            },
        )

    @staticmethod
    def decode(p: bytes) -> ForwardedScan:
        d = _unpack(p, "fscan")
        n = _int(d, "n", "fscan", 1, MAX_BEAMS)
        raw = decompress_bounded(_get(d, "ranges", bytes, "fscan"), 2 * n + 16)
        if len(raw) != 2 * n:
            raise DecodeError("array_length", f"fscan.ranges has {len(raw)} bytes for {n}")
        pose = _get(d, "pose", bytes, "fscan")
        if len(pose) != 12:
            raise DecodeError("array_length", f"fscan.pose has {len(pose)} bytes, need 12")
        xyz = np.frombuffer(pose, dtype="<f4")
        if not np.all(np.isfinite(xyz)):
            raise DecodeError("non_finite", "fscan.pose")
        rmax = _float(d, "rmax", "fscan")
        if rmax <= 0:
            raise DecodeError("out_of_range", f"fscan.rmax = {rmax}")
        return ForwardedScan(
            _robot(d, "fscan"),
            _int(d, "k", "fscan"),
            tuple(float(v) for v in xyz),
            np.frombuffer(raw, dtype="<u2").astype(np.uint16),
            _float(d, "amin", "fscan"),
            _float(d, "ainc", "fscan"),
            rmax,
            _no_return(d, "fscan"),
        )

    @staticmethod
    def quantize(ranges_m: np.ndarray, pose: Pose) -> tuple[np.ndarray, Pose]:
        """(uint16 mm ranges, float32-exact pose) of a scan; beams that are not positive and
        finite become 0 (skipped) but +inf (no return) 65535, longer ones than 65.534 m are
        clipped."""
        r = np.asarray(ranges_m, dtype=np.float64)
        ok = np.isfinite(r) & (r > 0)
        mm = np.zeros(r.shape, dtype=np.uint16)
        mm[ok] = np.clip(np.rint(r[ok] * 1000.0), 1, 65534).astype(np.uint16)
        mm[r == np.inf] = NO_RETURN_MM
        return mm, tuple(float(v) for v in np.asarray(pose, dtype=np.float32))

    def ranges_m(self) -> np.ndarray:
        """Ranges [m]; 0 mm beams as NaN (the integrator skips them), no returns as +inf."""
        r = self.ranges_mm.astype(np.float64) / 1000.0
        r[self.ranges_mm == 0] = np.nan
        r[self.ranges_mm == NO_RETURN_MM] = np.inf
        return r

    def angles_rad(self) -> np.ndarray:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.ranges_mm.size)


@dataclass(frozen=True)
class Command:
    """Agent -> sim: velocity command for tick k."""

    robot: str
    tick: int
    v_mps: float
    w_radps: float

    def encode(self) -> bytes:
        return _pack(
            "cmd", {"robot": self.robot, "k": self.tick, "vx": self.v_mps, "wz": self.w_radps}
        )

    @staticmethod
    def decode(p: bytes) -> Command:
        d = _unpack(p, "cmd")
        return Command(
            _robot(d, "cmd"), _int(d, "k", "cmd"), _float(d, "vx", "cmd"), _float(d, "wz", "cmd")
        )


@dataclass(frozen=True)
class Delta:
    """Agent -> merger: changed cells of the robot's grid in a lattice box, with its pose.

    A robot that closes loops sends its submaps instead of its map (submap >= 0: the cells are
    in that submap's frame), and with them, when they changed, every submap's pose in its own
    frame (submap_poses row k: submap k), so a loop closure moves the merger's copy of its
    map by poses alone. submap -1: the robot's map itself, in its own frame."""

    robot: str
    seq: int
    tick: int
    pose: Pose
    i_min: int
    j_min: int
    width: int
    height: int
    index: np.ndarray  # (N,) int64 strictly increasing flat indices in the box
    value: np.ndarray  # (N,) cell values, int8 on the wire ("i1") or int16 ("i2")
    known: np.ndarray  # (N,) bool
    value_type: str = "i1"
    misses: np.ndarray | None = None  # (N,) int16, counting cell models only
    encoding: str = DEFAULT_ENCODING  # transport.encodings; dense ones hold the whole box
    value_step: int = 1  # quantization: a cell's value is value * value_step (1: exact)
    submap: int = -1
    submap_poses: np.ndarray | None = None  # (n, 3) x [m], y [m], yaw [rad] of submaps 0..n-1

    @staticmethod
    def of_cells(
        robot: str,
        seq: int,
        tick: int,
        pose: Pose,
        cells,
        value_type: str,
        encoding: str = DEFAULT_ENCODING,
        value_step: int = 1,
        submap: int = -1,
        submap_poses: np.ndarray | None = None,
    ) -> Delta:
        """The delta of a patch of cells (gridmap.delta.CellPatch: its box, index, value,
        known and misses), of the robot's map or of one of its submaps."""
        return Delta(
            robot,
            seq,
            tick,
            pose,
            cells.i_min,
            cells.j_min,
            cells.width,
            cells.height,
            cells.index,
            cells.value,
            cells.known,
            value_type,
            cells.misses,
            encoding,
            value_step,
            submap,
            submap_poses,
        )

    def encode(self) -> bytes:
        e = encoding(self.encoding)
        submaps = {"sm": self.submap} if self.submap >= 0 else {}  # a map's delta: as before
        if self.submap_poses is not None:
            submaps["sp"] = np.ascontiguousarray(self.submap_poses, "<f8").tobytes()
        return _pack(
            "delta",
            {
                **submaps,
                "qs": self.value_step,
                "robot": self.robot,
                "seq": self.seq,
                "k": self.tick,
                "pose": list(self.pose),
                "box": [self.i_min, self.j_min, self.width, self.height],
                "n": int(self.index.size),
                "vt": self.value_type,
                "mi": self.misses is not None,
                "enc": e.name,
                "cells": encode_cells(
                    self.index,
                    self.value,
                    self.known,
                    self.value_type,
                    self.misses,
                    e.layout,
                    e.compressed,
                ),
            },
        )

    @staticmethod
    def decode(p: bytes) -> Delta:
        d = _unpack(p, "delta")
        box = _box(d, "delta")
        n = _int(d, "n", "delta", 0, box[2] * box[3])
        vt = _get(d, "vt", str, "delta")
        with_misses = _get(d, "mi", bool, "delta")
        name = _get(d, "enc", str, "delta")
        if name not in ENCODINGS:
            raise DecodeError("encoding", f"unknown encoding {_shown(name)}")
        e = ENCODINGS[name]
        step = _int(d, "qs", "delta", 1, MAX_VALUE_STEP)
        index, value, known, misses = decode_cells(
            _get(d, "cells", bytes, "delta"),
            n,
            box[2] * box[3],
            vt,
            with_misses,
            e.layout,
            e.compressed,
        )
        return Delta(
            _robot(d, "delta"),
            _int(d, "seq", "delta"),
            _int(d, "k", "delta"),
            _pose(d, "pose", "delta"),
            *box,
            index,
            value,
            known,
            vt,
            misses,
            name,
            step,
            _int(d, "sm", "delta", -1, MAX_SUBMAPS - 1) if "sm" in d else -1,
            _submap_poses(d) if "sp" in d else None,
        )


def _submap_poses(d: dict) -> np.ndarray:
    raw = _get(d, "sp", bytes, "delta")
    if len(raw) % 24 or len(raw) > 24 * MAX_SUBMAPS:
        raise DecodeError(
            "array_length", f"delta.sp has {len(raw)} bytes, not 24 per submap (<= {MAX_SUBMAPS})"
        )
    poses = np.frombuffer(raw, "<f8").reshape(-1, 3).astype(np.float64)
    if not np.isfinite(poses).all():
        raise DecodeError("non_finite", "delta.sp holds a non-finite pose")
    if np.abs(poses[:, :2]).max(initial=0.0) > MAX_POSE_M:
        raise DecodeError("out_of_range", f"delta.sp holds a pose beyond {MAX_POSE_M:g} m")
    return poses


def _box(d: dict, kind: str) -> tuple[int, int, int, int]:
    box = _get(d, "box", list, kind)
    if len(box) != 4 or not all(isinstance(v, int) and not isinstance(v, bool) for v in box):
        raise DecodeError("field_type", f"{kind}.box must be 4 integers")
    i, j, w, h = box
    if w <= 0 or h <= 0 or w * h > MAX_BOX_CELLS:
        raise DecodeError(
            "box_bounds", f"{kind}.box has size {w}x{h} (at most {MAX_BOX_CELLS} cells)"
        )
    if not (
        -LATTICE_LIMIT < i
        and i + w <= LATTICE_LIMIT
        and -LATTICE_LIMIT < j
        and j + h <= LATTICE_LIMIT
    ):
        raise DecodeError("box_bounds", f"{kind}.box {box} exceeds |i|, |j| < 2^20")
    return i, j, w, h


@dataclass(frozen=True)
class PoseEstimate:
    """Agent -> merger: the robot's pose estimate in its own frame, and where in that frame
    its scan of the same tick saw things the size of a teammate's body (sightings: x, y [m]),
    which the merger holds its merge hypotheses against."""

    robot: str
    tick: int
    pose: Pose
    seen: tuple[tuple[float, float], ...] = ()

    def encode(self) -> bytes:
        return _pack(
            "pose",
            {
                "robot": self.robot,
                "k": self.tick,
                "pose": list(self.pose),
                "seen": [list(xy) for xy in self.seen],
            },
        )

    @staticmethod
    def decode(p: bytes) -> PoseEstimate:
        d = _unpack(p, "pose")
        seen = d.get("seen", [])
        if not isinstance(seen, list):
            raise DecodeError("field_type", f"pose.seen is {type(seen).__name__}")
        if len(seen) > MAX_SIGHTINGS:
            raise DecodeError("out_of_range", f"pose.seen has {len(seen)} > {MAX_SIGHTINGS}")
        points = []
        for xy in seen:
            ok = isinstance(xy, list) and len(xy) == 2
            if not (ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in xy)):
                raise DecodeError("field_type", "pose.seen must hold pairs of numbers")
            if not all(math.isfinite(v) for v in xy):
                raise DecodeError("non_finite", f"pose.seen holds {_shown(xy)}")
            points.append((float(xy[0]), float(xy[1])))
        return PoseEstimate(
            _robot(d, "pose"), _int(d, "k", "pose"), _pose(d, "pose", "pose"), tuple(points)
        )


@dataclass(frozen=True)
class Status:
    """Agent -> merger: what the robot is doing about goal goal_id."""

    robot: str
    tick: int
    state: str
    goal_id: int

    def encode(self) -> bytes:
        return _pack(
            "status",
            {"robot": self.robot, "k": self.tick, "state": self.state, "goal": self.goal_id},
        )

    @staticmethod
    def decode(p: bytes) -> Status:
        d = _unpack(p, "status")
        state = _get(d, "state", str, "status")
        if state not in STATES:
            raise DecodeError("out_of_range", f"status.state {_shown(state)} not in {STATES}")
        return Status(
            _robot(d, "status"), _int(d, "k", "status"), state, _int(d, "goal", "status", -1)
        )


@dataclass(frozen=True)
class TickMarker:
    """Agent -> merger: end of tick k; sent = fleet messages sent to the merger so far;
    pending = cells not yet delivered and acknowledged (0: the merger holds the whole map);
    going_home: exploration is over and the robot is still on its way back to its start
    (run.return_home)."""

    robot: str
    tick: int
    sent: int
    pending: int = 0
    going_home: bool = False

    def encode(self) -> bytes:
        body = {"robot": self.robot, "k": self.tick, "sent": self.sent, "pending": self.pending}
        if self.going_home:
            body["home"] = False
        return _pack("tick", body)

    @staticmethod
    def decode(p: bytes) -> TickMarker:
        d = _unpack(p, "tick")
        going_home = "home" in d and not _get(d, "home", bool, "tick")
        return TickMarker(
            _robot(d, "tick"),
            _int(d, "k", "tick"),
            _int(d, "sent", "tick"),
            _int(d, "pending", "tick"),
            going_home,
        )


@dataclass(frozen=True)
class SnapshotChunk:
    """Agent -> merger, one reply to a snapshot query (a restarted merger rebuilds the robot's
    layer from them): chunk `chunk` of `chunks` of the robot's whole grid, as a delta that
    carries the snapshot's seq, and where the robot stands: its last tick marker, the
    merger -> robot messages it received so far, and its status."""

    marker: TickMarker
    received: int
    status: Status
    chunk: int
    chunks: int
    delta: Delta

    @property
    def robot(self) -> str:
        return self.marker.robot

    def encode(self) -> bytes:
        m, s = self.marker, self.status
        return _pack(
            "snapshot",
            {
                "robot": m.robot,
                "k": m.tick,
                "sent": m.sent,
                "pending": m.pending,
                "received": self.received,
                "state": s.state,
                "goal": s.goal_id,
                "chunk": self.chunk,
                "chunks": self.chunks,
                "delta": self.delta.encode(),
            },
        )

    @staticmethod
    def decode(p: bytes) -> SnapshotChunk:
        d = _unpack(p, "snapshot")
        robot, k = _robot(d, "snapshot"), _int(d, "k", "snapshot")
        chunks = _int(d, "chunks", "snapshot", 1, MAX_SNAPSHOT_CHUNKS)
        chunk = _int(d, "chunk", "snapshot", 0, chunks - 1)
        state = _get(d, "state", str, "snapshot")
        if state not in STATES:
            raise DecodeError("out_of_range", f"snapshot.state {_shown(state)} not in {STATES}")
        delta = Delta.decode(_get(d, "delta", bytes, "snapshot"))
        if delta.robot != robot:
            raise DecodeError("wrong_robot", f"snapshot of {robot} holds a delta of {delta.robot}")
        return SnapshotChunk(
            TickMarker(robot, k, _int(d, "sent", "snapshot"), _int(d, "pending", "snapshot")),
            _int(d, "received", "snapshot"),
            Status(robot, k, state, _int(d, "goal", "snapshot", -1)),
            chunk,
            chunks,
            delta,
        )


@dataclass(frozen=True)
class EntryAsk:
    """Agent -> sim, the payload of an entry query: the robot enters the run (late, after a
    crash, or after being dropped while frozen) and resumes from its pose of tick pose_tick
    (-1: none), whose odometry reading it asks for."""

    robot: str
    pose_tick: int = -1

    def encode(self) -> bytes:
        return _pack("enter_ask", {"robot": self.robot, "pose_k": self.pose_tick})

    @staticmethod
    def decode(p: bytes) -> EntryAsk:
        d = _unpack(p, "enter_ask")
        return EntryAsk(_robot(d, "enter_ask"), _int(d, "pose_k", "enter_ask", -1))


@dataclass(frozen=True)
class Entry:
    """Sim -> agent, the reply to an entry query: the tick the robot enters at (its first
    clock and scan), and the odometry reading of the last scan at or before the pose tick it
    asked about (None: none asked, or no longer held)."""

    robot: str
    tick: int
    odom: Pose | None = None

    def encode(self) -> bytes:
        body = {"robot": self.robot, "k": self.tick}
        if self.odom is not None:
            body["odom"] = list(self.odom)
        return _pack("entry", body)

    @staticmethod
    def decode(p: bytes) -> Entry:
        d = _unpack(p, "entry")
        odom = _pose(d, "odom", "entry") if "odom" in d else None
        return Entry(_robot(d, "entry"), _int(d, "k", "entry"), odom)


@dataclass(frozen=True)
class ResumeChunk:
    """Merger -> agent, one reply to a resume query: chunk `chunk` of `chunks` of the
    merger's copy of the robot's map (exact, as a delta), and where the robot stood for the
    merger: its newest pose and that pose's tick (-1: none yet), the robot's next delta seq,
    and the fleet messages the merger received from it and sent to it so far (so both ends'
    tick checks agree again)."""

    robot: str
    pose: Pose
    pose_tick: int
    next_seq: int
    received: int
    sent: int
    chunk: int
    chunks: int
    delta: Delta

    def encode(self) -> bytes:
        return _pack(
            "resume",
            {
                "robot": self.robot,
                "pose": list(self.pose),
                "pose_k": self.pose_tick,
                "next_seq": self.next_seq,
                "received": self.received,
                "sent": self.sent,
                "chunk": self.chunk,
                "chunks": self.chunks,
                "delta": self.delta.encode(),
            },
        )

    @staticmethod
    def decode(p: bytes) -> ResumeChunk:
        d = _unpack(p, "resume")
        robot = _robot(d, "resume")
        chunks = _int(d, "chunks", "resume", 1, MAX_SNAPSHOT_CHUNKS)
        chunk = _int(d, "chunk", "resume", 0, chunks - 1)
        delta = Delta.decode(_get(d, "delta", bytes, "resume"))
        if delta.robot != robot:
            raise DecodeError("wrong_robot", f"resume of {robot} holds a delta of {delta.robot}")
        return ResumeChunk(
            robot,
            _pose(d, "pose", "resume"),
            _int(d, "pose_k", "resume", -1),
            _int(d, "next_seq", "resume"),
            _int(d, "received", "resume"),
            _int(d, "sent", "resume"),
            chunk,
            chunks,
            delta,
        )


@dataclass(frozen=True)
class LinkState:
    """Sim -> agent and merger: whether the robot can reach the base station at tick k (from
    true positions: distance and, if configured, line of sight)."""

    robot: str
    tick: int
    reachable: bool
    distance_m: float

    def encode(self) -> bytes:
        return _pack(
            "link",
            {"robot": self.robot, "k": self.tick, "up": self.reachable, "d": self.distance_m},
        )

    @staticmethod
    def decode(p: bytes) -> LinkState:
        d = _unpack(p, "link")
        return LinkState(
            _robot(d, "link"),
            _int(d, "k", "link"),
            _get(d, "up", bool, "link"),
            _float(d, "d", "link"),
        )


@dataclass(frozen=True)
class Goal:
    """Merger -> agent: go to (x, y) in the robot's own frame; goal_id -1 means stop."""

    robot: str
    tick: int
    goal_id: int
    x_m: float
    y_m: float

    def encode(self) -> bytes:
        return _pack(
            "goal",
            {
                "robot": self.robot,
                "k": self.tick,
                "goal": self.goal_id,
                "x": self.x_m,
                "y": self.y_m,
            },
        )

    @staticmethod
    def decode(p: bytes) -> Goal:
        d = _unpack(p, "goal")
        return Goal(
            _robot(d, "goal"),
            _int(d, "k", "goal"),
            _int(d, "goal", "goal", -1),
            _float(d, "x", "goal"),
            _float(d, "y", "goal"),
        )


@dataclass(frozen=True)
class Ack:
    """Merger -> agent: delta seqs received since the last ack."""

    robot: str
    tick: int
    seqs: np.ndarray  # (M,) int64

    def encode(self) -> bytes:
        return _pack(
            "ack",
            {
                "robot": self.robot,
                "k": self.tick,
                "seqs": np.asarray(self.seqs, dtype="<u8").tobytes(),
            },
        )

    @staticmethod
    def decode(p: bytes) -> Ack:
        d = _unpack(p, "ack")
        raw = _get(d, "seqs", bytes, "ack")
        if len(raw) % 8:
            raise DecodeError("array_length", f"ack.seqs has {len(raw)} bytes")
        return Ack(
            _robot(d, "ack"), _int(d, "k", "ack"), np.frombuffer(raw, dtype="<u8").astype(np.int64)
        )


@dataclass(frozen=True)
class Done:
    """Merger -> sim: tick k handled; sent[r] = merger->r messages sent so far; drained: every
    live robot reported nothing pending at tick k."""

    tick: int
    sent: dict[str, int]
    explored: bool
    drained: bool = False

    def encode(self) -> bytes:
        return _pack(
            "done",
            {"k": self.tick, "sent": self.sent, "explored": self.explored, "drained": self.drained},
        )

    @staticmethod
    def decode(p: bytes) -> Done:
        d = _unpack(p, "done")
        sent = _get(d, "sent", dict, "done")
        if not all(isinstance(k, str) and isinstance(v, int) and v >= 0 for k, v in sent.items()):
            raise DecodeError("field_type", "done.sent must map robot ids to counts")
        return Done(
            _int(d, "k", "done"),
            sent,
            _get(d, "explored", bool, "done"),
            _get(d, "drained", bool, "done"),
        )


@dataclass(frozen=True)
class Verdict:
    """Monitor -> sim: the map update of tick k scored coverage; stop when it reached the run's
    stop_at_coverage. The sim waits for it one map period later, so the end tick is exact."""

    tick: int
    coverage: float
    stop: bool

    def encode(self) -> bytes:
        return _pack("verdict", {"k": self.tick, "coverage": self.coverage, "stop": self.stop})

    @staticmethod
    def decode(p: bytes) -> Verdict:
        d = _unpack(p, "verdict")
        return Verdict(
            _int(d, "k", "verdict"),
            _float(d, "coverage", "verdict"),
            _get(d, "stop", bool, "verdict"),
        )


@dataclass(frozen=True)
class Control:
    """Operator -> merger: pause exploration (the robots stop where they are and get no goals)
    or resume it (`fleetmap pause` / `fleetmap resume`)."""

    paused: bool

    def encode(self) -> bytes:
        return _pack("control", {"paused": self.paused})

    @staticmethod
    def decode(p: bytes) -> Control:
        d = _unpack(p, "control")
        return Control(_get(d, "paused", bool, "control"))


@dataclass(frozen=True)
class MapUpdate:
    """Merger -> monitor: changed cells of the clamped global map (int8 values, known), and per
    robot [payload bytes received, payload bytes sent, state] for the timeline."""

    tick: int
    i_min: int
    j_min: int
    width: int
    height: int
    index: np.ndarray
    value: np.ndarray
    known: np.ndarray
    stats: dict[str, list] = field(default_factory=dict)

    def encode(self) -> bytes:
        return _pack(
            "map",
            {
                "k": self.tick,
                "box": [self.i_min, self.j_min, self.width, self.height],
                "n": int(self.index.size),
                "cells": encode_cells(self.index, self.value, self.known),
                "stats": self.stats,
            },
        )

    @staticmethod
    def decode(p: bytes) -> MapUpdate:
        d = _unpack(p, "map")
        box = _box(d, "map")
        n = _int(d, "n", "map", 0, box[2] * box[3])
        index, value, known, _ = decode_cells(_get(d, "cells", bytes, "map"), n, box[2] * box[3])
        stats = _get(d, "stats", dict, "map")
        if not all(isinstance(v, list) and len(v) == 4 for v in stats.values()):
            raise DecodeError(
                "field_type",
                "map.stats must map robots to [up, down, state, tick of the newest map data]",
            )
        return MapUpdate(_int(d, "k", "map"), *box, index, value, known, stats)


DECODERS = {
    "clock": Clock.decode,
    "scan": Scan.decode,
    "cmd": Command.decode,
    "delta": Delta.decode,
    "pose": PoseEstimate.decode,
    "status": Status.decode,
    "tick": TickMarker.decode,
    "goal": Goal.decode,
    "ack": Ack.decode,
    "done": Done.decode,
    "map": MapUpdate.decode,
    "link": LinkState.decode,
    "control": Control.decode,
}
