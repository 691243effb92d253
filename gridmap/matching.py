"""Matching points against occupancy fields: a likelihood field and a smoothed occupied-cell
field, bilinear lookup, a brute-force correlative search over a small pose window and
Gauss-Newton refinement (as Hector SLAM). Points and poses are in array cell units of the field."""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy import ndimage

from gridmap.cells import LOGODDS
from gridmap.grid import Grid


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
def _field_sums(field, px, py, x, y, th):
    """(sum of M, sum of (1 - M)^2) over the points placed at pose (x, y, th) (cell units)."""
    c = math.cos(th)
    s = math.sin(th)
    total = 0.0
    residual = 0.0
    for k in range(px.shape[0]):
        v, _, _ = _bilinear(field, x + c * px[k] - s * py[k], y + s * px[k] + c * py[k])
        total += v
        residual += (1.0 - v) * (1.0 - v)
    return total, residual


@njit(cache=True)
def score_points(field, px, py, x, y, th):
    """Sum of the field at the scan points placed at pose (x, y, th) (array cell units)."""
    return _field_sums(field, px, py, x, y, th)[0]


@njit(cache=True)
def correlative_search(field, px, py, x0, y0, th0, half_cells, n_th, step_th):
    best = -1.0
    bx, by, bth = x0, y0, th0
    for a in range(-n_th, n_th + 1):
        th = th0 + a * step_th
        for i in range(-half_cells, half_cells + 1):
            for j in range(-half_cells, half_cells + 1):
                sc = score_points(field, px, py, x0 + i, y0 + j, th)
                if sc > best:
                    best = sc
                    bx, by, bth = x0 + i, y0 + j, th
    return bx, by, bth, best


@njit(cache=True)
def _cost(field, px, py, x, y, th):
    return _field_sums(field, px, py, x, y, th)[1]


@njit(cache=True)
def gauss_newton(field, px, py, x, y, th, iterations):
    """Minimise sum (1 - M(T p))^2 over (x, y, th) by Levenberg-Marquardt steps that are kept
    only when they lower the cost; returns the refined pose."""
    lam = 1e-2
    cost = _cost(field, px, py, x, y, th)
    for _ in range(iterations):
        H = np.zeros((3, 3))
        b = np.zeros(3)
        c = math.cos(th)
        s = math.sin(th)
        for k in range(px.shape[0]):
            v, gx, gy = _bilinear(field, x + c * px[k] - s * py[k], y + s * px[k] + c * py[k])
            J = np.array((gx, gy, gx * (-s * px[k] - c * py[k]) + gy * (c * px[k] - s * py[k])))
            e = 1.0 - v
            for i in range(3):
                b[i] += J[i] * e
                for j in range(3):
                    H[i, j] += J[i] * J[j]
        improved = False
        for _try in range(8):
            A = H.copy()
            for d in range(3):
                A[d, d] += lam * (H[d, d] + 1e-9)
            step = np.linalg.solve(A, b)
            nx, ny, nth = x + step[0], y + step[1], th + step[2]
            new_cost = _cost(field, px, py, nx, ny, nth)
            if new_cost < cost:
                x, y, th, cost = nx, ny, nth, new_cost
                lam = max(lam / 3.0, 1e-6)
                improved = True
                break
            lam *= 4.0
        if not improved or (abs(step[0]) + abs(step[1]) < 1e-3 and abs(step[2]) < 1e-5):
            break
    return x, y, th


def occupancy_field(grid: Grid, x_m: float, y_m: float, reach_m: float, sigma_cells: float,
                    min_occupied: int) -> tuple[np.ndarray | None, int, int]:
    """Likelihood field (likelihood_field) of the occupied grid cells within reach_m of (x, y).

    Returns (field (H, W) float64, i0, j0 of its cell (0, 0)), or (None, 0, 0) when fewer than
    min_occupied cells are occupied there.
    """
    res = grid.spec.resolution_m
    h, w = grid.shape
    if not (h and w):
        return None, 0, 0
    reach = int(math.ceil(reach_m / res)) + 4
    ci, cj = int(math.floor(x_m / res)), int(math.floor(y_m / res))
    c0, c1 = max(ci - reach - grid.i0, 0), min(ci + reach - grid.i0, w)
    r0, r1 = max(cj - reach - grid.j0, 0), min(cj + reach - grid.j0, h)
    if c0 >= c1 or r0 >= r1:
        return None, 0, 0
    occ = (grid["value"][r0:r1, c0:c1] >= LOGODDS.occupied_at) & \
        (grid["known"][r0:r1, c0:c1] > 0)
    if int(occ.sum()) < min_occupied:
        return None, 0, 0
    return likelihood_field(occ, sigma_cells), grid.i0 + c0, grid.j0 + r0


def likelihood_field(occupied: np.ndarray, sigma_cells: float) -> np.ndarray:
    """exp(-d^2 / 2 sigma^2) of each cell's distance d [cells] to the nearest occupied cell:
    1 on every occupied cell. Unlike a blurred indicator its peak stays on the cells a wall's
    returns fall in however thick the wall is mapped, so matches are not pulled into the
    middle of thick walls (on a true-pose map: 5 mm median error against 8 mm)."""
    d = ndimage.distance_transform_edt(~occupied)
    return np.exp(-0.5 * (d / sigma_cells) ** 2)


def smooth_occupancy(occupied: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Gaussian-blurred occupied indicator scaled so the centre line of a straight one-cell wall
    is 1 (clipped at 1): points on walls score about 1 and Gauss-Newton residuals vanish."""
    field = ndimage.gaussian_filter(occupied.astype(np.float64), sigma_cells)
    return np.minimum(field * math.sqrt(2 * math.pi) * sigma_cells, 1.0)
