"""Replaying a laser log as robots: a CARMEN log's trajectory split into N consecutive segments
that start together, or a ROS 2 bag's robots (sim.rosbag_log), each robot in its own frame with
poses relative to its own start.

Local poses come from the corrected poses (isolates alignment), from the log's odometry
interpolated at each scan, or from odometry that drifts along the corrected poses (then the
robots' own scan matching corrects them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle
from fleetmap.sim.carmen import (
    CarmenLog,
    flaser_angles,
    mapping_ranges,
    no_return_code,
    read_carmen,
)
from fleetmap.sim.config import LOG_POSES
from fleetmap.sim.odometry import drifting_odometry


@dataclass(frozen=True)
class Segment:
    """One robot's part of the log: scans, corrected world poses and local odometry poses."""

    ranges: list[np.ndarray]
    corrected: list[Pose2]  # log (world) frame
    local: list[Pose2]  # the robot's own frame: relative to its own start

    @property
    def start(self) -> Pose2:
        return self.corrected[0]


@dataclass(frozen=True)
class LaserLog:
    """A laser log cut into robots' segments, with its beams' geometry."""

    segments: list[Segment]
    angles_rad: np.ndarray  # every scan's beam angles [rad]
    no_return_code_m: float | None  # the range that codes "no return" (None: none does)
    max_range_m: float | None = None  # the sensor's range (a bag's range_max; None: unknown)
    # The segments' corrected poses are a reference (a log's SLAM poses, a sim's truth); else
    # they are the odometry poses, and a replay has nothing to score against.
    has_reference: bool = True
    # The segments were recorded at the same time (a bag's robots), so their scans may see
    # each other; one robot's log cut into segments was not.
    simultaneous: bool = False

    def median_step_m(self) -> float:
        """The median distance between consecutive scans of a segment along its odometry
        (local poses) [m]; 0 for segments of one scan."""
        steps = [
            np.hypot(*np.diff(np.asarray(s.local)[:, :2], axis=0).T)
            for s in self.segments
            if len(s.local) > 1
        ]
        return float(np.median(np.concatenate(steps))) if steps else 0.0


def carmen_laser_log(log: CarmenLog, n_robots: int, poses: str) -> LaserLog:
    """A CARMEN log split into n_robots consecutive segments (split_log)."""
    n_beams = log.scans[0].ranges_m.size
    if any(s.ranges_m.size != n_beams for s in log.scans):
        raise ValueError("the log mixes scans of different beam counts")
    return LaserLog(split_log(log, n_robots, poses), flaser_angles(n_beams), no_return_code(log))


def is_bag(path: str | Path) -> bool:
    """A ROS 2 bag: an .mcap file, or a rosbag2 folder (its metadata.yaml)."""
    path = Path(path)
    return path.suffix == ".mcap" or (path / "metadata.yaml").is_file()


def load_laser_log(
    path: str | Path,
    n_robots: int | None,
    poses: str,
    odometry_alphas: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
    seed: int = 0,
) -> LaserLog:
    """A CARMEN log split into n_robots (3 when None), or a ROS 2 bag, a robot per scan topic
    (n_robots, when given, must be their number); local poses as LOG_POSES name them: the
    corrected poses, the log's odometry, or odometry that drifts along the corrected poses
    with the variances odometry_alphas, from seed (with_drifting_odometry)."""
    if poses not in LOG_POSES:
        raise ValueError(f"poses must be one of {', '.join(LOG_POSES)}, got {poses!r}")
    played = "corrected" if poses == "drifting" else poses
    if is_bag(path):
        from fleetmap.sim.rosbag_log import read_bag

        log = read_bag(path, n_robots, played)
    else:
        log = carmen_laser_log(read_carmen(path), 3 if n_robots is None else n_robots, played)
    if poses == "drifting":
        if not log.has_reference:
            raise ValueError(f"{path}: poses drifting need the bag's ground truth, it has none")
        log = with_drifting_odometry(log, odometry_alphas, seed)
    return log


