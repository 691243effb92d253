"""Matching kernels against naive twins (scipy's bilinear map_coordinates)."""

import math

import numpy as np
import pytest
from numba import njit
from scipy import ndimage

from fleetmap.agents.scan_matching import ScanMatcher, wall_hits
from fleetmap.gridmap.matching import (
    BLOCK_REACH,
    SUBBLOCK_REACH,
    PointsField,
    correlative_search,
    gauss_newton,
    likelihood_field,
    occupied_window,
    score_points,
    smooth_occupancy,
    solve3,
    volume_best,
    window_maxima,
)
from fleetmap.gridmap.transform import apply, compose, invert
from fleetmap.sim.carmen import flaser_angles, read_carmen


def naive_score(field, px, py, x, y, th):
    wx = x + math.cos(th) * px - math.sin(th) * py
    wy = y + math.sin(th) * px + math.cos(th) * py
    # array cell (r, c) has its centre at (c + 0.5, r + 0.5); map_coordinates wants indices
    h, w = field.shape
    inside = (wx - 0.5 >= 0) & (wy - 0.5 >= 0) & (wx - 0.5 < w - 1) & (wy - 0.5 < h - 1)
    vals = ndimage.map_coordinates(field, [wy - 0.5, wx - 0.5], order=1, mode="constant")
    return float(vals[inside].sum())


def test_solve3_solves_with_pivoting_and_refuses_singular_systems():
    rng = np.random.default_rng(0)
    for _ in range(200):
        A = rng.normal(size=(3, 3))
        A = A @ A.T + 0.1 * np.eye(3)  # the normal equations' shape: symmetric, positive
        x = rng.normal(size=3)
        b = A @ x
        np.testing.assert_allclose(solve3(A, b), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    # A zero first pivot needs the row swap.
    A = np.array([[0.0, 2.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 3.0]])
    np.testing.assert_allclose(A @ solve3(A, np.array([3.0, 1.0, 4.0])), [3.0, 1.0, 4.0])
    with pytest.raises(ValueError, match="singular"):
        solve3(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]]), np.ones(3))


def test_the_likelihood_table_is_the_gaussian_of_the_distance():
    occ = np.zeros((40, 40), dtype=bool)
    occ[20, 20] = True
    field = likelihood_field(occ, 2.0)
    r, c = np.mgrid[:40, :40]
    expected = np.exp(-0.5 * ((r - 20) ** 2 + (c - 20) ** 2) / 4.0)
    np.testing.assert_allclose(field, expected, rtol=1e-12, atol=0)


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
    bx, by, bth, best = correlative_search(field, px, py, x0, y0, th0, 3, 4, 0.01, field.max())
    grid = [
        (naive_score(field, px, py, x0 + i, y0 + j, th0 + a * 0.01), i, j, a)
        for a in range(-4, 5)
        for i in range(-3, 4)
        for j in range(-3, 4)
    ]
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
    occ = np.zeros((40, 40), dtype=bool)
    occ[:, 10:14] = True  # a wall four cells thick
    field = likelihood_field(occ, 1.0)
    assert np.all(field[occ] == 1.0)
    np.testing.assert_allclose(field[5, 14:18], np.exp(-0.5 * np.arange(1, 5) ** 2))
    np.testing.assert_allclose(field[5, 6:10], np.exp(-0.5 * np.arange(4, 0, -1) ** 2))


def _exhaustive(field, px, py, x0, y0, th0, half, n_th, step):
    """correlative_search's loop without its bound: every pose scored, the first best kept."""
    best, pose = -1.0, (x0, y0, th0)
    for a in range(-n_th, n_th + 1):
        th = th0 + a * step
        for i in range(-half, half + 1):
            for j in range(-half, half + 1):
                sc = score_points(field, px, py, x0 + i, y0 + j, th)
                if sc > best:
                    best, pose = sc, (x0 + i, y0 + j, th)
    return (*pose, best)


