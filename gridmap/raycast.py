"""Integrating a range scan into a log-odds grid (numba kernel and its public wrapper)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import LOGODDS_MODEL, CellModel
from fleetmap.gridmap.grid import Grid

# A beam that hits passes no cell it enters less than a cell before its endpoint: a cell it
# only clips at a corner next to the cell of the hit. Along a wall or a piece of furniture that
# cell is the hit's neighbour on the surface, and beams that meet a surface at a slant clip
# such cells more often than they end in them: counted as passes, they erode the surface into
# free cells beside its never-seen inside, which the merger then offers as frontiers no robot
# can close.
PASS_STOP_CELLS = 1.0


@njit(cache=True, inline="always")
def _clamped(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


@njit(cache=True, inline="always")
def _update_cell(value, misses, known, dirty, r, c, d_value, d_misses, lo, hi):
    old = value[r, c]
    new = _clamped(old + d_value, lo, hi)
    changed = new != old or known[r, c] == 0
    value[r, c] = new
    if d_misses != 0:  # counting models only; misses is a (1, 1) dummy otherwise
        old_m = misses[r, c]
        new_m = _clamped(old_m + d_misses, lo, hi)
        changed = changed or new_m != old_m
        misses[r, c] = new_m
    if changed:
        known[r, c] = 1
        dirty[r, c] = 1


@njit(cache=True)
def _integrate_scan(
    value,
    misses,
    known,
    dirty,
    stamp,
    scan_id,
    fx,
    fy,
    yaw,
    ranges,
    angles,
    max_range_cells,
    no_return_cells,
    pass_stop_cells,
    hit_value,
    pass_value,
    hit_misses,
    pass_misses,
    lo,
    hi,
):
    """Apply one scan; each cell at most once, hits win over passes. Returns cells updated.

    fx, fy: sensor position in array cell units (column, row as floats); ranges in cells.
    A hit beam passes no cell it enters within pass_stop_cells of its endpoint.
    """
    rows, cols = value.shape
    hit_mark = 2 * scan_id + 1
    pass_mark = 2 * scan_id
    n_updates = 0
    n = ranges.shape[0]
    # Pass 1: endpoints of real returns.
    for b in range(n):
        rng = ranges[b]
        if not (rng > 0.0) or rng >= max_range_cells:
            continue
        a = yaw + angles[b]
        c = int(math.floor(fx + rng * math.cos(a)))
        r = int(math.floor(fy + rng * math.sin(a)))
        if r < 0 or r >= rows or c < 0 or c >= cols:
            continue
        if stamp[r, c] != hit_mark:
            stamp[r, c] = hit_mark
            _update_cell(value, misses, known, dirty, r, c, hit_value, hit_misses, lo, hi)
            n_updates += 1
    # Pass 2: cells the beams pass through (Amanatides-Woo traversal).
    for b in range(n):
        rng = ranges[b]
        if not (rng > 0.0):
            continue
        is_hit = rng < max_range_cells
        if rng == np.inf:
            rng = no_return_cells
            if rng <= 0.0:
                continue  # no-returns dropped
        elif not is_hit:
            rng = max_range_cells
        a = yaw + angles[b]
        dx = rng * math.cos(a)
        dy = rng * math.sin(a)
        ex = fx + dx
        ey = fy + dy
        c = int(math.floor(fx))
        r = int(math.floor(fy))
        c_end = int(math.floor(ex))
        r_end = int(math.floor(ey))
        step_c = 1 if dx > 0 else -1
        step_r = 1 if dy > 0 else -1
        if dx != 0.0:
            t_max_c = ((c + 1 - fx) / dx) if dx > 0 else ((fx - c) / -dx)
            t_delta_c = abs(1.0 / dx)
        else:
            t_max_c = np.inf
            t_delta_c = np.inf
        if dy != 0.0:
            t_max_r = ((r + 1 - fy) / dy) if dy > 0 else ((fy - r) / -dy)
            t_delta_r = abs(1.0 / dy)
        else:
            t_max_r = np.inf
            t_delta_r = np.inf
        n_steps = abs(c_end - c) + abs(r_end - r)
        t_stop = 1.0 - pass_stop_cells / rng if is_hit else 2.0  # in units of the beam
        t_enter = 0.0  # where the beam entered the current cell
        for _ in range(n_steps + 1):
            at_end = c == c_end and r == r_end
            if (at_end and is_hit) or t_enter > t_stop:
                break
            if r < 0 or r >= rows or c < 0 or c >= cols:
                break
            if stamp[r, c] < pass_mark:
                stamp[r, c] = pass_mark
                _update_cell(value, misses, known, dirty, r, c, pass_value, pass_misses, lo, hi)
                n_updates += 1
            if at_end:
                break
            if t_max_c < t_max_r:
                t_enter = t_max_c
                c += step_c
                t_max_c += t_delta_c
            else:
                t_enter = t_max_r
                r += step_r
                t_max_r += t_delta_r
    return n_updates


class ScanIntegrator:
    """Integrates scans into a local grid of a cell model (model_grid), growing it to fit."""

    def __init__(self, model: CellModel = LOGODDS_MODEL, pass_stop_cells: float = PASS_STOP_CELLS):
        if not pass_stop_cells >= 0:
            raise ValueError(f"pass_stop_cells must be >= 0, got {pass_stop_cells}")
        self.model = model
        self.pass_stop_cells = float(pass_stop_cells)
        self._no_misses = np.zeros((1, 1), dtype=np.int16)
        self.scan_id = 0

    def integrate(
        self,
        grid: Grid,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        ranges_m: np.ndarray,
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> int:
        """Integrate one scan taken at sensor pose (x, y, yaw) in the grid's frame.

        Parameters
        ----------
        ranges_m : (N,) float, range per beam [m]; >= max_range_m means nothing within range
            (free only, up to max_range_m); +inf is a sensor "no return" (free only, up to
            no_return_m); non-positive or NaN beams are skipped.
        angles_rad : (N,) float, beam angle relative to the sensor heading [rad].
        max_range_m : sensor range cap [m].
        no_return_m : how far a no-return beam clears [m] (None: max_range_m), as
            Cartographer's missing_data_ray_length.

        Returns
        -------
        Number of cells updated (each cell at most once per scan).
        """
        ranges_m = np.ascontiguousarray(ranges_m, dtype=np.float64)
        angles_rad = np.ascontiguousarray(angles_rad, dtype=np.float64)
        if ranges_m.shape != angles_rad.shape or ranges_m.ndim != 1:
            raise ValueError(
                f"ranges {ranges_m.shape} and angles {angles_rad.shape} must be equal 1-D shapes"
            )
        if not (max_range_m > 0 and math.isfinite(max_range_m)):
            raise ValueError(f"max_range_m must be positive and finite, got {max_range_m}")
        no_return_m = max_range_m if no_return_m is None else min(no_return_m, max_range_m)
        if not no_return_m >= 0:
            raise ValueError(f"no_return_m must be >= 0, got {no_return_m}")
        if not all(math.isfinite(v) for v in (x_m, y_m, yaw_rad)):
            raise ValueError(f"sensor pose must be finite, got {(x_m, y_m, yaw_rad)}")
        grid.ensure_disc(x_m, y_m, max_range_m)
        inv = 1.0 / grid.spec.resolution_m
        self.scan_id += 1
        m = self.model
        misses = grid["misses"] if m.has_misses else self._no_misses
        return int(
            _integrate_scan(
                grid["value"],
                misses,
                grid["known"],
                grid["dirty"],
                grid["stamp"],
                self.scan_id,
                x_m * inv - grid.i0,
                y_m * inv - grid.j0,
                yaw_rad,
                ranges_m * inv,
                angles_rad,
                max_range_m * inv,
                no_return_m * inv,
                self.pass_stop_cells,
                m.hit_value,
                m.pass_value,
                m.hit_misses,
                m.pass_misses,
                m.lo,
                m.hi,
            )
        )


@njit(cache=True)
def disc_touches_occupied(occupied, i0, j0, resolution_m, x_m, y_m, radius_m):
    """Whether a disc of radius_m [m] at (x, y) overlaps an occupied cell of a raster (array
    cell (0, 0) = lattice cell (i0, j0)), each cell the square it covers; outside the raster
    counts as occupied. Exact: a disc just touching a cell's edge is clear of it."""
    h, w = occupied.shape
    fx = x_m / resolution_m - i0
    fy = y_m / resolution_m - j0
    reach = radius_m / resolution_m
    c0, c1 = int(math.floor(fx - reach)), int(math.floor(fx + reach))
    r0, r1 = int(math.floor(fy - reach)), int(math.floor(fy + reach))
    if r0 < 0 or c0 < 0 or r1 >= h or c1 >= w:
        return True
    for r in range(r0, r1 + 1):
        dy = max(r - fy, fy - (r + 1), 0.0)
        for c in range(c0, c1 + 1):
            if occupied[r, c]:
                dx = max(c - fx, fx - (c + 1), 0.0)
                if dx * dx + dy * dy < reach * reach:
                    return True
    return False


