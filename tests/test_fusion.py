"""Warp and fusion: the kernel against a naive twin, and the global map as the exact sum of the
layers, whatever the order of updates or re-alignments."""

import math

import numpy as np
import pytest

from fleetmap.gridmap.cells import LOGODDS
from fleetmap.gridmap.delta import layer_grid
from fleetmap.gridmap.grid import GridSpec
from fleetmap.gridmap.transform import compose, invert
from fleetmap.gridmap.warp import warp_box
from fleetmap.merger.fusion import Fusion


def _random_layer(seed, spec=None):
    spec = spec or GridSpec(0.1)
    rng = np.random.default_rng(seed)
    layer = layer_grid(spec)
    layer.ensure(-20, -15, 25, 30)
    h, w = layer.shape
    layer["value"][:] = rng.integers(-64, 113, (h, w))
    layer["known"][:] = rng.random((h, w)) < 0.7
    return layer


def naive_warp(src, T_dst_src, shape, i0, j0):
    res = src.spec.resolution_m
    lo = np.zeros(shape, np.int16)
    kn = np.zeros(shape, np.uint8)
    T = invert(T_dst_src)
    for r in range(shape[0]):
        for c in range(shape[1]):
            x, y = (i0 + c + 0.5) * res, (j0 + r + 0.5) * res
            xs = T[0] + math.cos(T[2]) * x - math.sin(T[2]) * y
            ys = T[1] + math.sin(T[2]) * x + math.cos(T[2]) * y
            rs, cs = math.floor(ys / res) - src.j0, math.floor(xs / res) - src.i0
            if 0 <= rs < src.shape[0] and 0 <= cs < src.shape[1] and src["known"][rs, cs]:
                lo[r, c], kn[r, c] = src["value"][rs, cs], 1
    return lo, kn


@pytest.mark.parametrize("seed", range(4))
def test_warp_matches_naive_twin(seed):
    rng = np.random.default_rng(100 + seed)
    src = _random_layer(seed)
    T = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
    shape, i0, j0 = (70, 80), -40, -35
    lo, kn = np.zeros(shape, np.int16), np.zeros(shape, np.uint8)
    warp_box(src, T, lo, kn, i0, j0, (0, shape[0]), (0, shape[1]))
    ref_lo, ref_kn = naive_warp(src, T, shape, i0, j0)
    np.testing.assert_array_equal(lo, ref_lo)
    np.testing.assert_array_equal(kn, ref_kn)


def _expected_sum(fusion, layers, alignments):
    g = fusion.grid
    total = np.zeros(g.shape, np.int64)
    nknown = np.zeros(g.shape, np.int64)
    for r, layer in layers.items():
        lo, kn = naive_warp(layer, alignments[r], g.shape, g.i0, g.j0)
        total += lo
        nknown += kn
    return np.clip(total, LOGODDS.lo_min, LOGODDS.lo_max), nknown > 0


def test_fusion_is_the_clamped_sum_of_the_layers_in_any_order():
    spec = GridSpec(0.1)
    layers = {f"r{k}": _random_layer(k, spec) for k in range(3)}
    alignments = {"r0": (0.0, 0.0, 0.0), "r1": (1.5, -0.5, 0.7), "r2": (-1.0, 2.0, -2.0)}
    results = []
    for order in (["r0", "r1", "r2"], ["r2", "r0", "r1"]):
        fusion = Fusion(spec, list(layers))
        for r in order:
            fusion.set_alignment(r, alignments[r], layers[r])
        # a later partial update of one layer must not double count
        fusion.update("r1", layers["r1"], (-5, -5, 5, 5))
        values, known = fusion.values()
        ref_v, ref_k = _expected_sum(fusion, layers, alignments)
        np.testing.assert_array_equal(values, ref_v)
        np.testing.assert_array_equal(known, ref_k)
        results.append((fusion.grid.bounds, values))
    assert results[0][0] == results[1][0]
    np.testing.assert_array_equal(results[0][1], results[1][1])


def test_changing_an_alignment_rewarps_that_layer_only():
    spec = GridSpec(0.1)
    layers = {"r0": _random_layer(0, spec), "r1": _random_layer(1, spec)}
    fusion = Fusion(spec, list(layers))
    fusion.set_alignment("r0", (0.0, 0.0, 0.0), layers["r0"])
    fusion.set_alignment("r1", (3.0, 0.0, 0.5), layers["r1"])
    new = compose((3.0, 0.0, 0.5), (0.2, -0.1, 0.05))
    fusion.set_alignment("r1", new, layers["r1"])
    values, known = fusion.values()
    ref_v, ref_k = _expected_sum(fusion, layers, {"r0": (0.0, 0.0, 0.0), "r1": new})
    np.testing.assert_array_equal(values, ref_v)
    np.testing.assert_array_equal(known, ref_k)
