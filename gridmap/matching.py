"""Matching points against occupancy fields: a likelihood field and a smoothed occupied-cell
field, bilinear lookup, correlative searches over pose windows (exact: each gives the answer of
scoring every pose, branch and bound over a small window, and over a wide one by blocks of
offsets as Cartographer's) and Gauss-Newton refinement (as Hector SLAM). Points and poses are in
array cell units of the field."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import LOGODDS
from fleetmap.gridmap.distance import squared_distance_cells
from fleetmap.gridmap.grid import Grid

EXP_ZERO_AT = 760.0  # exp(-x) is 0.0 in float64 for every x above this (745.2 and up)


@njit(cache=True)
def solve3(A, b):
    """x with A x = b for a 3 x 3 A, by Gaussian elimination with partial pivoting.

    Not np.linalg.solve: that goes through LAPACK in OpenBLAS, which picks its kernels by the
    CPU (SkylakeX, Haswell, Zen, ...), and their last bits differ, so a scan matcher using it
    would give different poses on different machines. Plain float64 operations give the same
    bits on every IEEE machine. Raises ValueError when A is singular.
    """
    M = A.copy()
    v = b.copy()
    for col in range(3):
        p = col
        for r in range(col + 1, 3):
            if abs(M[r, col]) > abs(M[p, col]):
                p = r
        if M[p, col] == 0.0:
            raise ValueError("singular 3 x 3 system")
        if p != col:
            for c in range(3):
                M[col, c], M[p, c] = M[p, c], M[col, c]
            v[col], v[p] = v[p], v[col]
        for r in range(col + 1, 3):
            f = M[r, col] / M[col, col]
            for c in range(col, 3):
                M[r, c] -= f * M[col, c]
            v[r] -= f * v[col]
    x = np.empty(3)
    for r in range(2, -1, -1):
        s = v[r]
        for c in range(r + 1, 3):
            s -= M[r, c] * x[c]
        x[r] = s / M[r, r]
    return x


@njit(cache=True, inline="always")
def _placed(px, py, x, y, c, s):
    """Point (px, py) of a scan placed at pose (x, y, angle with cosine c and sine s)."""
    return x + c * px - s * py, y + s * px + c * py


@njit(cache=True, inline="always")
def _placement_gradient(gx, gy, px, py, c, s):
    """The gradient over the pose (x, y, angle) of a function of point (px, py) placed at the
    pose (angle with cosine c and sine s), given its gradient (gx, gy) at the placed point. A
    tuple, not an array: it is taken for every point of every iteration, and numba would
    allocate each array on the heap."""
    return (gx, gy, gx * (-s * px - c * py) + gy * (c * px - s * py))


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
        wx, wy = _placed(px[k], py[k], x, y, c, s)
        v, _, _ = _bilinear(field, wx, wy)
        total += v
        residual += (1.0 - v) * (1.0 - v)
    return total, residual


@njit(cache=True)
def score_points(field, px, py, x, y, th):
    """Sum of the field at the scan points placed at pose (x, y, th) (array cell units)."""
    return _field_sums(field, px, py, x, y, th)[0]


# Points scored between two looks at correlative_search's bound: a look costs a few flops.
BOUND_EVERY = 16


@njit(cache=True)
def _bounded_score(field, cpx, spx, cpy, spy, x, y, v_max, floor):
    """score_points at (x, y) of the points rotated (cos th px, sin th px, cos th py, sin th py:
    the same products, so the same sum), or -inf as soon as the points left, each worth at
    most v_max, cannot lift the sum to floor."""
    n = cpx.shape[0]
    total = 0.0
    slack = 1e-9 * n  # above any rounding of the rest of the sum
    for k in range(n):
        if k % BOUND_EVERY == 0 and total + (n - k) * v_max + slack < floor:
            return -math.inf
        v, _, _ = _bilinear(field, x + cpx[k] - spy[k], y + spx[k] + cpy[k])
        total += v
    return total


@njit(cache=True)
def correlative_search(field, px, py, x0, y0, th0, half_cells, n_th, step_th, field_max):
    """The pose of the window (x0 + i, y0 + j, th0 + a step_th), |i|, |j| <= half_cells and
    |a| <= n_th, of the highest score_points (the first in this loop order on ties), and that
    score; field_max: no field value is larger.

    Branch and bound, with the answer of the exhaustive search: the window's centre scores S
    first, a lower bound of the best; a pose whose partial sum plus field_max for each point
    left stays below S, or cannot exceed the best so far, cannot be the answer and is left."""
    v_max = field_max * (1.0 + 1e-12) + 1e-12  # bilinear weights may sum to 1 + ulp
    c, s = math.cos(th0), math.sin(th0)
    seed = _bounded_score(field, c * px, s * px, c * py, s * py, x0, y0, v_max, -math.inf)
    best = -1.0
    bx, by, bth = x0, y0, th0
    for a in range(-n_th, n_th + 1):
        th = th0 + a * step_th
        c, s = math.cos(th), math.sin(th)
        cpx, spx, cpy, spy = c * px, s * px, c * py, s * py
        for i in range(-half_cells, half_cells + 1):
            for j in range(-half_cells, half_cells + 1):
                # Not below the seed, and > best: equal to best would not replace it.
                floor = max(seed, math.nextafter(best, math.inf))
                sc = _bounded_score(field, cpx, spx, cpy, spy, x0 + i, y0 + j, v_max, floor)
                if sc > best:
                    best = sc
                    bx, by, bth = x0 + i, y0 + j, th
    return bx, by, bth, best


# volume_best's translation blocks: BLOCK_CELLS x BLOCK_CELLS offsets share one bound, and
# so do SUBBLOCK_CELLS x SUBBLOCK_CELLS ones within a block.
BLOCK_CELLS = 8
SUBBLOCK_CELLS = 4
# Cells a block's placements of one point may touch, along x or y: its offsets, the bilinear
# neighbour, and one each side for the rounding of the placement.
BLOCK_REACH = BLOCK_CELLS + 3
SUBBLOCK_REACH = SUBBLOCK_CELLS + 3


def window_maxima(field: np.ndarray, size: int) -> np.ndarray:
    """M[R, C] = the largest field value in rows R - size .. R - 1 and columns C - size .. C - 1,
    0.0 where those lie outside the field (whose values are >= 0); shape (H + size, W + size)."""
    from scipy import ndimage  # here, not at the top: 0.5 s of start-up a node that never matches

    padded = np.pad(field, size)  # zeros on every side
    # maximum_filter1d's window at x with origin -(size // 2) is x .. x + size - 1; padded index
    # x = R is field row R - size.
    out = ndimage.maximum_filter1d(padded, size, axis=0, origin=-(size // 2), mode="constant")
    out = ndimage.maximum_filter1d(out, size, axis=1, origin=-(size // 2), mode="constant")
    return np.ascontiguousarray(out[: field.shape[0] + size, : field.shape[1] + size])


@njit(cache=True)
def _block_bound(maxima, reach, cpx, spx, cpy, spy, x, y):
    """At least the score_points of every pose (x + i, y + j, th), 0 <= i, j < reach - 3 (a
    block's side in offsets), of the points rotated by th (as in _bounded_score); maxima:
    window_maxima(field, reach), reach: BLOCK_REACH or SUBBLOCK_REACH."""
    h, w = maxima.shape
    n = cpx.shape[0]
    total = 0.0
    for k in range(n):
        c = int(math.floor(x + cpx[k] - spy[k] - 0.5)) - 1  # first column the placements touch
        r = int(math.floor(y + spx[k] + cpy[k] - 0.5)) - 1
        total += maxima[min(max(r + reach, 0), h - 1), min(max(c + reach, 0), w - 1)]
    # bilinear weights may sum to 1 + ulp; the float sums may round either way
    return total * (1.0 + 1e-12) + 1e-9 * n + 1e-12 * n


@njit(cache=True)
def volume_best(
    field, maxima, fine_maxima, px, py, x0, y0, th0, half_cells, n_th, step_th, field_max, among
):
    """The largest score_points among the poses (x0 + i, y0 + j, th0 + a step_th), |i|, |j| <=
    half_cells and |a| <= n_th, where among[a + n_th, j + half_cells, i + half_cells] holds,
    and that index (a, j, i) into the volume of all their scores: the first in that volume's
    order with the largest score, as np.argmax of it gives; (-1, -1, -1, -1.0) when among holds
    nowhere.

    Branch and bound: each block of BLOCK_CELLS x BLOCK_CELLS offsets of an angle gets an upper
    bound of its scores from the field's maxima over the cells it may touch (maxima:
    window_maxima(field, BLOCK_REACH); fine_maxima the same for SUBBLOCK_REACH).
    Blocks are searched best bound first: once a bound falls below the best score, no later
    block can hold it. A block's sub-blocks are bounded alike, and in a sub-block a pose whose
    partial sum cannot reach the best is left as in correlative_search; one that ties the best
    is scored in full, for its index. Two searches of one window (the best, then the best far
    from it) share volume_bounds' work: call it once and volume_search for each."""
    rotated, bounds = volume_bounds(maxima, px, py, x0, y0, th0, half_cells, n_th, step_th)
    return volume_search(
        field, fine_maxima, rotated, bounds, x0, y0, half_cells, n_th, field_max, among
    )


