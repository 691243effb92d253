"""Scan-to-map matching: a correlative search in a small window around the odometry prediction,
then Gauss-Newton refinement on a smoothed occupancy field (as Hector SLAM), so each robot's own
map stays crisp despite odometry drift."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gridmap.grid import Grid
from gridmap.matching import correlative_search, gauss_newton, occupancy_field, score_points
from gridmap.transform import Pose2, wrap_angle


@dataclass(frozen=True)
class MatcherConfig:
    window_m: float = 0.15  # translation search half-width [m]
    window_rad: float = math.radians(4.0)  # rotation search half-width
    step_rad: float = math.radians(0.5)
    smoothing_cells: float = 1.0  # Gaussian sigma of the occupancy field [cells]
    beam_stride: int = 2  # use every n-th beam
    min_points: int = 30
    min_occupied_cells: int = 60  # below this the map is too empty to match against
    gauss_newton_iterations: int = 6
    min_fit: float = 0.5  # mean field value at the matched points needed to accept


class ScanMatcher:
    """Estimates the scan pose in the robot's own map from a predicted pose."""

    def __init__(self, config: MatcherConfig = MatcherConfig()):
        self.config = config

    def match(self, grid: Grid, predicted: Pose2, ranges_m: np.ndarray, angles_rad: np.ndarray,
              max_range_m: float) -> tuple[Pose2, bool]:
        """(pose, matched): the matched pose, or the prediction when the map or scan is too
        sparse to match against."""
        c = self.config
        hit = np.isfinite(ranges_m) & (ranges_m > 0) & (ranges_m < max_range_m)
        idx = np.flatnonzero(hit)[::c.beam_stride]
        if idx.size < c.min_points:
            return predicted, False
        res = grid.spec.resolution_m
        field, fi0, fj0 = occupancy_field(grid, predicted[0], predicted[1],
                                          max_range_m + c.window_m, c.smoothing_cells,
                                          c.min_occupied_cells)
        if field is None:
            return predicted, False
        px = (ranges_m[idx] * np.cos(angles_rad[idx])) / res
        py = (ranges_m[idx] * np.sin(angles_rad[idx])) / res
        x0 = predicted[0] / res - fi0
        y0 = predicted[1] / res - fj0
        half = max(1, int(round(c.window_m / res)))
        n_th = max(0, int(round(c.window_rad / c.step_rad)))
        x, y, th, _ = correlative_search(field, px, py, x0, y0, predicted[2], half, n_th,
                                          c.step_rad)
        x, y, th = gauss_newton(field, px, py, x, y, th, c.gauss_newton_iterations)
        if abs(x - x0) > 2 * half or abs(y - y0) > 2 * half or \
                abs(wrap_angle(th - predicted[2])) > 2 * c.window_rad:
            return predicted, False
        # A match that leaves most points off the map is no evidence: keep the odometry.
        if score_points(field, px, py, x, y, th) / px.size < c.min_fit:
            return predicted, False
        return ((x + fi0) * res, (y + fj0) * res, wrap_angle(th)), True
