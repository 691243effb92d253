"""What a sensor at a view point of a class map could see.

Information gain: rays leave the point in every direction and stop at the first occupied cell
or at the radius; unknown cells they cross count (walls hide what is behind them, so the unknown
outside a building does not count). Cells already claimed by another robot's target do not count
twice.

View coverage: how much of a set of cells (a frontier) a sensor at the point would cover, each
cell weighted by the chance it is seen, 1 - distance / radius, and 0 behind a wall.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN


@njit(cache=True)
def _visible_unknown(classes, claimed, stamp, stamp_id, r0, c0, radius_cells, n_rays, claim):
    h, w = classes.shape
    count = 0
    for k in range(n_rays):
        a = 2.0 * math.pi * k / n_rays
        dr = math.sin(a)
        dc = math.cos(a)
        for s in range(1, radius_cells + 1):
            r = int(math.floor(r0 + 0.5 + s * dr))
            c = int(math.floor(c0 + 0.5 + s * dc))
            if r < 0 or r >= h or c < 0 or c >= w:
                break
            v = classes[r, c]
            if v == OCCUPIED:
                break
            if v == UNKNOWN and claimed[r, c] == 0 and stamp[r, c] != stamp_id:
                stamp[r, c] = stamp_id
                count += 1
                if claim:
                    claimed[r, c] = 1
    return count


class GainMap:
    """Visible unknown cells around view points of one class map, with claims between queries.

    classes : (H, W) uint8 class map; radius_cells : sensor radius in cells; n_rays : rays
    per query (enough that neighbouring rays leave no cell unvisited near the radius).
    """

    def __init__(self, classes: np.ndarray, radius_cells: int, n_rays: int | None = None):
        if radius_cells < 1:
            raise ValueError(f"radius_cells must be >= 1, got {radius_cells}")
        self.classes = np.ascontiguousarray(classes, dtype=np.uint8)
        self.claimed = np.zeros(self.classes.shape, dtype=np.uint8)
        self.stamp = np.zeros(self.classes.shape, dtype=np.int64)
        self.radius_cells = int(radius_cells)
        self.n_rays = n_rays or max(16, int(math.ceil(2 * math.pi * radius_cells)))
        self._stamp_id = 0
        self.disc_cells = math.pi * radius_cells**2

    def _query(self, rc: tuple[int, int], claim: bool) -> int:
        self._stamp_id += 1
        return int(
            _visible_unknown(
                self.classes,
                self.claimed,
                self.stamp,
                self._stamp_id,
                rc[0],
                rc[1],
                self.radius_cells,
                self.n_rays,
                claim,
            )
        )

    def gain(self, rc: tuple[int, int]) -> float:
        """Unclaimed unknown cells visible from array cell rc, as a share of the sensor disc."""
        return self._query(rc, False) / self.disc_cells

    def claim(self, rc: tuple[int, int]) -> None:
        """Mark what rc sees as claimed: later queries do not count it."""
        self._query(rc, True)


@njit(cache=True)
def _view_coverage(classes, r0, c0, rows, cols, radius_cells):
    h, w = classes.shape
    total = 0.0
    for k in range(rows.size):
        dr = rows[k] - r0
        dc = cols[k] - c0
        d = math.sqrt(dr * dr + dc * dc)
        if d >= radius_cells:
            continue
        n = int(math.ceil(d))
        seen = True
        for s in range(1, n):  # the cells strictly between view and target
            r = int(math.floor(r0 + 0.5 + dr * s / n))
            c = int(math.floor(c0 + 0.5 + dc * s / n))
            if 0 <= r < h and 0 <= c < w and classes[r, c] == OCCUPIED:
                seen = False
                break
        if seen:
            total += 1.0 - d / radius_cells
    return total / max(rows.size, 1)


def view_coverage(
    classes: np.ndarray,
    view_rc: tuple[int, int],
    rows: np.ndarray,
    cols: np.ndarray,
    radius_cells: float,
) -> float:
    """Mean over the cells (rows, cols) of the chance a sensor at view_rc sees them: 0 when an
    occupied cell lies on the straight line between (walls hide), else 1 - distance / radius
    (0 beyond it). Unknown cells do not hide: what is unknown near a frontier is what a robot
    there is about to see."""
    if radius_cells <= 0:
        raise ValueError(f"radius_cells must be positive, got {radius_cells}")
    return float(
        _view_coverage(
            np.ascontiguousarray(classes, dtype=np.uint8),
            int(view_rc[0]),
            int(view_rc[1]),
            np.ascontiguousarray(rows, dtype=np.int64),
            np.ascontiguousarray(cols, dtype=np.int64),
            float(radius_cells),
        )
    )


@njit(cache=True)
def _sees(classes, r0, c0, r1, c1):
    """Whether every cell strictly between fine cells (r0, c0) and (r1, c1) is FREE; walked from
    the target end, where what hides a frontier (the outline around it) usually is."""
    dr = r0 - r1
    dc = c0 - c1
    n = int(math.ceil(max(abs(dr), abs(dc))))
    for s in range(1, n):
        r = int(math.floor(r1 + 0.5 + dr * s / n))
        c = int(math.floor(c1 + 0.5 + dc * s / n))
        if classes[r, c] != FREE:
            return False
    return True


@njit(cache=True)
def _nearest_view(classes, dist, factor, rows, cols, radius_coarse):
    h, w = dist.shape
    r_lo = max(0, rows.min() // factor - radius_coarse)
    r_hi = min(h - 1, rows.max() // factor + radius_coarse)
    c_lo = max(0, cols.min() // factor - radius_coarse)
    c_hi = min(w - 1, cols.max() // factor + radius_coarse)
    n = (r_hi - r_lo + 1) * (c_hi - c_lo + 1)
    keys = np.empty(n, dtype=np.float64)
    cells = np.empty((n, 2), dtype=np.int64)
    m = 0
    for R in range(r_lo, r_hi + 1):
        for C in range(c_lo, c_hi + 1):
            if np.isfinite(dist[R, C]):
                keys[m] = dist[R, C]
                cells[m, 0] = R
                cells[m, 1] = C
                m += 1
    order = np.argsort(keys[:m], kind="mergesort")  # ties in scan order: deterministic
    reach = radius_coarse * factor
    for k in range(m):
        R = cells[order[k], 0]
        C = cells[order[k], 1]
        r0 = R * factor + factor // 2
        c0 = C * factor + factor // 2
        if r0 >= classes.shape[0] or c0 >= classes.shape[1] or classes[r0, c0] != FREE:
            continue
        for t in range(rows.size):
            dr = rows[t] - r0
            dc = cols[t] - c0
            if dr * dr + dc * dc <= reach * reach and _sees(classes, r0, c0, rows[t], cols[t]):
                return R, C
    return -1, -1


def nearest_view_cell(
    classes: np.ndarray,
    dist: np.ndarray,
    factor: int,
    rows: np.ndarray,
    cols: np.ndarray,
    radius_m: float,
    res_m: float,
    max_targets: int = 32,
) -> tuple[int, int] | None:
    """The coarse cell of least path cost (dist: a robot's costs on cells of factor x factor
    fine cells, inf where it cannot go) whose centre is free and sees, within radius_m over free
    cells only, one of the frontier cells (rows, cols) of classes; None if there is none. For a
    frontier no path reaches (behind a gap narrower than the robot): a place to look at it from.
    At most max_targets cells of the frontier, evenly spread, are tried."""
    if rows.size == 0 or radius_m <= 0:
        return None
    step = max(1, rows.size // max_targets)
    R, C = _nearest_view(
        np.ascontiguousarray(classes, dtype=np.uint8),
        np.ascontiguousarray(dist, dtype=np.float64),
        int(factor),
        np.ascontiguousarray(rows[::step], dtype=np.int64),
        np.ascontiguousarray(cols[::step], dtype=np.int64),
        int(math.ceil(radius_m / (res_m * factor))),
    )
    return None if R < 0 else (int(R), int(C))


def sees_over_free(classes: np.ndarray, view_rc: tuple[int, int], cell_rc: tuple[int, int]) -> bool:
    """Whether every cell strictly between view_rc and cell_rc is free (the rule by which
    nearest_view_cell judges that a place sees a frontier cell)."""
    return bool(
        _sees(
            np.ascontiguousarray(classes, dtype=np.uint8),
            int(view_rc[0]),
            int(view_rc[1]),
            int(cell_rc[0]),
            int(cell_rc[1]),
        )
    )
