"""The merge graph on real map pieces: robots whose maps overlap merge after consistent,
gated estimates; maps of different buildings never merge."""

import math

import numpy as np
import pytest

from fleetmap.gridmap.delta import CellPatch, apply_patch, extract_dirty, layer_grid
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.transform import compose, invert
from fleetmap.merger.clusters import MergeGraph
from fleetmap.merger.config import MergerConfig
from fleetmap.sim.carmen import flaser_angles, read_carmen

CAP_M = 20.0
SPEC = GridSpec(0.05)


def _layer(scans, T_frame_world):
    """A robot's grid from log scans, mirrored into a merger layer as deltas would."""
    g = robot_grid(SPEC)
    integ = ScanIntegrator()
    for s in scans:
        integ.integrate(
            g,
            *compose(T_frame_world, s.pose),
            np.minimum(s.ranges_m, CAP_M),
            flaser_angles(s.ranges_m.size),
            CAP_M,
        )
    p = extract_dirty(g, 10**8)
    layer = layer_grid(SPEC)
    apply_patch(layer, CellPatch(p.i_min, p.j_min, p.width, p.height, p.index, p.value, p.known), 0)
    return layer


def _graph(layers):
    graph = MergeGraph(list(layers), SPEC, MergerConfig(), None)
    for r, layer in layers.items():
        graph.update_layer(r, layer, layer.bounds)
    return graph


@pytest.fixture(scope="module")
def intel(data_dir):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz").scans