@njit(cache=True)
def first_occupied_m(occupied, i0, j0, resolution_m, x_m, y_m, headings_rad, max_m):
    """Distance [m] from (x, y) along each world heading to where the ray enters its first
    occupied cell of a raster (array cell (0, 0) = lattice cell (i0, j0)), by exact cell
    traversal; max_m when there is none within max_m or the ray leaves the raster first."""
    h, w = occupied.shape
    n = headings_rad.shape[0]
    out = np.full(n, max_m)
    fx = x_m / resolution_m - i0
    fy = y_m / resolution_m - j0
    limit = max_m / resolution_m
    for b in range(n):
        dx = math.cos(headings_rad[b])
        dy = math.sin(headings_rad[b])
        c = int(math.floor(fx))
        r = int(math.floor(fy))
        if r < 0 or r >= h or c < 0 or c >= w:
            continue
        if occupied[r, c]:
            out[b] = 0.0
            continue
        step_c = 1 if dx > 0 else -1
        step_r = 1 if dy > 0 else -1
        inf = 1e300
        next_c = ((c + 1 - fx) / dx if dx > 0 else (fx - c) / -dx) if dx != 0.0 else inf
        next_r = ((r + 1 - fy) / dy if dy > 0 else (fy - r) / -dy) if dy != 0.0 else inf
        delta_c = 1.0 / abs(dx) if dx != 0.0 else inf
        delta_r = 1.0 / abs(dy) if dy != 0.0 else inf
        while True:
            if next_c < next_r:
                c += step_c
                t = next_c
                next_c += delta_c
            else:
                r += step_r
                t = next_r
                next_r += delta_r
            if t > limit or r < 0 or r >= h or c < 0 or c >= w:
                break
            if occupied[r, c]:
                out[b] = t * resolution_m
                break
    return out
