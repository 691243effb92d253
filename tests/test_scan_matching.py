"""Scan-to-map matching on a real log: perturbed poses come back to the corrected pose."""

import math

import numpy as np
import pytest

from agents.scan_matching import ScanMatcher
from gridmap.grid import GridSpec, robot_grid
from gridmap.raycast import ScanIntegrator
from gridmap.transform import compose, invert
from sim.carmen import flaser_angles, read_carmen

CAP_M = 20.0


@pytest.fixture(scope="module")
def intel(data_dir):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")


def _capped(scan):
    return np.where(scan.ranges_m >= CAP_M, CAP_M, scan.ranges_m)


def test_perturbed_poses_are_recovered_on_the_intel_map(intel):
    grid = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    origin = invert(intel.scans[0].pose)
    for s in intel.scans[:40]:
        integ.integrate(grid, *compose(origin, s.pose), _capped(s), flaser_angles(180), CAP_M)
    matcher = ScanMatcher()
    rng = np.random.default_rng(0)
    errors = []
    refused = 0
    for s in intel.scans[40:60]:  # scans not yet in the map, near the mapped part
        truth = compose(origin, s.pose)
        guess = (truth[0] + rng.uniform(-0.1, 0.1), truth[1] + rng.uniform(-0.1, 0.1),
                 truth[2] + math.radians(rng.uniform(-3, 3)))
        est, matched = matcher.match(grid, guess, _capped(s), flaser_angles(180), CAP_M)
        if not matched:  # too little of the scan falls on the map to trust a match
            assert est == guess
            refused += 1
            continue
        errors.append((math.hypot(est[0] - truth[0], est[1] - truth[1]),
                       abs(est[2] - truth[2])))
        integ.integrate(grid, *truth, _capped(s), flaser_angles(180), CAP_M)
    assert refused <= 12  # at least 8 of 20 scans overlap the map enough to be matched
    e = np.array(errors)
    start = np.array([0.1 * math.sqrt(2) / 2, math.radians(1.5)])  # typical size of the guess
    assert np.median(e[:, 0]) < 0.05 and np.median(e[:, 1]) < math.radians(1.0)
    assert np.median(e[:, 0]) < start[0]


def test_an_empty_map_gives_back_the_prediction():
    grid = robot_grid(GridSpec(0.05))
    pose, matched = ScanMatcher().match(grid, (1.0, 2.0, 0.3), np.full(180, 3.0),
                                        flaser_angles(180), 10.0)
    assert not matched and pose == (1.0, 2.0, 0.3)
