"""Replaying a real laser log as N robots: the trajectory is split into N consecutive segments
that start together, each robot in its own frame with poses relative to its own start.

Local poses come from the corrected poses (isolates alignment) or from raw odometry
interpolated at each scan by line position (then the robots' own scan matching corrects them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle
from fleetmap.sim.carmen import CarmenLog, flaser_angles, mapping_ranges, no_return_code


@dataclass(frozen=True)
class Segment:
    """One robot's part of the log: scans, corrected world poses and local odometry poses."""

    ranges: list[np.ndarray]
    corrected: list[Pose2]  # log (world) frame
    local: list[Pose2]  # the robot's own frame: relative to its own start

    @property
    def start(self) -> Pose2:
        return self.corrected[0]


def odometry_at_scans(log: CarmenLog) -> list[Pose2]:
    """Raw odometry interpolated at every scan's line between the ODOM lines around it."""
    lines = np.array([n for n, _ in log.odometry])
    poses = [p for _, p in log.odometry]
    if len(lines) < 2:
        raise ValueError("the log has fewer than 2 raw ODOM lines")
    out = []
    for scan in log.scans:
        k = int(np.searchsorted(lines, scan.line))
        a, b = max(k - 1, 0), min(k, len(lines) - 1)
        if a == b:
            out.append(poses[a])
            continue
        w = (scan.line - lines[a]) / (lines[b] - lines[a])
        pa, pb = poses[a], poses[b]
        out.append(
            (
                pa[0] + w * (pb[0] - pa[0]),
                pa[1] + w * (pb[1] - pa[1]),
                wrap_angle(pa[2] + w * wrap_angle(pb[2] - pa[2])),
            )
        )
    return out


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
    """Serves each robot's scan and odometry of tick k (None once its segment is over)."""

    def __init__(self, log: CarmenLog, n_robots: int, poses: str, max_range_m: float):
        if not (max_range_m > 0 and math.isfinite(max_range_m)):
            raise ValueError(f"max_range_m must be positive, got {max_range_m}")
        self.segments = split_log(log, n_robots, poses)
        self.max_range_m = max_range_m
        self.no_return_code_m = no_return_code(log)
        n_beams = log.scans[0].ranges_m.size
        if any(s.ranges_m.size != n_beams for s in log.scans):
            raise ValueError("the log mixes scans of different beam counts")
        self.angles = flaser_angles(n_beams)
        self.n_ticks = max(len(s.ranges) for s in self.segments)

    def at(self, robot: int, k: int) -> tuple[np.ndarray, Pose2] | None:
        seg = self.segments[robot]
        if k >= len(seg.ranges):
            return None
        r = mapping_ranges(seg.ranges[k], self.max_range_m, self.no_return_code_m)
        return r.astype(np.float32), seg.local[k]
