"""HIMM and hit/miss counting beside log-odds: rules, wire, mirrors and fusion on real scans."""

import numpy as np
import pytest

from fleetmap.gridmap.cells import (
    COUNTING,
    FREE,
    HIMM,
    LOGODDS,
    LOGODDS_MODEL,
    OCCUPIED,
    UNKNOWN,
    cell_model,
    classify,
)
from fleetmap.gridmap.delta import CellPatch, apply_patch, extract_dirty, layer_grid
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.merger.fusion import Fusion
from fleetmap.sim.carmen import flaser_angles, read_carmen
from fleetmap.transport.codec import DecodeError, decode_cells, encode_cells
from fleetmap.transport.messages import Delta

MODELS = [LOGODDS_MODEL, HIMM, COUNTING]


def test_counting_classifies_by_the_hit_ratio_with_two_observations():
    hits = np.array([1, 1, 1, 0, 3, 0])
    misses = np.array([0, 1, 2, 1, 2, 0])
    known = np.array([1, 1, 1, 1, 1, 0], bool)
    assert COUNTING.classify(hits, known, misses).tolist() == [
        UNKNOWN,
        OCCUPIED,
        FREE,
        FREE,
        OCCUPIED,
        UNKNOWN,
    ]
    with pytest.raises(ValueError, match="misses"):
        COUNTING.classify(hits, known)


def test_himm_classifies_by_certainty_and_clamps_to_0_15():
    v = np.array([0, 1, 2, 3, 40, -5])
    known = np.ones(6, bool)
    assert HIMM.classify(v, known).tolist() == [FREE, FREE, UNKNOWN, OCCUPIED, OCCUPIED, FREE]
    assert HIMM.clamp(v).tolist() == [0, 1, 2, 3, 15, 0]


def test_logodds_model_is_the_design_rule_and_display_keeps_every_models_classes():
    rng = np.random.default_rng(0)
    v = rng.integers(-100, 150, (40, 40))
    known = rng.random((40, 40)) < 0.8
    np.testing.assert_array_equal(LOGODDS_MODEL.classify(v, known), classify(v, known))
    for model in (LOGODDS_MODEL, HIMM):  # the single-channel rule, on strided int8 too
        for values, kn in ((v, known), (v.astype(np.int8)[::2, 1::3], known[::2, 1::3])):
            c = np.clip(values, model.lo, model.hi)
            rule = np.where(
                ~kn,
                UNKNOWN,
                np.where(
                    c >= model.occupied_at, OCCUPIED, np.where(c <= model.free_at, FREE, UNKNOWN)
                ),
            )
            np.testing.assert_array_equal(model.classify(values, kn.astype(np.uint8)), rule)
    np.testing.assert_array_equal(
        LOGODDS_MODEL.display(v, known), np.clip(v, LOGODDS.lo_min, LOGODDS.lo_max)
    )
    misses = rng.integers(0, 5, (40, 40))
    for model in MODELS:
        m = misses if model.has_misses else None
        vals = np.abs(v) % 20 if model is not LOGODDS_MODEL else v
        np.testing.assert_array_equal(
            classify(model.display(vals, known, m), known), model.classify(vals, known, m)
        )
    with pytest.raises(ValueError, match="himm"):
        cell_model("HIMM")


def intel_scans(data_dir, n: int):
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    return log.scans[:n]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_a_layer_rebuilt_from_wire_deltas_equals_the_robots_grid_on_the_intel_log(data_dir, model):
    """300 real Intel-lab scans integrated by the model; every 10 scans a delta goes through
    the wire codec into a mirror layer, which ends equal to the grid, channel by channel."""
    grid = robot_grid(GridSpec(0.05), misses=model.has_misses)
    layer = layer_grid(GridSpec(0.05), misses=model.has_misses)
    integ = ScanIntegrator(model)
    vt = "i1" if model.wire_dtype.itemsize == 1 else "i2"
    for k, scan in enumerate(intel_scans(data_dir, 300)):
        ranges = np.asarray(scan.ranges_m, dtype=float)
        integ.integrate(grid, *scan.pose, ranges, flaser_angles(ranges.size), 20.0)
        if k % 10 == 9:
            p = extract_dirty(grid, 10**7)
            wire = Delta(
                "r0",
                k,
                k,
                (0.0, 0.0, 0.0),
                p.i_min,
                p.j_min,
                p.width,
                p.height,
                p.index,
                p.value,
                p.known,
                vt,
                p.misses,
            ).encode()
            d = Delta.decode(wire)
            apply_patch(
                layer,
                CellPatch(d.i_min, d.j_min, d.width, d.height, d.index, d.value, d.known, d.misses),
                k,
            )
    i0, j0, i1, j1 = grid.bounds
    layer.ensure(i0, j0, i1 - 1, j1 - 1)
    r, c = j0 - layer.j0, i0 - layer.i0
    h, w = grid.shape
    for ch in ("value", "known") + (("misses",) if model.has_misses else ()):
        np.testing.assert_array_equal(layer[ch][r : r + h, c : c + w], grid[ch], err_msg=ch)
    classes = model.classify_grid(grid)
    assert (classes == OCCUPIED).sum() > 2000 and (classes == FREE).sum() > 20000
    if model is COUNTING:
        assert vt == "i2" and grid["value"].max() > 15 and grid["misses"].max() > 15  # unbounded


def test_counts_add_across_robots_in_fusion(data_dir):
    scans = intel_scans(data_dir, 120)
    layers = {}
    for r, part in (("a", scans[:60]), ("b", scans[60:])):
        g = robot_grid(GridSpec(0.05), misses=True)
        integ = ScanIntegrator(COUNTING)
        for s in part:
            ranges = np.asarray(s.ranges_m, dtype=float)
            integ.integrate(g, *s.pose, ranges, flaser_angles(ranges.size), 20.0)
        layers[r] = g
    fusion = Fusion(GridSpec(0.05), ["a", "b"], COUNTING)
    for r, g in layers.items():
        fusion.set_alignment(r, (0.0, 0.0, 0.0), g)
    g = fusion.grid
    total_hits = sum(int(layer["value"].sum()) for layer in layers.values())
    total_misses = sum(int(layer["misses"].sum()) for layer in layers.values())
    # The layers overlap (the same lab), yet nothing is lost or double counted: counts add.
    assert int(g["sum"].sum()) == total_hits and int(g["msum"].sum()) == total_misses
    assert int(((g["kn:a"] > 0) & (g["kn:b"] > 0)).sum()) > 10000
    classes = fusion.classes()
    assert (classes == OCCUPIED).sum() > 1000


def test_wire_values_keep_their_type_and_bad_types_are_named():
    index = np.array([0, 5, 9])
    value = np.array([300, -2, 32000])
    misses = np.array([1, 2, 30000])
    known = np.array([True, False, True])
    blob = encode_cells(index, value, known, "i2", misses)
    i, v, k, m = decode_cells(blob, 3, 10, "i2", True)
    assert (
        v.tolist() == value.tolist()
        and m.tolist() == misses.tolist()
        and k.tolist() == [True, False, True]
        and i.tolist() == [0, 5, 9]
    )
    with pytest.raises(ValueError, match="outside i1"):
        encode_cells(index, value, known, "i1")
    with pytest.raises(DecodeError) as e:
        decode_cells(blob, 3, 10, "f4", True)
    assert e.value.reason == "value_type"
    with pytest.raises(DecodeError) as e:
        decode_cells(encode_cells(index, value, known, "i2"), 3, 10, "i2", True)
    assert e.value.reason in ("truncated", "varint_length")
