"""The ray-integration kernel against a slow, obvious twin (exact segment/cell intersection)."""

import math

import numpy as np
import pytest

from fleetmap.gridmap.cells import COUNTING, HIMM, LOGODDS_MODEL
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import PASS_STOP_CELLS, ScanIntegrator


def _segment_enters_cell(x0, y0, x1, y1, cx, cy):
    """Where (0..1 along it) the segment enters the open unit square [cx, cx+1) x [cy, cy+1),
    None if it does not cross it (slab test)."""
    t0, t1 = 0.0, 1.0
    for p, d, lo in ((x0, x1 - x0, cx), (y0, y1 - y0, cy)):
        if d == 0:
            if not lo <= p < lo + 1:
                return None
            continue
        a, b = (lo - p) / d, (lo + 1 - p) / d
        a, b = min(a, b), max(a, b)
        t0, t1 = max(t0, a), min(t1, b)
    return t0 if t0 < t1 else None


def naive_integrate(
    lo, known, fx, fy, yaw, ranges, angles, max_range, model=LOGODDS_MODEL, misses=None
):
    """Cells in array units; hits first, then passes (a hit beam none it enters within
    PASS_STOP_CELLS of its end); each cell once; clamp as the model."""
    m = model
    h, w = lo.shape
    hits, passes = set(), set()
    for rng, a in zip(ranges, angles, strict=True):
        if not rng > 0:
            continue
        is_hit = rng < max_range
        r = rng if is_hit else max_range
        ex, ey = fx + r * math.cos(a + yaw), fy + r * math.sin(a + yaw)
        end = (math.floor(ey), math.floor(ex))
        if is_hit:
            hits.add(end)
        for cy in range(min(math.floor(fy), end[0]), max(math.floor(fy), end[0]) + 1):
            for cx in range(min(math.floor(fx), end[1]), max(math.floor(fx), end[1]) + 1):
                t = _segment_enters_cell(fx, fy, ex, ey, cx, cy)
                if t is None or (is_hit and ((cy, cx) == end or t * r > r - PASS_STOP_CELLS)):
                    continue
                passes.add((cy, cx))
    updated = 0
    dirty = np.zeros_like(known)
    for cells, delta, d_miss in (
        (hits, m.hit_value, m.hit_misses),
        (passes - hits, m.pass_value, m.pass_misses),
    ):
        for r, c in cells:
            if not (0 <= r < h and 0 <= c < w):
                continue
            new = int(np.clip(lo[r, c] + delta, m.lo, m.hi))
            changed = new != lo[r, c] or not known[r, c]
            if misses is not None:
                new_m = int(np.clip(misses[r, c] + d_miss, m.lo, m.hi))
                changed |= new_m != misses[r, c]
                misses[r, c] = new_m
            if changed:
                dirty[r, c] = 1
                known[r, c] = 1
            lo[r, c] = new
            updated += 1
    return updated, dirty


@pytest.mark.parametrize("model", [LOGODDS_MODEL, HIMM, COUNTING], ids=lambda m: m.name)
@pytest.mark.parametrize("seed", range(6))
def test_kernel_matches_naive_twin_on_random_scans(seed, model):
    rng = np.random.default_rng(seed)
    res, max_range = 0.1, 2.0
    grid = robot_grid(GridSpec(res), misses=model.has_misses)
    integ = ScanIntegrator(model)
    x, y = rng.uniform(-0.3, 0.3, 2)
    grid.ensure_disc(x, y, max_range)
    lo_ref, known_ref = grid["value"].copy(), grid["known"].copy()
    misses_ref = grid["misses"].copy() if model.has_misses else None
    for _ in range(3):  # several scans, so clamping and "once per scan" both matter
        yaw = rng.uniform(-math.pi, math.pi)
        n = 90
        angles = np.sort(rng.uniform(-math.pi, math.pi, n))
        ranges = rng.uniform(0.05, max_range * 1.2, n)
        ranges[rng.random(n) < 0.1] = np.nan
        grid["dirty"][:] = 0
        n_kernel = integ.integrate(grid, x, y, yaw, ranges, angles, max_range)
        n_naive, dirty_ref = naive_integrate(
            lo_ref,
            known_ref,
            x / res - grid.i0,
            y / res - grid.j0,
            yaw,
            ranges / res,
            angles,
            max_range / res,
            model,
            misses_ref,
        )
        assert n_kernel == n_naive
        if model.has_misses:
            np.testing.assert_array_equal(grid["misses"], misses_ref)
        np.testing.assert_array_equal(grid["value"], lo_ref)
        np.testing.assert_array_equal(grid["known"], known_ref)
        np.testing.assert_array_equal(grid["dirty"], dirty_ref)


