"""A ROS 2 bag (MCAP file or rosbag2 folder) as a laser log to replay: every
sensor_msgs/msg/LaserScan topic is a robot, its odometry the nav_msgs/msg/Odometry topic beside
it (`<ns>/scan` and `<ns>/odom`), interpolated at each scan's stamp; `<ns>/ground_truth`
(Odometry), when there, gives the corrected poses. A bag that `fleetmap export --mcap` wrote has
all three; a robot's own bag needs the first two and replays with `--poses odometry`.

Beams without a return (+inf, NaN, or past range_max, REP-117) become range_max: free up to
the sensor's range, as the sim's own lidar reports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert
from fleetmap.sim.log_player import LaserLog, Segment, interpolate_poses

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
MAX_BEAMS = 100_000
MAX_SCANS = 10_000_000  # per robot


@dataclass
class _Stream:
    """One robot's messages as read."""

    scan_topic: str
    stamps_ns: list[int] = field(default_factory=list)
    ranges: list[np.ndarray] = field(default_factory=list)
    odom: dict[str, tuple[list[int], list[Pose2]]] = field(default_factory=dict)


def read_bag(path: str | Path, n_robots: int | None, poses: str) -> LaserLog:
    """The bag's robots, in the order of their scan topics' names; poses "corrected" (the
    ground truth topics) or "odometry". ValueError naming the bag and the topic or message
    when something is missing or malformed."""
    path = Path(path)
    if poses not in ("corrected", "odometry"):
        raise ValueError(f"poses must be corrected or odometry, got {poses!r}")
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as e:
        raise ValueError("replaying a ROS 2 bag needs rosbags: pip install 'fleetmap[ros2]'") from e
    try:
        streams, geometry = _read(path, AnyReader)
    except (OSError, KeyError, AssertionError) as e:
        raise ValueError(f"{path}: cannot read the bag: {e}") from e
    except Exception as e:  # rosbags' own reader and deserialisation errors
        if type(e).__module__.startswith("rosbags"):
            raise ValueError(f"{path}: cannot read the bag: {e}") from e
        raise
    if not streams:
        raise ValueError(f"{path}: no {SCAN_TYPE} topic")
    if n_robots is not None and n_robots != len(streams):
        raise ValueError(
            f"{path}: --robots {n_robots}, but the bag has {len(streams)} robots "
            f"({', '.join(s.scan_topic for s in streams)}); leave --robots out"
        )
    segments = [_segment(path, s, poses) for s in streams]
    angle_min, angle_inc, range_max = geometry
    angles = angle_min + angle_inc * np.arange(streams[0].ranges[0].size)
    truth = all("ground_truth" in s.odom for s in streams)
    return LaserLog(segments, angles, None, range_max, has_reference=truth, simultaneous=True)


def _namespace(topic: str) -> str:
    return topic[: -len("/scan")] if topic.endswith("/scan") else topic


def _read(path: Path, AnyReader) -> tuple[list[_Stream], tuple[float, float, float]]:
    geometry: tuple[float, float, float] | None = None
    with AnyReader([path]) as reader:
        by_type = {c.topic: c.msgtype for c in reader.connections}
        scans = sorted(t for t, m in by_type.items() if m == SCAN_TYPE)
        streams = {t: _Stream(t) for t in scans}
        wanted = {}
        for t in scans:
            ns = _namespace(t)
            for kind in ("odom", "ground_truth"):
                if by_type.get(f"{ns}/{kind}") == ODOMETRY_TYPE:
                    wanted[f"{ns}/{kind}"] = (streams[t], kind)
        connections = [c for c in reader.connections if c.topic in streams or c.topic in wanted]
        for conn, _t, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if conn.topic in streams:
                s = streams[conn.topic]
                geometry = _check_scan(path, conn.topic, msg, geometry, len(s.ranges))
                s.stamps_ns.append(stamp)
                s.ranges.append(_ranges(msg))
            else:
                s, kind = wanted[conn.topic]
                stamps, got = s.odom.setdefault(kind, ([], []))
                stamps.append(stamp)
                got.append(_pose(path, conn.topic, msg.pose.pose))
    out = [s for s in streams.values() if s.ranges]
    return out, geometry or (0.0, 0.0, 0.0)


def _check_scan(path: Path, topic: str, msg, geometry, count: int) -> tuple[float, float, float]:
    n = int(np.asarray(msg.ranges).size)
    here = (float(msg.angle_min), float(msg.angle_increment), float(msg.range_max))
    if not 1 <= n <= MAX_BEAMS or count >= MAX_SCANS:
        raise ValueError(f"{path}: {topic}: a scan of {n} beams (or too many scans)")
    if not all(math.isfinite(v) for v in here) or here[1] == 0 or here[2] <= 0:
        raise ValueError(f"{path}: {topic}: angle_min, angle_increment, range_max = {here}")
    if geometry is not None and not np.allclose(here, geometry):
        raise ValueError(f"{path}: {topic}: its beams' geometry differs from the first scan's")
    return here


def _ranges(msg) -> np.ndarray:
    r = np.asarray(msg.ranges, dtype=np.float64)
    rmax = float(msg.range_max)
    return np.where(np.isfinite(r) & (r < rmax), r, rmax)


def _pose(path: Path, topic: str, pose) -> Pose2:
    q, p = pose.orientation, pose.position
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    out = (float(p.x), float(p.y), yaw)
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{path}: {topic}: a pose that is not finite")
    return out


def _segment(path: Path, s: _Stream, poses: str) -> Segment:
    ns = _namespace(s.scan_topic)
    if "odom" not in s.odom:
        raise ValueError(f"{path}: {s.scan_topic} has no {ODOMETRY_TYPE} topic {ns}/odom beside it")
    if poses == "corrected" and "ground_truth" not in s.odom:
        raise ValueError(
            f"{path}: --poses corrected needs {ns}/ground_truth ({ODOMETRY_TYPE}); "
            "replay it with --poses odometry"
        )
    at = np.asarray(s.stamps_ns, dtype=np.float64)
    odometry = _at(at, *s.odom["odom"])
    corrected = _at(at, *s.odom["ground_truth"]) if "ground_truth" in s.odom else odometry
    source = corrected if poses == "corrected" else odometry
    origin = invert(source[0])
    return Segment(list(s.ranges), corrected, [compose(origin, p) for p in source])


def _at(at: np.ndarray, stamps: list[int], poses: list[Pose2]) -> list[Pose2]:
    """Poses interpolated at the stamps at, from poses stamped in any order."""
    order = np.argsort(np.asarray(stamps, dtype=np.float64), kind="stable")
    times = np.asarray(stamps, dtype=np.float64)[order]
    return interpolate_poses(at, times, [poses[k] for k in order])
