"""Map exports (fleetmap export): the probability image reloads as the classes of its cells,
and world-frame resampling moves every cell where its frame says, on a real Intel-lab map."""

import math

import numpy as np
import pytest
from PIL import Image

from fleetmap.experiments.export import export_map
from fleetmap.gridmap.cells import FREE, LOGODDS, OCCUPIED, classify
from fleetmap.gridmap.export import (
    GREY_FREE_MIN,
    GREY_OCCUPIED_MAX,
    scale_grey,
    to_world,
    write_scale_map,
)
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.mapio import read_ros_map
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.sim.carmen import flaser_angles, read_carmen

RES_M = 0.05


@pytest.fixture(scope="module")
def intel_map(data_dir):
    """The first 400 scans of the Intel lab log at their corrected poses: values, known."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    grid = robot_grid(GridSpec(RES_M))
    integ = ScanIntegrator()
    for s in log.scans[:400]:
        ranges = np.minimum(s.ranges_m, 20.0)
        integ.integrate(grid, *s.pose, ranges, flaser_angles(ranges.size), 20.0)
    values = np.clip(grid["value"], -64, 112).astype(np.int8)
    return values, grid["known"] > 0, grid.i0, grid.j0


def test_a_scale_map_reloads_as_the_classes_of_its_cells(intel_map, tmp_path):
    values, known, i0, j0 = intel_map
    classes = classify(values, known)
    assert (classes == 1).sum() > 10000 and (classes == 2).sum() > 1000
    write_scale_map(tmp_path / "p.yaml", values, known, classes, RES_M, (i0 * RES_M, j0 * RES_M))
    back = read_ros_map(tmp_path / "p.yaml")
    assert np.array_equal(back.classes, classes)
    # map_server reads only transparent pixels as unknown in scale mode: the never-seen ones.
    alpha = np.flipud(np.asarray(Image.open(tmp_path / "p.png").getchannel("A")))
    assert np.array_equal(alpha == 0, ~known)
    assert back.origin[:2] == pytest.approx((i0 * RES_M, j0 * RES_M))
    # The grey levels carry the probabilities: more occupied, darker.
    grey = scale_grey(values, classes)[known]
    order = np.argsort(values[known], kind="stable")
    assert np.all(np.diff(grey[order].astype(int)) <= 0)
    assert len(np.unique(grey)) > 20


@pytest.mark.parametrize("dtype", [np.int8, np.int16])
def test_scale_greys_are_the_c_library_probabilities_of_every_value(dtype):
    """Every value of the type's range (int16: a stride of it), against math.exp, so the
    greys do not depend on NumPy's CPU-dispatched exp; each class held in its band."""
    info = np.iinfo(dtype)
    values = np.arange(info.min, info.max + 1, 1 if dtype == np.int8 else 7).astype(dtype)
    classes = classify(values, np.ones(values.shape, bool))
    u = LOGODDS.units_per_logodds
    raw = np.array(
        [
            255 if -int(v) / u > 700 else round(255 * (1 - 1 / (1 + math.exp(-int(v) / u))))
            for v in values
        ]
    )
    band = np.where(
        classes == OCCUPIED,
        np.minimum(raw, GREY_OCCUPIED_MAX),
        np.where(
            classes == FREE,
            np.maximum(raw, GREY_FREE_MIN),
            np.clip(raw, GREY_OCCUPIED_MAX + 1, GREY_FREE_MIN - 1),
        ),
    )
    got = scale_grey(values, classes)
    assert got.dtype == np.uint8 and np.array_equal(got, band)
    assert set(np.unique(classes)) >= {OCCUPIED, FREE}
    with pytest.raises(TypeError, match="integer log-odds units"):
        scale_grey(values.astype(np.float64), classes)


def test_world_resampling_moves_every_cell_where_its_frame_says(intel_map):
    values, known, i0, j0 = intel_map
    same = to_world(values, known, RES_M, i0, j0, (0.0, 0.0, 0.0))
    assert np.array_equal(same[0], values) and np.array_equal(same[1], known)
    assert same[2:] == (i0, j0)
    # A quarter turn and a shift of whole cells: world (x, y) = (1.0 - y, -0.5 + x).
    out_v, out_k, wi0, wj0 = to_world(values, known, RES_M, i0, j0, (1.0, -0.5, math.pi / 2))
    assert out_k.sum() == known.sum()  # a bijection of cells: none lost, none doubled
    rows, cols = np.nonzero(known)
    i, j = cols + i0, rows + j0  # map lattice cells
    wi, wj = 20 - j - 1, -10 + i  # the world lattice cells their centres land in
    assert np.array_equal(out_v[wj - wj0, wi - wi0], values[rows, cols])
    assert out_k[wj - wj0, wi - wi0].all()


def test_bad_exports_are_refused_naming_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="no metrics.json"):
        export_map(tmp_path, tmp_path / "m.yaml")
    with pytest.raises(ValueError, match="no .yaml"):
        export_map(tmp_path, tmp_path / "m.pgm")
    with pytest.raises(ValueError, match="frame must be one of own, world"):
        export_map(tmp_path, tmp_path / "m.yaml", frame="map")