def with_drifting_odometry(
    log: LaserLog, alphas: tuple[float, float, float, float], seed: int
) -> LaserLog:
    """log with each segment's local poses replaced by odometry that drifts along its
    corrected poses (sim.odometry.drifting_odometry, segment k on stream k of seed): real
    scans against odometry that drifts as a sim robot's does."""
    segments = []
    for k, seg in enumerate(log.segments):
        origin = invert(seg.start)
        truth = np.array([compose(origin, p) for p in seg.corrected])
        local = drifting_odometry(truth, alphas, seed, stream=k)
        segments.append(Segment(seg.ranges, seg.corrected, [tuple(p) for p in local.tolist()]))
    return replace(log, segments=segments)


def interpolate_poses(at: np.ndarray, times: np.ndarray, poses: list[Pose2]) -> list[Pose2]:
    """Poses at times `at`, linear between the two of `times` (increasing) around each, the
    nearest end's outside them."""
    out = []
    for t in at:
        k = int(np.searchsorted(times, t))
        a, b = max(k - 1, 0), min(k, len(times) - 1)
        if a == b or times[b] == times[a]:
            out.append(tuple(poses[b]))
            continue
        w = float(np.clip((t - times[a]) / (times[b] - times[a]), 0.0, 1.0))
        pa, pb = poses[a], poses[b]
        out.append(
            (
                pa[0] + w * (pb[0] - pa[0]),
                pa[1] + w * (pb[1] - pa[1]),
                wrap_angle(pa[2] + w * wrap_angle(pb[2] - pa[2])),
            )
        )
    return out


def odometry_at_scans(log: CarmenLog) -> list[Pose2]:
    """Raw odometry interpolated at every scan's line between the ODOM lines around it."""
    lines = np.array([n for n, _ in log.odometry])
    if len(lines) < 2:
        raise ValueError("the log has fewer than 2 raw ODOM lines")
    return interpolate_poses(
        np.array([s.line for s in log.scans]), lines, [p for _, p in log.odometry]
    )


def split_log(log: CarmenLog, n_robots: int, poses: str) -> list[Segment]:
    """N consecutive segments of equal scan count; poses "corrected" or "odometry"."""
    if poses not in ("corrected", "odometry"):
        raise ValueError(f"poses must be corrected or odometry, got {poses!r}")
    if n_robots < 1 or len(log.scans) < 2 * n_robots:
        raise ValueError(f"cannot split {len(log.scans)} scans into {n_robots} robots")
    source = [s.pose for s in log.scans] if poses == "corrected" else odometry_at_scans(log)
    bounds = np.linspace(0, len(log.scans), n_robots + 1).astype(int)
    out = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        origin = invert(source[a])
        out.append(
            Segment(
                [s.ranges_m for s in log.scans[a:b]],
                [s.pose for s in log.scans[a:b]],
                [compose(origin, p) for p in source[a:b]],
            )
        )
    return out


class LogPlayer:
    """Serves each robot's scan and odometry of tick k (None once its segment is over).

    max_range_m: the mapping cap of the beams (sim.log_max_range_m), at most the sensor's
    range when the log knows it."""

    def __init__(self, log: LaserLog, max_range_m: float):
        if not (max_range_m > 0 and math.isfinite(max_range_m)):
            raise ValueError(f"max_range_m must be positive, got {max_range_m}")
        self.segments = log.segments
        self.max_range_m = min(max_range_m, log.max_range_m or max_range_m)
        self.no_return_code_m = log.no_return_code_m
        self.angles = log.angles_rad
        self.n_ticks = max(len(s.ranges) for s in self.segments)

    def at(self, robot: int, k: int) -> tuple[np.ndarray, Pose2] | None:
        seg = self.segments[robot]
        if k >= len(seg.ranges):
            return None
        r = mapping_ranges(seg.ranges[k], self.max_range_m, self.no_return_code_m)
        return r.astype(np.float32), seg.local[k]
