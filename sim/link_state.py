"""Reachability of each robot from the base station, from true positions (docs/concepts.md:
Fleet bandwidth).

Only the sim knows where robots truly are, so it decides each tick whether a robot's link to
the base station holds: within range, and optionally with no wall of the truth raster between.
"""

from __future__ import annotations

import math

import numpy as np

from fleetmap.gridmap.scoring import TruthRaster


def line_of_sight(truth: TruthRaster, a_xy: tuple[float, float], b_xy: tuple[float, float]) -> bool:
    """No occupied truth cell on the segment a-b (sampled every half cell; the end cells are
    not checked, so a base station or robot touching a wall still sees along it)."""
    res = truth.resolution_m
    length = math.dist(a_xy, b_xy)
    n = max(2, int(math.ceil(length / (0.5 * res))) + 1)
    t = np.linspace(0.0, 1.0, n)[1:-1]
    x = a_xy[0] + t * (b_xy[0] - a_xy[0])
    y = a_xy[1] + t * (b_xy[1] - a_xy[1])
    rows = np.floor(y / res).astype(np.int64) - truth.j0
    cols = np.floor(x / res).astype(np.int64) - truth.i0
    h, w = truth.occupied.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    if not inside.all():
        return False  # outside the world: no link through it
    return not truth.occupied[rows, cols].any()


def reachable(
    truth: TruthRaster,
    base_xy: tuple[float, float],
    robot_xy: tuple[float, float],
    range_m: float,
    need_line_of_sight: bool,
) -> tuple[bool, float]:
    """(link up, distance to the base [m]) for one robot; range_m 0 means no range limit."""
    d = math.dist(base_xy, robot_xy)
    if range_m > 0 and d > range_m:
        return False, d
    if need_line_of_sight and not line_of_sight(truth, base_xy, robot_xy):
        return False, d
    return True, d