@njit(cache=True)
def volume_bounds(maxima, px, py, x0, y0, th0, half_cells, n_th, step_th):
    """volume_best's first step: the rotated points of every angle, (angles, 4, points): cos
    px, sin px, cos py, sin py, and the upper bound of every block, by angle, row, column."""
    n_off = 2 * half_cells + 1
    n_ang = 2 * n_th + 1
    nb = (n_off + BLOCK_CELLS - 1) // BLOCK_CELLS
    n = px.shape[0]
    rotated = np.empty((n_ang, 4, n))
    bounds = np.empty(n_ang * nb * nb)
    for a in range(n_ang):
        th = th0 + (a - n_th) * step_th
        c, s = math.cos(th), math.sin(th)
        for k in range(n):
            rotated[a, 0, k] = c * px[k]
            rotated[a, 1, k] = s * px[k]
            rotated[a, 2, k] = c * py[k]
            rotated[a, 3, k] = s * py[k]
        for jb in range(nb):
            for ib in range(nb):
                bounds[(a * nb + jb) * nb + ib] = _block_bound(
                    maxima,
                    BLOCK_REACH,
                    rotated[a, 0],
                    rotated[a, 1],
                    rotated[a, 2],
                    rotated[a, 3],
                    x0 + (ib * BLOCK_CELLS - half_cells),
                    y0 + (jb * BLOCK_CELLS - half_cells),
                )
    return rotated, bounds


