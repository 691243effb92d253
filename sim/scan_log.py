"""Every scan the sim sends, kept for a bag of the run (sim.record_scans): per robot its ticks,
ranges, odometry and true poses, written to OUT/nodes/scans.npz at the end.

In memory until then: 4 bytes a beam, about 1.4 kB a scan of 360 beams (a 3-robot, 1,600-tick
run holds 7 MB).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from fleetmap.gridmap.transform import Pose2

SCANS_FILE = "scans.npz"


class ScanLog:
    """The scans of the run's robots as the sim sent them.

    truth(index) -> the robot's true pose in the world frame when its scan was cast (None: no
    truth, a replayed log's)."""

    def __init__(self, robots: list[str], truth: Callable[[int], Pose2] | None = None):
        self.robots = list(robots)
        self.truth = truth
        self._ticks: dict[str, list[int]] = {r: [] for r in robots}
        self._ranges: dict[str, list[np.ndarray]] = {r: [] for r in robots}
        self._odom: dict[str, list[Pose2]] = {r: [] for r in robots}
        self._true: dict[str, list[Pose2]] = {r: [] for r in robots}

    def add(self, robot: str, tick: int, ranges_m: np.ndarray, odom: Pose2) -> None:
        self._ticks[robot].append(tick)
        self._ranges[robot].append(np.asarray(ranges_m, dtype=np.float32))
        self._odom[robot].append(tuple(odom))
        if self.truth is not None:
            self._true[robot].append(tuple(self.truth(self.robots.index(robot))))

    def save(
        self,
        nodes: Path,
        angle_min_rad: float,
        angle_increment_rad: float,
        max_range_m: float,
        tick_s: float,
    ) -> Path:
        """OUT/nodes/scans.npz: <robot>/tick (T,), <robot>/ranges (T, beams) [m, +inf: no
        return], <robot>/odom (T, 3), <robot>/truth (T, 3) when known, and the beams'
        geometry."""
        arrays: dict[str, np.ndarray] = {
            "angle_min_rad": np.float64(angle_min_rad),
            "angle_increment_rad": np.float64(angle_increment_rad),
            "max_range_m": np.float64(max_range_m),
            "tick_s": np.float64(tick_s),
        }
        for r in self.robots:
            n = len(self._ticks[r])
            beams = self._ranges[r][0].size if n else 0
            arrays[f"{r}/tick"] = np.asarray(self._ticks[r], dtype=np.int64)
            arrays[f"{r}/ranges"] = (
                np.stack(self._ranges[r]) if n else np.zeros((0, beams), np.float32)
            )
            arrays[f"{r}/odom"] = np.asarray(self._odom[r], dtype=np.float64).reshape(n, 3)
            if self.truth is not None:
                arrays[f"{r}/truth"] = np.asarray(self._true[r], dtype=np.float64).reshape(n, 3)
        path = nodes / SCANS_FILE
        np.savez_compressed(path, **arrays)
        return path
