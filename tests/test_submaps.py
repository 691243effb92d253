"""Submaps placed by their poses make the map that integrating their scans there makes."""

import math

import numpy as np
import pytest

from fleetmap.gridmap.cells import LOGODDS_MODEL, OCCUPIED
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.submaps import finished, render
from fleetmap.gridmap.transform import compose

SPEC = GridSpec(0.05)


def room_scan(n: int = 360) -> tuple[np.ndarray, np.ndarray]:
    """Ranges from the centre of a 6 x 4 m room: the distance to its walls along each beam."""
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        to_x = np.where(c != 0, 3.0 / np.abs(c), np.inf)
        to_y = np.where(s != 0, 2.0 / np.abs(s), np.inf)
    return np.minimum(to_x, to_y), angles


def submap_of(pose_in_anchor, ranges, angles):
    g = robot_grid(SPEC)
    ScanIntegrator().integrate(g, *pose_in_anchor, ranges, angles, 8.0)
    return g


@pytest.mark.parametrize("shift", [(0.5, -0.25), (1.0, 0.35)])
def test_submaps_moved_by_whole_cells_render_exactly_their_scans_there(shift, window_in):
    ranges, angles = room_scan()
    a = submap_of((0.0, 0.0, 0.0), ranges, angles)
    b = submap_of((0.4, 0.1, 0.2), ranges, angles)
    poses = [(0.0, 0.0, 0.0), (shift[0], shift[1], 0.0)]
    got = render([finished(a), finished(b)], poses, SPEC, LOGODDS_MODEL)
    expected = robot_grid(SPEC)
    integrator = ScanIntegrator()
    integrator.integrate(expected, 0.0, 0.0, 0.0, ranges, angles, 8.0)
    integrator.integrate(expected, *compose(poses[1], (0.4, 0.1, 0.2)), ranges, angles, 8.0)
    window = window_in(got, expected)
    assert np.array_equal(got["value"][window], expected["value"])
    assert np.array_equal(got["known"][window], expected["known"])
    assert got["known"].sum() == expected["known"].sum()


def test_a_rotated_submap_keeps_its_walls_where_the_scan_put_them(window_in):
    """Rotated by 7 deg the nearest-cell resampling moves no wall cell by more than a cell:
    at least 95 % of the occupied cells of the scans integrated at the poses are occupied in
    the render, and its occupied cells are that many again."""
    ranges, angles = room_scan()
    a = submap_of((0.0, 0.0, 0.0), ranges, angles)
    pose = (0.3, -0.2, math.radians(7.0))
    got = render([finished(a)], [pose], SPEC, LOGODDS_MODEL)
    expected = robot_grid(SPEC)
    ScanIntegrator().integrate(expected, *pose, ranges, angles, 8.0)
    occ_got = LOGODDS_MODEL.classify_grid(got, window_in(got, expected)) == OCCUPIED
    occ_exp = LOGODDS_MODEL.classify_grid(expected, np.s_[:, :]) == OCCUPIED
    near = np.zeros_like(occ_got)  # occupied within one cell of the render's
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= np.roll(np.roll(occ_got, dr, 0), dc, 1)
    assert (near & occ_exp).sum() >= 0.95 * occ_exp.sum()
    assert 0.9 * occ_exp.sum() <= occ_got.sum() <= 1.1 * occ_exp.sum()


def test_render_rejects_mismatched_inputs():
    ranges, angles = room_scan()
    a = submap_of((0.0, 0.0, 0.0), ranges, angles)
    with pytest.raises(ValueError, match="2 poses"):
        render([a], [(0.0, 0.0, 0.0)] * 2, SPEC, LOGODDS_MODEL)


def test_sums_of_submaps_are_clamped_once():
    ranges, angles = room_scan()
    subs = [finished(submap_of((0.0, 0.0, 0.0), ranges, angles)) for _ in range(40)]
    got = render(subs, [(0.0, 0.0, 0.0)] * 40, SPEC, LOGODDS_MODEL)
    assert got["value"].max() == LOGODDS_MODEL.hi and got["value"].min() == LOGODDS_MODEL.lo