def test_the_bounded_search_gives_the_exhaustive_answer_on_real_scans(data_dir):
    """Bit for bit, on the Intel log's scans matched against its first 40 (a likelihood field
    of the scan matcher), from predictions off by up to 0.15 m and 4 degrees."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    angles = flaser_angles(180)
    matcher = ScanMatcher()
    origin = invert(log.scans[0].pose)
    capped = [np.where(s.ranges_m >= 20.0, 20.0, s.ranges_m) for s in log.scans[:80]]
    for s, r in zip(log.scans[:40], capped, strict=False):
        matcher.insert(compose(origin, s.pose), r, angles, 20.0)
    occupied, i0, j0, _ = occupied_window(matcher.reference, 0.0, 0.0, 25.0)
    field = likelihood_field(occupied, 1.0)
    res = matcher.reference.spec.resolution_m
    rng = np.random.default_rng(0)
    for s, r in zip(log.scans[40:80], capped[40:], strict=True):
        x, y, th = compose(origin, s.pose)
        hx, hy = wall_hits(r, angles, 20.0)
        px, py = hx[::2] / res, hy[::2] / res
        x0 = (x + rng.uniform(-0.15, 0.15)) / res - i0
        y0 = (y + rng.uniform(-0.15, 0.15)) / res - j0
        th0 = th + rng.uniform(-0.07, 0.07)
        got = correlative_search(
            field, px, py, x0, y0, th0, 3, 8, math.radians(0.5), float(field.max())
        )
        assert got == _exhaustive(field, px, py, x0, y0, th0, 3, 8, math.radians(0.5))


def test_the_bounded_search_keeps_the_first_of_tied_poses():
    field = np.full((40, 40), 0.5)  # every pose inside scores the same
    px = np.array([0.0, 1.0, -1.0])
    py = np.array([0.0, 1.0, 2.0])
    got = correlative_search(field, px, py, 20.0, 20.0, 0.0, 2, 2, 0.01, 0.5)
    assert got == _exhaustive(field, px, py, 20.0, 20.0, 0.0, 2, 2, 0.01)
    assert got[:3] == (18.0, 18.0, -0.02)
    # A bound below the field's values would leave the answer: field_max is a promise.
    wrong = correlative_search(field, px, py, 20.0, 20.0, 0.0, 2, 2, 0.01, 0.1)
    assert wrong[:3] == (20.0, 20.0, 0.0)


@njit(cache=True)
def _score_volume(field, px, py, x0, y0, th0, half, n_th, step):
    """volume_best without its bounds: the score of every pose, (angle, y offset, x offset)."""
    n = 2 * half + 1
    out = np.empty((2 * n_th + 1, n, n))
    for a in range(-n_th, n_th + 1):
        for j in range(-half, half + 1):
            for i in range(-half, half + 1):
                out[a + n_th, j + half, i + half] = score_points(
                    field, px, py, x0 + i, y0 + j, th0 + a * step
                )
    return out


def test_window_maxima_are_the_largest_value_of_each_window():
    rng = np.random.default_rng(0)
    for h, w, size in [(5, 7, 3), (12, 9, 11), (1, 1, 11), (30, 20, 4)]:
        field = rng.random((h, w))
        got = window_maxima(field, size)
        assert got.shape == (h + size, w + size)
        for r in range(h + size):
            for c in range(w + size):
                window = field[max(r - size, 0) : r, max(c - size, 0) : c]
                assert got[r, c] == (window.max() if window.size else 0.0)


def test_the_block_search_gives_the_exhaustive_answer_on_real_submaps(data_dir):
    """Bit for bit against every pose's score: the index np.argmax gives, its score, and the
    best score among the poses 0.3 m or 3 degrees from it (the loop closure's rival). Intel log
    scans against a submap of the 10 scans before the one before them (hits at corrected poses,
    likelihood field as the loop closure's), guessed up to 0.5 m and 8 degrees off, in a 1 m x
    15 degree window."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    angles = flaser_angles(180)
    rng = np.random.default_rng(1)
    half, n_th, step = 20, 30, math.radians(0.5)
    contrast = []
    for t in range(12, 400, 40):
        origin = invert(log.scans[t - 12].pose)
        parts = [
            apply(compose(origin, s.pose), *wall_hits(s.ranges_m, angles, 12.0))
            for s in log.scans[t - 12 : t - 2]
        ]
        f = PointsField(
            np.concatenate([x for x, _ in parts]),
            np.concatenate([y for _, y in parts]),
            0.05,
            1.5,
            2.0,
        )
        x, y, th = compose(origin, log.scans[t].pose)
        hx, hy = wall_hits(log.scans[t].ranges_m, angles, 12.0)
        px, py = hx[::2] / f.res, hy[::2] / f.res
        x0 = (x + rng.uniform(-0.5, 0.5)) / f.res - f.i0
        y0 = (y + rng.uniform(-0.5, 0.5)) / f.res - f.j0
        th0 = th + math.radians(rng.uniform(-8, 8))
        volume = _score_volume(f.field, px, py, x0, y0, th0, half, n_th, step)
        search = (
            f.field,
            f.maxima,
            f.fine_maxima,
            px,
            py,
            x0,
            y0,
            th0,
            half,
            n_th,
            step,
            f.field_max,
        )
        a, j, i, best = volume_best(*search, np.ones(volume.shape, bool))
        assert (a, j, i) == np.unravel_index(np.argmax(volume), volume.shape)
        assert best == volume.max()
        aa, jj, ii = np.ogrid[: volume.shape[0], : volume.shape[1], : volume.shape[2]]
        far = (np.hypot(ii - i, jj - j) * f.res > 0.3) | (np.abs(aa - a) * step > math.radians(3))
        assert volume_best(*search, far)[3] == volume[far].max()
        contrast.append(best / px.size - np.median(volume) / px.size)
    # Real matches: the best poses fit the submap, most of each window's poses do not.
    assert len(contrast) == 10 and min(contrast) > 0.2


def test_the_block_search_keeps_the_first_of_tied_poses_and_needs_true_maxima():
    field = np.full((60, 60), 0.5)  # every pose inside scores the same, up to rounding
    px, py = np.array([0.0, 1.0, -1.0]), np.array([0.0, 1.0, 2.0])
    window = (px, py, 30.0, 30.0, 0.0, 10, 2, 0.01)
    maxima = (window_maxima(field, BLOCK_REACH), window_maxima(field, SUBBLOCK_REACH))
    volume = _score_volume(field, *window)
    assert (volume == volume.max()).sum() > 100  # many ties
    everywhere = np.ones(volume.shape, bool)
    assert volume_best(field, *maxima, *window, 0.5, everywhere) == (
        *np.unravel_index(np.argmax(volume), volume.shape),
        volume.max(),
    )
    among = everywhere.copy()
    among[:2] = False
    among[2, :3] = False
    among[2, 3, :5] = False
    got = volume_best(field, *maxima, *window, 0.5, among)
    assert got[:3] == np.unravel_index(np.argmax(np.where(among, volume, -1.0)), volume.shape)
    assert got[:3] >= (2, 3, 5)
    assert volume_best(field, *maxima, *window, 0.5, ~everywhere) == (-1, -1, -1, -1.0)
    # Maxima below the field's values would leave the answer: they are a promise.
    field[40, 40] = 1.0  # the best poses put point (0, 0) next to it
    volume = _score_volume(field, *window)
    true_maxima = (window_maxima(field, BLOCK_REACH), window_maxima(field, SUBBLOCK_REACH))
    assert volume_best(field, *true_maxima, *window, 1.0, everywhere)[3] == volume.max()
    zeros = (np.zeros_like(true_maxima[0]), np.zeros_like(true_maxima[1]))
    assert volume_best(field, *zeros, *window, 1.0, everywhere)[3] < volume.max()
