"""The distance transform kernel against scipy's, to the bit: on random masks and on real plans."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from fleetmap.gridmap.distance import distance_cells
from fleetmap.gridmap.matching import likelihood_field


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 40),
    st.integers(1, 40),
    st.sampled_from([0.002, 0.03, 0.3, 0.9]),
    st.integers(0, 2**32 - 1),
)
def test_distances_equal_scipy_on_random_masks(h, w, density, seed):
    rng = np.random.default_rng(seed)
    occupied = rng.random((h, w)) < density
    occupied[rng.integers(h), rng.integers(w)] = True  # scipy needs one True cell
    assert np.array_equal(distance_cells(occupied), ndimage.distance_transform_edt(~occupied))


def test_distances_equal_scipy_on_real_plans(data_dir):
    from fleetmap.sim.worlds import load_world

    plans = sorted((data_dir / "floorplans" / "ros_maps").glob("*/*.yaml"))
    plans = [p for p in plans if not p.name.startswith("UPSTREAM")][:4]
    assert len(plans) == 4
    for plan in plans:
        walls = load_world(str(plan)).truth.occupied
        expected = ndimage.distance_transform_edt(~walls)
        assert np.array_equal(distance_cells(walls), expected), plan.name
        assert expected.max() > 10  # the plans have open space, not only walls
        for sigma_cells in (1.0, 2.5):  # ScanMatcher's and RecentScansMatcher's
            # The C library's exp, as the field's table has it: NumPy's own exp gives other
            # last bits on CPUs with AVX-512 (tests/test_machine_independence.py).
            gaussian = np.vectorize(lambda d, s=sigma_cells: math.exp(-0.5 * ((d / s) * (d / s))))
            assert np.array_equal(likelihood_field(walls, sigma_cells), gaussian(expected)), (
                plan.name
            )


def test_no_true_cell_is_infinitely_far_and_bad_shapes_are_refused():
    assert np.isinf(distance_cells(np.zeros((3, 4), bool))).all()
    assert (likelihood_field(np.zeros((3, 4), bool), 1.0) == 0).all()
    with pytest.raises(ValueError, match="2-D mask"):
        distance_cells(np.zeros(5, bool))