@njit(cache=True)
def volume_search(field, fine_maxima, rotated, bounds, x0, y0, half_cells, n_th, field_max, among):
    """volume_best's search, on volume_bounds' rotated points and block bounds of the same
    window (x0, y0, half_cells, n_th)."""
    v_max = field_max * (1.0 + 1e-12) + 1e-12
    n_off = 2 * half_cells + 1
    n_ang = 2 * n_th + 1
    nb = (n_off + BLOCK_CELLS - 1) // BLOCK_CELLS
    per = BLOCK_CELLS // SUBBLOCK_CELLS  # sub-blocks along a block's side
    best = -1.0
    best_index = n_ang * n_off * n_off
    fine = np.empty(per * per)
    for q in np.argsort(-bounds):
        if bounds[q] < best:
            break
        a, jb, ib = q // (nb * nb), (q // nb) % nb, q % nb
        cpx, spx, cpy, spy = rotated[a, 0], rotated[a, 1], rotated[a, 2], rotated[a, 3]
        for u in range(per):
            for v in range(per):
                fine[u * per + v] = _block_bound(
                    fine_maxima,
                    SUBBLOCK_REACH,
                    cpx,
                    spx,
                    cpy,
                    spy,
                    x0 + (ib * BLOCK_CELLS + v * SUBBLOCK_CELLS - half_cells),
                    y0 + (jb * BLOCK_CELLS + u * SUBBLOCK_CELLS - half_cells),
                )
        for f in np.argsort(-fine):
            if fine[f] < best:
                break
            j_lo = jb * BLOCK_CELLS + (f // per) * SUBBLOCK_CELLS
            i_lo = ib * BLOCK_CELLS + (f % per) * SUBBLOCK_CELLS
            for j in range(j_lo, min(j_lo + SUBBLOCK_CELLS, n_off)):
                for i in range(i_lo, min(i_lo + SUBBLOCK_CELLS, n_off)):
                    if not among[a, j, i]:
                        continue
                    sc = _bounded_score(
                        field,
                        cpx,
                        spx,
                        cpy,
                        spy,
                        x0 + (i - half_cells),
                        y0 + (j - half_cells),
                        v_max,
                        best,
                    )
                    index = (a * n_off + j) * n_off + i
                    if sc > best or (sc == best and index < best_index):
                        best, best_index = sc, index
    if best_index == n_ang * n_off * n_off:
        return -1, -1, -1, -1.0
    return best_index // (n_off * n_off), (best_index // n_off) % n_off, best_index % n_off, best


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
            wx, wy = _placed(px[k], py[k], x, y, c, s)
            v, gx, gy = _bilinear(field, wx, wy)
            J = _placement_gradient(gx, gy, px[k], py[k], c, s)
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
            step = solve3(A, b)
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


def occupied_window(
    grid: Grid, x_m: float, y_m: float, reach_m: float
) -> tuple[np.ndarray, int, int, tuple[slice, slice]] | None:
    """The occupied cells of the grid within reach_m of (x, y), as a window.

    Returns (occupied (H, W) bool, lattice i0, j0 of its cell (0, 0), the window's (rows, cols)
    slices of the grid's arrays), or None when the window is empty.
    """
    res = grid.spec.resolution_m
    h, w = grid.shape
    if not (h and w):
        return None
    reach = int(math.ceil(reach_m / res)) + 4
    ci, cj = int(math.floor(x_m / res)), int(math.floor(y_m / res))
    c0, c1 = max(ci - reach - grid.i0, 0), min(ci + reach - grid.i0, w)
    r0, r1 = max(cj - reach - grid.j0, 0), min(cj + reach - grid.j0, h)
    if c0 >= c1 or r0 >= r1:
        return None
    window = (slice(r0, r1), slice(c0, c1))
    occ = (grid["value"][window] >= LOGODDS.occupied_at) & (grid["known"][window] > 0)
    return occ, grid.i0 + c0, grid.j0 + r0, window


def likelihood_field(occupied: np.ndarray, sigma_cells: float) -> np.ndarray:
    """exp(-d^2 / 2 sigma^2) of each cell's distance d [cells] to the nearest occupied cell:
    1 on every occupied cell. Unlike a blurred indicator its peak stays on the cells a wall's
    returns fall in however thick the wall is mapped, so matches are not pulled into the
    middle of thick walls (on a true-pose map: 5 mm median error against 8 mm)."""
    squared = squared_distance_cells(occupied)
    # The exp of each squared distance once, from a table; past EXP_ZERO_AT the value is 0.0.
    size = min(int(squared.max()) + 1, int(math.ceil(2.0 * sigma_cells**2 * EXP_ZERO_AT)) + 1)
    table = _gaussian_table(size, sigma_cells)
    return table[np.where((squared < 0) | (squared >= size), size, squared)]


@njit(cache=True)
def _gaussian_table(size, sigma_cells):
    """exp(-d^2 / 2 sigma^2) for d = sqrt(0), ..., sqrt(size - 1), then a 0.0. In numba, whose
    exp is the C library's: NumPy's own exp takes an AVX-512 code path where the CPU has one,
    and its last bits differ from those of other machines."""
    table = np.zeros(size + 1)
    for k in range(size):
        q = math.sqrt(k) / sigma_cells
        table[k] = math.exp(-0.5 * (q * q))
    return table


class PointsField:
    """A likelihood field of scan hits (x, y [m], one frame), to match scans against over a
    wide window: a submap of a few scans rather than a whole map.

    margin_m : room around the hits, so a match may move a scan this far out of them.
    views : each hit's unit vector towards the sensor that saw it (x, y), if known.
    """

    def __init__(
        self,
        xs_m: np.ndarray,
        ys_m: np.ndarray,
        resolution_m: float,
        sigma_cells: float,
        margin_m: float,
        views: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        if xs_m.size == 0:
            raise ValueError("a points field needs at least one point")
        self.res = resolution_m
        ci = np.floor(xs_m / resolution_m).astype(np.int64)
        cj = np.floor(ys_m / resolution_m).astype(np.int64)
        margin = int(math.ceil(margin_m / resolution_m)) + 2
        self.i0, self.j0 = int(ci.min()) - margin, int(cj.min()) - margin
        occupied = np.zeros(
            (int(cj.max()) - self.j0 + margin + 1, int(ci.max()) - self.i0 + margin + 1), bool
        )
        occupied[cj - self.j0, ci - self.i0] = True
        self.occupied = occupied
        self.field = likelihood_field(occupied, sigma_cells)
        self.field_max = float(self.field.max())
        self.maxima = window_maxima(self.field, BLOCK_REACH)
        self.fine_maxima = window_maxima(self.field, SUBBLOCK_REACH)
        self.centre = (float(xs_m.mean()), float(ys_m.mean()))
        # Where in its cell each hit fell, for refine()'s point-to-line fit.
        at = (cj - self.j0, ci - self.i0)
        self.sum_x = np.zeros(occupied.shape, np.float32)
        self.sum_y = np.zeros(occupied.shape, np.float32)
        self.hits = np.zeros(occupied.shape, np.int32)
        np.add.at(self.sum_x, at, (xs_m / resolution_m - ci).astype(np.float32))
        np.add.at(self.sum_y, at, (ys_m / resolution_m - cj).astype(np.float32))
        np.add.at(self.hits, at, 1)
        self.views = (NO_VIEWS, NO_VIEWS)
        if views is not None:  # refine() then pairs points only with walls facing them
            self.views = tuple(np.zeros(occupied.shape, np.float32) for _ in range(2))
            for summed, v in zip(self.views, views, strict=True):
                np.add.at(summed, at, v.astype(np.float32))

    def match(
        self,
        px_m: np.ndarray,
        py_m: np.ndarray,
        guess: tuple[float, float, float],
        window_m: float,
        window_rad: float,
        step_rad: float,
        apart_m: float | None = None,
        apart_rad: float = 0.0,
        rival_from: float = -math.inf,
    ) -> tuple[tuple[float, float, float], float, float]:
        """Best pose of the points (x, y [m] in their own frame) within window_m and window_rad
        of guess (the best of every pose's score, then Gauss-Newton), its score: the mean field
        value at the points (0..1; 1 when every point lies on a hit), and, with apart_m, the best
        score of the window's poses more than apart_m or apart_rad from the best one (0 without):
        a corridor, whose scans fit anywhere along it, scores nearly as well there.

        That second search costs about as much as the first, so it runs only when the match
        scores rival_from or more; below it the match's own score stands in for the rival (no
        margin at all), for callers that reject such a match anyway."""
        px, py = px_m / self.res, py_m / self.res
        x0, y0 = guess[0] / self.res - self.i0, guess[1] / self.res - self.j0
        half = max(1, int(round(window_m / self.res)))
        n_th = int(round(window_rad / step_rad))
        # The window's best pose, then the best score far from it.
        shape = (2 * n_th + 1, 2 * half + 1, 2 * half + 1)
        rotated, bounds = volume_bounds(self.maxima, px, py, x0, y0, guess[2], half, n_th, step_rad)
        search = (self.field, self.fine_maxima, rotated, bounds, x0, y0, half, n_th, self.field_max)
        a, j, i, _ = volume_search(*search, np.ones(shape, bool))
        x, y, th = gauss_newton(
            self.field, px, py, x0 + i - half, y0 + j - half, guess[2] + (a - n_th) * step_rad, 10
        )
        score = float(score_points(self.field, px, py, x, y, th)) / max(px.size, 1)
        rival = 0.0
        if apart_m is not None and score < rival_from:
            rival = score
        elif apart_m is not None:
            aa, jj, ii = np.ogrid[: shape[0], : shape[1], : shape[2]]
            far = (np.hypot(ii - i, jj - j) * self.res > apart_m) | (
                np.abs(aa - a) * step_rad > apart_rad
            )
            rival = max(volume_search(*search, far)[3], 0.0) / max(px.size, 1)
        return (
            (
                (x + self.i0) * self.res,
                (y + self.j0) * self.res,
                math.atan2(math.sin(th), math.cos(th)),
            ),
            score,
            rival,
        )

    def refine(
        self,
        px_m: np.ndarray,
        py_m: np.ndarray,
        pose: tuple[float, float, float],
        hold_m: float,
        point_sigma_m: float,
        max_gap_cells: float = 2.0,
        iterations: int = 10,
    ) -> tuple[tuple[float, float, float], float]:
        """The points' pose fitted to the hits' walls (point to line, on where in its cell each
        hit fell) from pose, a match() result, held towards it with a sigma of hold_m; and the
        share of the points within max_gap_cells of a hit. A likelihood field peaks on cell
        centres, so match() alone is off by up to about half a cell and a few tenths of a
        degree: too coarse for a loop edge between poses a chain of scan matches already
        holds to a centimetre."""
        res = self.res
        x0, y0 = pose[0] / res - self.i0, pose[1] / res - self.j0
        prior = pose_prior(x0, y0, pose[2], (res / hold_m) ** 2, 0.0)
        x, y, th, near = point_to_line(
            self.occupied,
            self.sum_x,
            self.sum_y,
            self.hits,
            *self.views,
            px_m / res,
            py_m / res,
            x0,
            y0,
            pose[2],
            iterations,
            max_gap_cells,
            (res / point_sigma_m) ** 2,
            prior,
            NormalCache().take(self.occupied.shape),
        )
        return (
            (x + self.i0) * res,
            (y + self.j0) * res,
            math.atan2(math.sin(th), math.cos(th)),
        ), near / max(px_m.size, 1)

    def information(
        self,
        px_m: np.ndarray,
        py_m: np.ndarray,
        pose: tuple[float, float, float],
        max_gap_cells: float = 2.0,
    ) -> np.ndarray:
        """line_information of the points at pose, in metres and radians: (3, 3)."""
        res = self.res
        H = line_information(
            self.occupied,
            self.sum_x,
            self.sum_y,
            self.hits,
            *self.views,
            px_m / res,
            py_m / res,
            pose[0] / res - self.i0,
            pose[1] / res - self.j0,
            pose[2],
            max_gap_cells,
        )
        scale = np.array([1 / res, 1 / res, 1.0])  # d(cells)/d(m) of x and y
        return H * np.outer(scale, scale)


def smooth_occupancy(occupied: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Gaussian-blurred occupied indicator scaled so the centre line of a straight one-cell wall
    is 1 (clipped at 1): points on walls score about 1 and Gauss-Newton residuals vanish."""
    from scipy import ndimage  # here: see window_maxima

    field = ndimage.gaussian_filter(occupied.astype(np.float64), sigma_cells)
    return np.minimum(field * math.sqrt(2 * math.pi) * sigma_cells, 1.0)


# --- point-to-line refinement on sub-cell wall points ---------------------------------------
# A likelihood field peaks on cell centres, so a wall seen 2 cm inside its cells pulls every
# scan 2 cm off it (a scan matched against a one-scan map of a room: 1.0-1.4 cm and 0.2-0.4 deg
# from the true pose). Keeping where in each cell its hits fell, and the line the neighbouring
# cells' hits make, lets the refinement fit the scan to the walls themselves.
#
# A wall 0.1 m thick has its two faces two cells apart, within the pairing reach: a robot going
# through a door sees the far face of the wall beside it for the first time, and the points on
# it, paired with the near face it mapped from the corridor, pull its estimate back by the
# wall's thickness. So each cell also keeps the sum of its hits' views (unit vectors from the
# hit towards the sensor), and a point pairs only with cells seen from its side.
VIEW_AGREEMENT = 0.3  # |mean view| below this: hits from both sides, no single surface
# point_to_line keeps each point's wall until the pose may have moved a point this far
# [cells] since they were paired: the last iterations' steps are far below a cell, and pairing
# (a search of the cells around every point) is most of an iteration's work.
PAIRS_HELD_CELLS = 0.05
NO_VIEWS = np.zeros((0, 0), np.float32)  # views not kept: every cell pairs with every point


@njit(cache=True, inline="always")
def _mean_hit(sum_x, sum_y, hits, r, c):
    """The mean hit of cell (r, c), in array cell units (its centre when it has no hit)."""
    n = hits[r, c]
    return c + (sum_x[r, c] / n if n > 0 else 0.5), r + (sum_y[r, c] / n if n > 0 else 0.5)


@njit(cache=True, inline="always")
def _views_agree(view_x, view_y, hits, r, c, tx, ty):
    """Whether cell (r, c)'s hits were seen from about direction (tx, ty): its summed views
    agree among themselves (a cell hit from both faces of a thin wall mixes two surfaces) and
    lie within 90 deg of it. True where the views are not kept (empty arrays) or unknown (a
    zero sum: a map taken over without its scans)."""
    if view_x.shape[0] == 0:
        return True
    vx = view_x[r, c]
    vy = view_y[r, c]
    if vx == 0.0 and vy == 0.0:
        return True
    if vx * vx + vy * vy < (VIEW_AGREEMENT * hits[r, c]) ** 2:
        return False
    return vx * tx + vy * ty > 0.0


@njit(cache=True, inline="always")
def _faces(view_x, view_y, hits, r, c, nx, ny, tx, ty):
    """Whether the surface of cell (r, c), with unit normal (nx, ny), faces a sensor in
    direction (tx, ty) from it: its hits' views agree and lie on the sensor's side of the
    surface, i.e. within 90 deg of that direction projected on the normal (a slanted view is
    on the same side as the normal though it may be more than 90 deg from another slanted
    view of the same face). A cell on no line (normal (0, 0)) is fitted to by no point: it
    faces every one."""
    if nx == 0.0 and ny == 0.0:
        return True
    across = nx * tx + ny * ty
    return _views_agree(view_x, view_y, hits, r, c, across * nx, across * ny)


@njit(cache=True)
def _cell_normal(occupied, sum_x, sum_y, hits, view_x, view_y, r, c):
    """The unit normal of the line through the mean hits of the occupied cells in the 3 x 3
    around cell (r, c) (clipped to the window) that were seen from the same side as it (all of
    them when its side is unknown), or (0, 0) where they make none."""
    h, w = occupied.shape
    tx = view_x[r, c] if view_x.shape[0] > 0 else 0.0
    ty = view_y[r, c] if view_x.shape[0] > 0 else 0.0
    sided = tx != 0.0 or ty != 0.0  # the cell's own views known: neighbours on its side only
    k = 0
    mx = my = 0.0
    for rr in range(max(r - 1, 0), min(r + 2, h)):
        for cc in range(max(c - 1, 0), min(c + 2, w)):
            if occupied[rr, cc] and (
                not sided or _views_agree(view_x, view_y, hits, rr, cc, tx, ty)
            ):
                px, py = _mean_hit(sum_x, sum_y, hits, rr, cc)
                k += 1
                mx += px
                my += py
    if k < 3:
        return 0.0, 0.0
    mx /= k
    my /= k
    cxx = cxy = cyy = 0.0
    for rr in range(max(r - 1, 0), min(r + 2, h)):
        for cc in range(max(c - 1, 0), min(c + 2, w)):
            if occupied[rr, cc] and (
                not sided or _views_agree(view_x, view_y, hits, rr, cc, tx, ty)
            ):
                px, py = _mean_hit(sum_x, sum_y, hits, rr, cc)
                dx = px - mx
                dy = py - my
                cxx += dx * dx
                cxy += dx * dy
                cyy += dy * dy
    # A line: one eigenvalue of the points' scatter well below the other.
    spread = math.sqrt((cxx - cyy) ** 2 + 4 * cxy * cxy)
    if 0.5 * (cxx + cyy - spread) < 0.1 * 0.5 * (cxx + cyy + spread):
        phi = 0.5 * math.atan2(2 * cxy, cxx - cyy)  # the line's direction
        return -math.sin(phi), math.cos(phi)
    return 0.0, 0.0


@njit(cache=True)
def wall_lines(occupied, sum_x, sum_y, hits, view_x, view_y):
    """What point_to_line fits to, over a whole window of cells (array cell units); it works
    each cell out only where a scan point comes near it, from the same rule.

    occupied : (H, W) bool, the cells to fit to; sum_x, sum_y, hits : per cell the sums of the
    hits' positions within the cell (0..1 from its corner) and their count; view_x, view_y :
    per cell the sums of its hits' unit vectors towards the sensor ((0, 0) arrays: not kept).
    Returns (point_x, point_y: the mean hit of each occupied cell, normal_x, normal_y: the
    unit normal of the line through the occupied cells' points around it, 0 where they make
    none), 0 on free cells.
    """
    h, w = occupied.shape
    point_x = np.zeros((h, w))
    point_y = np.zeros((h, w))
    normal_x = np.zeros((h, w))
    normal_y = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            if occupied[r, c]:
                point_x[r, c], point_y[r, c] = _mean_hit(sum_x, sum_y, hits, r, c)
                normal_x[r, c], normal_y[r, c] = _cell_normal(
                    occupied, sum_x, sum_y, hits, view_x, view_y, r, c
                )
    return point_x, point_y, normal_x, normal_y


def pose_prior(x: float, y: float, th: float, cells_weight: float, rad_weight: float) -> np.ndarray:
    """point_to_line's prior: hold (x, y, th) (cell units) with these weights per squared cell
    and per squared radian of offset."""
    return np.array((x, y, th, cells_weight, rad_weight))


@njit(cache=True, inline="always")
def _normal_at(occupied, sum_x, sum_y, hits, view_x, view_y, normals, r, c):
    """_cell_normal of cell (r, c), worked out once per call into normals (NormalCache.take):
    most of a window is never near a scan point."""
    normal_x, normal_y, stamp, call = normals
    if stamp[r, c] != call:
        normal_x[r, c], normal_y[r, c] = _cell_normal(
            occupied, sum_x, sum_y, hits, view_x, view_y, r, c
        )
        stamp[r, c] = call
    return normal_x[r, c], normal_y[r, c]


@njit(cache=True)
def _fresh_normals(shape):
    """NormalCache.take's room for one call, made for it (a caller that fits once)."""
    return np.empty(shape), np.empty(shape), np.zeros(shape, np.int64), 1


class NormalCache:
    """Room for the cell normals point_to_line works out, kept from call to call. A caller
    that fits every scan keeps one: fresh window-sized arrays for each call cost more in page
    faults (about 0.5 ms on a 414 x 414 window) than the whole fit after its first pairing."""

    def __init__(self) -> None:
        self._normal_x = np.zeros((0, 0))
        self._normal_y = np.zeros((0, 0))
        self._stamp = np.zeros((0, 0), np.int64)
        self._call = 0

    def take(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Room for one call on a window of shape: (normal_x, normal_y, stamp, the call's
        number); a cell's normal is worked out in this call where stamp holds the number."""
        h, w = shape
        if h > self._stamp.shape[0] or w > self._stamp.shape[1]:
            size = (max(h, self._stamp.shape[0]), max(w, self._stamp.shape[1]))
            self._normal_x, self._normal_y = np.empty(size), np.empty(size)
            self._stamp = np.zeros(size, np.int64)
            self._call = 0
        self._call += 1
        return self._normal_x[:h, :w], self._normal_y[:h, :w], self._stamp[:h, :w], self._call


@njit(cache=True, inline="always")
def _nearest_hit(
    occupied, sum_x, sum_y, hits, view_x, view_y, normals, wx, wy, sx, sy, max_gap, room
):
    """(row, col, x, y) of the occupied cell facing the sensor at (sx, sy) whose mean hit is
    nearest to point (wx, wy) within max_gap cells (of equally near ones the first in row
    order), row -1 when there is none. room: (_candidate_room) scratch for the cells within
    max_gap, tried nearest first, so only those tried need their normals."""
    h, w = occupied.shape
    reach = int(math.ceil(max_gap))
    cc0 = int(math.floor(wx))
    rr0 = int(math.floor(wy))
    best = max_gap * max_gap
    m = 0
    for rr in range(max(rr0 - reach, 0), min(rr0 + reach + 1, h)):
        for cc in range(max(cc0 - reach, 0), min(cc0 + reach + 1, w)):
            if not occupied[rr, cc]:
                continue
            mx, my = _mean_hit(sum_x, sum_y, hits, rr, cc)
            d2 = (wx - mx) ** 2 + (wy - my) ** 2
            if d2 < best:
                room[m, 0] = d2
                room[m, 1] = rr
                room[m, 2] = cc
                room[m, 3] = mx
                room[m, 4] = my
                m += 1
    while m > 0:
        k = 0
        for j in range(1, m):
            if room[j, 0] < room[k, 0]:
                k = j
        rr = int(room[k, 1])
        cc = int(room[k, 2])
        nx, ny = _normal_at(occupied, sum_x, sum_y, hits, view_x, view_y, normals, rr, cc)
        if _faces(view_x, view_y, hits, rr, cc, nx, ny, sx - wx, sy - wy):
            return rr, cc, room[k, 3], room[k, 4]
        for j in range(k, m - 1):  # keep the others in row order
            for f in range(5):
                room[j, f] = room[j + 1, f]
        m -= 1
    return -1, -1, 0.0, 0.0


@njit(cache=True, inline="always")
def _candidate_room(max_gap):
    """_nearest_hit's scratch: a row for each cell within max_gap of a point."""
    side = 2 * int(math.ceil(max_gap)) + 1
    return np.empty((side * side, 5))


@njit(cache=True, inline="always")
def _pair(
    occupied, sum_x, sum_y, hits, view_x, view_y, normals, wx, wy, sx, sy, max_gap, room, out
):
    """Pair point (wx, wy), seen from (sx, sy), with its wall (_nearest_hit): out takes the
    wall's mean hit (x, y) and unit normal (x, y). Returns 0 when no occupied cell faces it
    within max_gap, 1 when the nearest lies on no line (corners, clutter: not fitted), 2 when
    paired."""
    qr, qc, qx, qy = _nearest_hit(
        occupied, sum_x, sum_y, hits, view_x, view_y, normals, wx, wy, sx, sy, max_gap, room
    )
    if qr < 0:
        return 0
    nx, ny = _normal_at(occupied, sum_x, sum_y, hits, view_x, view_y, normals, qr, qc)
    if nx == 0.0 and ny == 0.0:
        return 1
    out[0] = qx
    out[1] = qy
    out[2] = nx
    out[3] = ny
    return 2


@njit(cache=True)
def line_information(occupied, sum_x, sum_y, hits, view_x, view_y, px, py, x, y, th, max_gap):
    """The (3, 3) sum over the points paired at pose (x, y, th) of J J^T, J the gradient of
    the point's distance to its wall's line (point_to_line's Gauss-Newton matrix, unweighted,
    cell units and radians): how well the walls pin each direction of the pose. A corridor's
    parallel walls leave the direction along it nearly unpinned."""
    H = np.zeros((3, 3))
    c = math.cos(th)
    s = math.sin(th)
    normals = _fresh_normals(occupied.shape)
    room = _candidate_room(max_gap)
    for k in range(px.shape[0]):
        wx, wy = _placed(px[k], py[k], x, y, c, s)
        qr, qc, qx, qy = _nearest_hit(
            occupied, sum_x, sum_y, hits, view_x, view_y, normals, wx, wy, x, y, max_gap, room
        )
        if qr < 0:
            continue
        nx, ny = _normal_at(occupied, sum_x, sum_y, hits, view_x, view_y, normals, qr, qc)
        if nx == 0.0 and ny == 0.0:
            continue
        J = _placement_gradient(nx, ny, px[k], py[k], c, s)
        for i in range(3):
            for j in range(3):
                H[i, j] += J[i] * J[j]
    return H


@njit(cache=True)
def point_to_line(
    occupied,
    sum_x,
    sum_y,
    hits,
    view_x,
    view_y,
    px,
    py,
    x,
    y,
    th,
    iterations,
    max_gap,
    point_weight,
    prior,
    normals,
):
    """Gauss-Newton on sum point_weight * (n . (T p - q))^2 + the prior's pull (pose_prior:
    prior[3] x squared cell offset + prior[4] x squared angle offset from its pose): each scan
    point p, placed at pose (x, y, th), is paired with the nearest mean hit q of an occupied
    cell (wall_lines) within max_gap cells whose surface faces the sensor (_faces), and
    measured along that cell's normal n; points
    with no such cell, or whose cell lies on no line (corners, clutter), are left out. A
    cell's normal is worked out when a point is first paired with it (most of the window is
    never near a point), into normals (NormalCache.take of the window's shape). Pairs are
    found again at each iteration unless no point can have moved PAIRS_HELD_CELLS since the
    last pairing. Returns the pose and the number of points within max_gap of an occupied
    cell at the last pairing.

    occupied, sum_x, sum_y, hits, view_x, view_y : the window of cells, as wall_lines takes
    them; px, py : the scan's points in its own frame, the sensor at (0, 0).
    """
    n = px.shape[0]
    pairs = np.zeros((n, 4))  # each point's wall: mean hit (x, y) and unit normal (x, y)
    paired = np.zeros(n, np.bool_)
    reach = 0.0  # the farthest point from the sensor [cells]
    for k in range(n):
        reach = max(reach, math.hypot(px[k], py[k]))
    held_x = held_y = held_th = np.nan  # the pose the pairs were found at
    room = _candidate_room(max_gap)
    near = 0
    for _ in range(iterations):
        H = np.zeros((3, 3))
        b = np.zeros(3)
        c = math.cos(th)
        s = math.sin(th)
        moved = abs(x - held_x) + abs(y - held_y) + abs(th - held_th) * reach
        again = not (moved <= PAIRS_HELD_CELLS)
        if again:
            held_x, held_y, held_th = x, y, th
            near = 0
        used = 0
        for k in range(n):
            wx, wy = _placed(px[k], py[k], x, y, c, s)
            if again:
                found = _pair(
                    occupied,
                    sum_x,
                    sum_y,
                    hits,
                    view_x,
                    view_y,
                    normals,
                    wx,
                    wy,
                    x,
                    y,
                    max_gap,
                    room,
                    pairs[k],
                )
                near += int(found > 0)
                paired[k] = found == 2
            if not paired[k]:
                continue
            qx, qy, nx, ny = pairs[k, 0], pairs[k, 1], pairs[k, 2], pairs[k, 3]
            e = nx * (wx - qx) + ny * (wy - qy)
            J = _placement_gradient(nx, ny, px[k], py[k], c, s)
            for i in range(3):
                b[i] -= point_weight * J[i] * e
                for j in range(3):
                    H[i, j] += point_weight * J[i] * J[j]
            used += 1
        H[0, 0] += prior[3]
        H[1, 1] += prior[3]
        H[2, 2] += prior[4]
        b[0] -= prior[3] * (x - prior[0])
        b[1] -= prior[3] * (y - prior[1])
        b[2] -= prior[4] * (th - prior[2])
        if used < 3:
            break
        for d in range(3):
            H[d, d] += 1e-9
        step = solve3(H, b)
        x += step[0]
        y += step[1]
        th += step[2]
        if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-6:
            break
    return x, y, th, near
