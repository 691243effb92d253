"""Scan-to-map matching: a correlative search in a small window around the odometry prediction,
then Gauss-Newton refinement on a smoothed occupancy field (as Hector SLAM), so each robot's own
map stays crisp despite odometry drift."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

from gridmap.cells import LOGODDS
from gridmap.grid import Grid
from gridmap.transform import Pose2, wrap_angle


@dataclass(frozen=True)
class MatcherConfig:
    window_m: float = 0.15  # translation search half-width [m]
    window_rad: float = math.radians(4.0)  # rotation search half-width
    step_rad: float = math.radians(0.5)
    smoothing_cells: float = 1.5  # Gaussian sigma of the occupancy field
    beam_stride: int = 2  # use every n-th beam
    min_points: int = 30
    min_occupied_cells: int = 60  # below this the map is too empty to match against
    gauss_newton_iterations: int = 6


@njit(cache=True, inline="always")
def _bilinear(field, fx, fy):
    """Value and gradient (d/dx, d/dy in cell units) of field at array position (fx, fy)."""
    h, w = field.shape
    c = int(math.floor(fx - 0.5))
    r = int(math.floor(fy - 0.5))
    if r < 0 or c < 0 or r + 1 >= h or c + 1 >= w:
        return 0.0, 0.0, 0.0
    tx = fx - 0.5 - c
    ty = fy - 0.5 - r
    v00 = field[r, c]
    v01 = field[r, c + 1]
    v10 = field[r + 1, c]
    v11 = field[r + 1, c + 1]
    v = (1 - ty) * ((1 - tx) * v00 + tx * v01) + ty * ((1 - tx) * v10 + tx * v11)
    gx = (1 - ty) * (v01 - v00) + ty * (v11 - v10)
    gy = (1 - tx) * (v10 - v00) + tx * (v11 - v01)
    return v, gx, gy


@njit(cache=True)
def _score(field, px, py, x, y, th):
    """Sum of the field at the scan points placed at pose (x, y, th) (array cell units)."""
    c = math.cos(th)
    s = math.sin(th)
    total = 0.0
    for k in range(px.shape[0]):
        v, _, _ = _bilinear(field, x + c * px[k] - s * py[k], y + s * px[k] + c * py[k])
        total += v
    return total


@njit(cache=True)
def _correlative_search(field, px, py, x0, y0, th0, half_cells, n_th, step_th):
    best = -1.0
    bx, by, bth = x0, y0, th0
    for a in range(-n_th, n_th + 1):
        th = th0 + a * step_th
        for i in range(-half_cells, half_cells + 1):
            for j in range(-half_cells, half_cells + 1):
                sc = _score(field, px, py, x0 + i, y0 + j, th)
                if sc > best:
                    best = sc
                    bx, by, bth = x0 + i, y0 + j, th
    return bx, by, bth, best


@njit(cache=True)
def _gauss_newton(field, px, py, x, y, th, iterations):
    """Minimise sum (1 - M(T p))^2 over (x, y, th); returns the refined pose."""
    for _ in range(iterations):
        H = np.zeros((3, 3))
        b = np.zeros(3)
        c = math.cos(th)
        s = math.sin(th)
        for k in range(px.shape[0]):
            wx = x + c * px[k] - s * py[k]
            wy = y + s * px[k] + c * py[k]
            v, gx, gy = _bilinear(field, wx, wy)
            dth = gx * (-s * px[k] - c * py[k]) + gy * (c * px[k] - s * py[k])
            J0, J1, J2 = gx, gy, dth
            e = 1.0 - v
            b[0] += J0 * e
            b[1] += J1 * e
            b[2] += J2 * e
            H[0, 0] += J0 * J0
            H[0, 1] += J0 * J1
            H[0, 2] += J0 * J2
            H[1, 1] += J1 * J1
            H[1, 2] += J1 * J2
            H[2, 2] += J2 * J2
        H[1, 0] = H[0, 1]
        H[2, 0] = H[0, 2]
        H[2, 1] = H[1, 2]
        for d in range(3):
            H[d, d] += 1e-6 + 0.1 * H[d, d]  # Levenberg damping
        step = np.linalg.solve(H, b)
        if abs(step[0]) > 1.0 or abs(step[1]) > 1.0 or abs(step[2]) > 0.05:
            break  # a wild step: keep the last pose
        x += step[0]
        y += step[1]
        th += step[2]
        if abs(step[0]) + abs(step[1]) < 1e-3 and abs(step[2]) < 1e-5:
            break
    return x, y, th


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
        field, fi0, fj0 = self._field(grid, predicted, max_range_m)
        if field is None:
            return predicted, False
        px = (ranges_m[idx] * np.cos(angles_rad[idx])) / res
        py = (ranges_m[idx] * np.sin(angles_rad[idx])) / res
        x0 = predicted[0] / res - fi0
        y0 = predicted[1] / res - fj0
        half = max(1, int(round(c.window_m / res)))
        n_th = max(0, int(round(c.window_rad / c.step_rad)))
        x, y, th, _ = _correlative_search(field, px, py, x0, y0, predicted[2], half, n_th,
                                          c.step_rad)
        x, y, th = _gauss_newton(field, px, py, x, y, th, c.gauss_newton_iterations)
        if abs(x - x0) > 2 * half or abs(y - y0) > 2 * half or \
                abs(wrap_angle(th - predicted[2])) > 2 * c.window_rad:
            return predicted, False
        return ((x + fi0) * res, (y + fj0) * res, wrap_angle(th)), True

    def _field(self, grid: Grid, pose: Pose2, max_range_m: float):
        """Smoothed occupied indicator in a window around pose; (field, i0, j0) or (None, 0, 0)."""
        res = grid.spec.resolution_m
        h, w = grid.shape
        if not (h and w):
            return None, 0, 0
        reach = int(math.ceil((max_range_m + self.config.window_m) / res)) + 4
        ci, cj = int(math.floor(pose[0] / res)), int(math.floor(pose[1] / res))
        c0, c1 = max(ci - reach - grid.i0, 0), min(ci + reach - grid.i0, w)
        r0, r1 = max(cj - reach - grid.j0, 0), min(cj + reach - grid.j0, h)
        if c0 >= c1 or r0 >= r1:
            return None, 0, 0
        occ = (grid["logodds"][r0:r1, c0:c1] >= LOGODDS.occupied_at) & \
            (grid["known"][r0:r1, c0:c1] > 0)
        if int(occ.sum()) < self.config.min_occupied_cells:
            return None, 0, 0
        field = ndimage.gaussian_filter(occ.astype(np.float32), self.config.smoothing_cells)
        peak = float(field.max())
        field = (field / peak if peak > 0 else field).astype(np.float64)
        return field, grid.i0 + c0, grid.j0 + r0