@pytest.mark.slow
def test_overlapping_robots_merge_after_three_consistent_estimates(intel):
    n = len(intel)
    T_world_b = (4.0, -3.0, 2.5)  # where robot b's own frame sits in robot a's (world) frame
    layers = {
        "a": _layer(intel[: n // 2], (0.0, 0.0, 0.0)),
        "b": _layer(intel[n // 3 :], invert(T_world_b)),
    }
    graph = _graph(layers)
    for attempt in range(2):
        graph.try_merges(5.0 * attempt, layers)
        assert len(graph.clusters) == 2  # not before the third consistent estimate
    graph.try_merges(10.0, layers)
    assert len(graph.clusters) == 1 and graph.rejected == 0
    T = graph.main.members["b"]
    err = compose(invert(T_world_b), T)
    assert math.hypot(err[0], err[1]) < 0.05 and abs(err[2]) < math.radians(0.5)
    assert graph.first_merge_s == {"a": 10.0, "b": 10.0}
    # The fused map counts b's layer once: sums equal a's warped layer plus b's.
    g = graph.main.fusion.grid
    np.testing.assert_array_equal(g["sum"], g["lo:a"].astype(np.int32) + g["lo:b"])


@pytest.mark.slow
def test_robots_in_different_buildings_never_merge(intel, data_dir):
    aces = read_carmen(data_dir / "laser" / "aces" / "aces-corrected.log.gz").scans
    layers = {"a": _layer(intel[:400], (0.0, 0.0, 0.0)), "b": _layer(aces[:250], (0, 0, 0))}
    graph = _graph(layers)
    work = []
    for attempt in range(4):
        before = graph.alignment_work
        graph.try_merges(5.0 * attempt, layers)
        work.append(graph.alignment_work - before)
    assert len(graph.clusters) == 2 and graph.rejected == 4 and not graph.merges
    # The first attempt's third search found nothing; on maps that did not grow it waits.
    assert graph.pairs[("a", "b")].open_floor_from > 0
    assert work[1] == work[2] == work[3] < work[0] / 2


@pytest.mark.slow
def test_refinement_does_not_follow_a_slip_away_from_the_merged_estimate(intel):
    """After b merges, its pose estimate slips (a bad scan match) and it maps the rest of the
    log 0.25 m and 1.5 deg off. Refining b's alignment against a map that grew meanwhile
    keeps it on the merged estimate: the fit of all of b's cells lies 0.25 m and 1.5 deg away,
    beyond the consistency tolerances (0.2 m, 2 deg) of the estimate the gate accepted."""
    n = len(intel)
    T_world_b = (4.0, -3.0, 2.5)
    early, late = intel[n // 3 : n // 2], intel[n // 2 :]
    layers = {"a": _layer(intel[: n // 2], (0.0, 0.0, 0.0)), "b": _layer(early, invert(T_world_b))}
    graph = _graph(layers)
    for attempt in range(3):
        graph.try_merges(5.0 * attempt, layers)
    assert len(graph.clusters) == 1
    merged = graph.main.members["b"]
    slip = (0.25, 0.0, math.radians(1.5))
    g = robot_grid(SPEC)
    integ = ScanIntegrator()
    for s in late:
        integ.integrate(
            g,
            *compose(slip, compose(invert(T_world_b), s.pose)),
            np.minimum(s.ranges_m, CAP_M),
            flaser_angles(s.ranges_m.size),
            CAP_M,
        )
    p = extract_dirty(g, 10**8)
    apply_patch(
        layers["b"], CellPatch(p.i_min, p.j_min, p.width, p.height, p.index, p.value, p.known), 1
    )
    layers["a"] = _layer(intel, (0.0, 0.0, 0.0))  # a maps the whole building meanwhile
    for r, layer in layers.items():
        graph.update_layer(r, layer, layer.bounds)
    graph.refine_members(layers)
    refined = graph.main.members["b"]
    err = compose(invert(T_world_b), refined)
    assert math.hypot(err[0], err[1]) < 0.05 and abs(err[2]) < math.radians(0.5)
    moved = compose(invert(merged), refined)
    assert math.hypot(moved[0], moved[1]) < 0.05


@pytest.mark.slow
def test_a_merge_whose_maps_disagree_is_undone_and_its_pose_never_taken_again(intel):
    """A merge committed 3 m off (as a repeated room would fit) is undone on the next check:
    the clusters are as before it, each fused map holds its own robots' layers only, and the
    same relative pose is refused from then on, while the true one still merges."""
    n = len(intel)
    T_world_b = (4.0, -3.0, 2.5)
    layers = {
        "a": _layer(intel[: n // 2], (0.0, 0.0, 0.0)),
        "b": _layer(intel[n // 3 :], invert(T_world_b)),
    }
    graph = _graph(layers)
    a, b = graph.clusters
    wrong = compose((3.0, 0.0, 0.0), T_world_b)
    graph._merge(5.0, a, b, wrong, 0.5, layers)
    assert len(graph.clusters) == 1
    assert graph.check_merges(6.0, layers)  # undone
    assert [sorted(c.members) for c in graph.clusters] == [["a"], ["b"]]
    a, b = graph.clusters
    assert b.members == {"b": (0.0, 0.0, 0.0)} and "b" not in graph.first_merge_s
    np.testing.assert_array_equal(a.fusion.grid["sum"], a.fusion.grid["lo:a"])
    assert not a.fusion.grid["lo:b"].any() and not a.fusion.grid["kn:b"].any()
    assert graph._vetoed(a, b, wrong) and not graph._vetoed(a, b, T_world_b)
    for attempt in range(3):
        graph.try_merges(10.0 + 5.0 * attempt, layers)
    assert len(graph.clusters) == 1
    err = compose(invert(T_world_b), graph.main.members["b"])
    assert math.hypot(err[0], err[1]) < 0.05 and abs(err[2]) < math.radians(0.5)
    assert graph.check_merges(30.0, layers) == []  # a true merge stays
    assert len(graph.live_merges()) == 1 and len(graph.merges) == 2


def test_a_one_cell_delta_in_a_huge_box_grows_the_layer_to_the_cell_only():
    """The box a delta claims (8192 x 8192 cells here) sizes nothing: the layer grows to the
    one cell it holds, and the merger's changed box is that cell."""
    from fleetmap.merger.config import MergerConfig
    from fleetmap.merger.merger import Merger
    from fleetmap.transport.messages import Delta

    m = Merger(["r0"], MergerConfig(), 0.1, {"r0": (0.0, 0.0, 0.0)})
    d = Delta(
        "r0",
        0,
        1,
        (0.0, 0.0, 0.0),
        -4096,
        -4096,
        8192,
        8192,
        np.array([8192 * 4096 + 4096]),
        np.array([40], np.int8),
        np.array([True]),
    )
    m.on_delta(Delta.decode(d.encode()))
    layer = m.layers["r0"]
    assert layer.shape[0] * layer.shape[1] <= 128 * 128  # a tile or so, not 67 M cells
    r, c = layer.to_index(np.array([0]), np.array([0]))
    assert layer["value"][r[0], c[0]] == 40
    assert m.dirty_box["r0"] == [0, 0, 1, 1]