def test_hit_wins_over_pass_and_max_range_marks_free_only():
    grid = robot_grid(GridSpec(1.0))
    integ = ScanIntegrator()
    # Beam 0 ends in cell (3, 0); beam 1 passes through that cell to max range.
    n = integ.integrate(grid, 0.5, 0.5, 0.0, np.array([3.2, 5.0]), np.array([0.0, 0.0]), 5.0)
    r, c = grid.to_index(np.arange(7), np.zeros(7, dtype=int))
    values = grid["value"][r, c].tolist()
    assert values == [-13, -13, -13, 27, -13, -13, 0]  # the max-range end (x = 5.5) is free
    assert n == 6  # cells 0..5 each updated once, cell 3 as a hit only


@pytest.mark.parametrize(("pass_stop_cells", "clipped"), [(0.0, -13), (1.0, 0)])
def test_a_beam_does_not_pass_the_cell_it_clips_just_before_its_hit(pass_stop_cells, clipped):
    """A beam rising at 35 deg ends in cell (row 2, col 3); on the way it clips the corner of
    cell (2, 2), 0.52 cells before its end. Along a wall in row 2 that cell is the hit's
    neighbour on the wall, and beams grazing a surface clip such cells far more often than
    they end in them: passed, they erode it. Cell (1, 2), entered 1.29 cells before the end,
    is passed either way."""
    grid = robot_grid(GridSpec(1.0))
    end_x, end_y = 3.05, 2.3
    rng, angle = math.hypot(end_x - 0.5, end_y - 0.5), math.atan2(end_y - 0.5, end_x - 0.5)
    ScanIntegrator(pass_stop_cells=pass_stop_cells).integrate(
        grid, 0.5, 0.5, 0.0, np.array([rng]), np.array([angle]), 5.0
    )
    value = {rc: int(grid["value"][grid.to_index(rc[1], rc[0])]) for rc in ((2, 3), (2, 2), (1, 2))}
    assert value == {(2, 3): 27, (2, 2): clipped, (1, 2): -13}


@pytest.mark.parametrize(("no_return_m", "free_cells"), [(None, 6), (2.0, 3), (0.0, 0)])
def test_a_no_return_beam_clears_only_as_far_as_no_return_m(no_return_m, free_cells):
    grid = robot_grid(GridSpec(1.0))
    n = ScanIntegrator().integrate(
        grid, 0.5, 0.5, 0.0, np.array([np.inf]), np.zeros(1), 5.0, no_return_m
    )
    r, c = grid.to_index(np.arange(7), np.zeros(7, dtype=int))
    values = grid["value"][r, c].tolist()
    assert values == [-13] * free_cells + [0] * (7 - free_cells)  # free only, never a hit
    assert n == free_cells


def test_grid_grows_to_hold_scans_far_from_the_origin():
    grid = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    integ.integrate(grid, 40.0, -25.0, 0.0, np.array([1.0]), np.array([0.0]), 2.0)
    i_min, j_min, i_end, j_end = grid.bounds
    assert i_min * 0.05 <= 38.0 and i_end * 0.05 >= 42.0
    assert j_min * 0.05 <= -27.0 and j_end * 0.05 >= -23.0
    r, c = grid.to_index(np.array([820]), np.array([-500]))  # hit cell at (41.0, -25.0)
    assert grid["value"][r, c][0] == 27


def test_bad_scan_input_is_rejected():
    grid = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    with pytest.raises(ValueError, match="max_range_m"):
        integ.integrate(grid, 0, 0, 0, np.ones(3), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="pose"):
        integ.integrate(grid, float("nan"), 0, 0, np.ones(3), np.zeros(3), 5.0)
    with pytest.raises(ValueError, match="ranges"):
        integ.integrate(grid, 0, 0, 0, np.ones(3), np.zeros(4), 5.0)
    with pytest.raises(ValueError, match="no_return_m"):
        integ.integrate(grid, 0, 0, 0, np.ones(3), np.zeros(3), 5.0, -1.0)


def test_first_occupied_m_finds_where_each_ray_enters_a_wall():
    from fleetmap.gridmap.raycast import first_occupied_m

    occ = np.zeros((20, 30), bool)  # 0.1 m cells; lattice cell (0, 0) is array cell (5, 2)
    occ[:, 25] = True  # a wall whose near face is at x = (25 - 5) * 0.1 = 2.0 m
    occ[15, :] = True  # one whose near face is at y = (15 - 2) * 0.1 = 1.3 m
    headings = np.array([0.0, math.pi / 2, math.pi, math.atan2(0.8, 1.5)])
    d = first_occupied_m(occ, -5, -2, 0.1, 0.5, 0.5, headings, 10.0)
    assert d[0] == pytest.approx(1.5)  # east: x from 0.5 to 2.0
    assert d[1] == pytest.approx(0.8)  # north: y from 0.5 to 1.3
    assert d[2] == 10.0  # west: leaves the raster without a wall
    assert d[3] == pytest.approx(math.hypot(1.5, 0.8))  # into the corner cell (2.0, 1.3)
    short = first_occupied_m(occ, -5, -2, 0.1, 0.5, 0.5, headings, 1.0)
    np.testing.assert_allclose(short, [1.0, 0.8, 1.0, 1.0])  # beyond max_m: max_m
