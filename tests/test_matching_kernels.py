"""Matching kernels against naive twins (scipy's bilinear map_coordinates)."""

import math

import numpy as np
import pytest
from scipy import ndimage

from gridmap.matching import correlative_search, gauss_newton, smooth_occupancy


def naive_score(field, px, py, x, y, th):
    wx = x + math.cos(th) * px - math.sin(th) * py
    wy = y + math.sin(th) * px + math.cos(th) * py
    # array cell (r, c) has its centre at (c + 0.5, r + 0.5); map_coordinates wants indices
    h, w = field.shape
    inside = (wx - 0.5 >= 0) & (wy - 0.5 >= 0) & (wx - 0.5 < w - 1) & (wy - 0.5 < h - 1)
    vals = ndimage.map_coordinates(field, [wy - 0.5, wx - 0.5], order=1, mode="constant")
    return float(vals[inside].sum())


def _pattern(seed):
    rng = np.random.default_rng(seed)
    occ = np.zeros((60, 60))
    occ[rng.integers(5, 55, 40), rng.integers(5, 55, 40)] = 1
    occ[10, 5:50] = 1
    occ[5:50, 45] = 1
    return smooth_occupancy(occ > 0, 1.5), np.argwhere(occ > 0)


@pytest.mark.parametrize("seed", range(3))
def test_correlative_search_finds_the_naive_best_pose(seed):
    field, cells = _pattern(seed)
    px = cells[:, 1] + 0.5 - 30.0
    py = cells[:, 0] + 0.5 - 30.0
    x0, y0, th0 = 31.0, 28.0, 0.02
    bx, by, bth, best = correlative_search(field, px, py, x0, y0, th0, 3, 4, 0.01)
    grid = [(naive_score(field, px, py, x0 + i, y0 + j, th0 + a * 0.01), i, j, a)
            for a in range(-4, 5) for i in range(-3, 4) for j in range(-3, 4)]
    ref = max(grid)
    assert best == pytest.approx(ref[0], rel=1e-9)
    assert (bx, by) == (x0 + ref[1], y0 + ref[2]) and bth == pytest.approx(th0 + ref[3] * 0.01)
    assert (bx, by) == (30.0, 30.0) and bth == pytest.approx(0.0)  # the true pose is on the grid


def test_gauss_newton_refines_a_sub_cell_offset():
    field, cells = _pattern(5)
    px = cells[:, 1] + 0.5 - 30.0
    py = cells[:, 0] + 0.5 - 30.0
    x, y, th = gauss_newton(field, px, py, 30.4, 29.7, 0.015, 20)
    assert abs(x - 30.0) < 0.1 and abs(y - 30.0) < 0.1 and abs(th) < 0.004


def test_the_likelihood_field_peaks_on_every_occupied_cell_however_thick_the_wall():
    from gridmap.matching import likelihood_field

    occ = np.zeros((40, 40), dtype=bool)
    occ[:, 10:14] = True  # a wall four cells thick
    field = likelihood_field(occ, 1.0)
    assert np.all(field[occ] == 1.0)
    np.testing.assert_allclose(field[5, 14:18], np.exp(-0.5 * np.arange(1, 5) ** 2))
    np.testing.assert_allclose(field[5, 6:10], np.exp(-0.5 * np.arange(4, 0, -1) ** 2))
