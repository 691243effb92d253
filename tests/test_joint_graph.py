"""Merging as a multi-robot pose graph: submaps of two robots matched near where their cluster
places them, the matches kept only when pairwise consistent, and each submap placed where the
joint graph puts it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from fleetmap.experiments.config import RunConfig
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.delta import whole_grid_patches
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.submaps import finished, render
from fleetmap.gridmap.transform import IDENTITY, compose, invert
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.joint_graph import (
    JointGraph,
    JointGraphConfig,
    RobotSubmaps,
    SubmapMatch,
    placement,
)
from fleetmap.merger.merger import Merger
from fleetmap.merger.robot_maps import RobotMap

SPEC = GridSpec(0.05)


def _ranges_in_room(sensor_world, angles):
    """Ranges [m] from a world pose to the walls of an L-shaped room: 8 x 5 m with its
    top-right 3 x 2 m cut away (no symmetry a local match could slide along)."""
    x, y, yaw = sensor_world
    c, s = np.cos(angles + yaw), np.sin(angles + yaw)
    segments = [  # the room's walls, (x0, y0, x1, y1) [m]
        (-4, -2.5, 4, -2.5),
        (4, -2.5, 4, 0.5),
        (4, 0.5, 1, 0.5),
        (1, 0.5, 1, 2.5),
        (1, 2.5, -4, 2.5),
        (-4, 2.5, -4, -2.5),
    ]
    best = np.full(angles.size, np.inf)
    for x0, y0, x1, y1 in segments:
        ex, ey = x1 - x0, y1 - y0
        den = c * ey - s * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x0 - x) * ey - (y0 - y) * ex) / den
            u = ((x0 - x) * s - (y0 - y) * c) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    return best


def _submap(anchor_world, sensors_world):
    """A finished submap in the frame of anchor_world of scans from sensors_world."""
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    g = robot_grid(SPEC)
    for w in sensors_world:
        ranges = _ranges_in_room(w, angles)
        ScanIntegrator().integrate(g, *compose(invert(anchor_world), w), ranges, angles, 10.0)
    return finished(g)


# Two robots in one room: where each submap's anchor truly is (world frame).
A_SUBMAPS = [(-2.52, -1.03, 0.0), (0.5, -1.5, 0.5)]  # walls off cell edges (no half-cell bias)
B_SUBMAPS = [(-3.0, 1.5, -1.0), (2.5, -1.0, 2.5)]


def _robot(anchors, frame, bend=IDENTITY):
    """RobotSubmaps of submaps at anchors (world), each scanned from its anchor and 0.6 m on;
    poses as sent in the robot's frame (frame: its start in the world), the last one bent
    by bend; plus an empty newest submap (still growing)."""
    grids = {k: _submap(w, [w, compose(w, (0.6, 0.0, 0.2))]) for k, w in enumerate(anchors)}
    grids[len(anchors)] = robot_grid(SPEC)
    poses = [compose(invert(frame), w) for w in anchors]
    poses[-1] = compose(poses[-1], bend)
    return RobotSubmaps(grids, np.array(poses + [poses[-1]]), frame)


def _off(p, q):
    d = compose(invert(p), q)
    return math.hypot(d[0], d[1]), abs(d[2])


def test_submaps_are_matched_near_their_placement_to_within_a_few_centimetres():
    a = _robot(A_SUBMAPS, A_SUBMAPS[0])
    frame_error = (0.3, -0.25, math.radians(3.0))  # the cluster's alignment of b is off
    b = _robot(B_SUBMAPS, compose(B_SUBMAPS[0], frame_error))
    jg = JointGraph()
    found = jg.search({"a": a, "b": b}, ["a", "b"])
    assert jg.matches_tried == 4  # every pair of finished submaps lies within reach
    assert found >= 3
    for m in jg.pairs[("a", "b")].window:
        truth = compose(invert(A_SUBMAPS[m.sa]), B_SUBMAPS[m.sb])
        off_m, off_rad = _off(truth, m.z)
        assert off_m < 0.03 and off_rad < math.radians(0.5), (m, off_m, math.degrees(off_rad))
    assert max(jg.match_cpu_s) < 0.5  # a local search, not a global one (seconds)


def _line_robots(n):
    """Two robots walking parallel lines, n finished submaps each, 2 m apart along x."""
    a = [(2.0 * k, 0.0, 0.0) for k in range(n)]
    b = [(2.0 * k + 0.5, 1.0, 0.1) for k in range(n)]
    empty = robot_grid(SPEC)

    def robot(anchors):
        grids = {k: empty for k in range(n + 1)}
        return RobotSubmaps(grids, np.array(anchors + [anchors[-1]]), IDENTITY)

    return a, b, {"a": robot(a), "b": robot(b)}


def _true_match(a, b, sa, sb, noise=(0.0, 0.0, 0.0)):
    z = compose(compose(invert(a[sa]), b[sb]), noise)
    return SubmapMatch("a", sa, "b", sb, z, 0.9, 0.5)


def test_pairwise_consistency_rejects_a_planted_wrong_submap_match():
    a, b, robots = _line_robots(6)
    rng = np.random.default_rng(3)
    true = [
        _true_match(a, b, k, k, (rng.normal(0, 0.01), rng.normal(0, 0.01), rng.normal(0, 0.005)))
        for k in range(5)
    ]
    planted = _true_match(a, b, 2, 5, (1.5, -0.4, 0.1))  # fits well, but a room off
    jg = JointGraph()
    for m in true[:3] + [planted] + true[3:]:
        jg.add_candidate(m, robots)
    kept = jg.trusted(robots)
    assert len(kept) == 5
    assert planted not in kept
    assert all(m in kept for m in true)


def test_candidates_that_leave_the_window_stay_trusted_if_they_were():
    a, b, robots = _line_robots(6)
    jg = JointGraph(replace(JointGraphConfig(), pcm_window=3))
    planted = _true_match(a, b, 0, 4, (1.5, -0.4, 0.1))
    for m in [_true_match(a, b, 0, 0), planted] + [_true_match(a, b, k, k) for k in range(1, 6)]:
        jg.add_candidate(m, robots)
    pair = jg.pairs[("a", "b")]
    assert len(pair.window) == 3  # the latest three, tested against each other
    kept = jg.trusted(robots)
    assert planted not in kept  # it left the window untrusted: dropped
    assert len(kept) == 6  # the true ones, settled or in the window


def test_a_lone_match_is_not_trusted():
    a, b, robots = _line_robots(3)
    jg = JointGraph()
    jg.add_candidate(_true_match(a, b, 1, 1), robots)
    assert jg.trusted(robots) == []
    assert jg.optimise(robots, ["a", "b"]) is None


def test_the_joint_graph_takes_a_drifting_robots_submaps_back_to_where_another_saw_them():
    """b's own estimate drifts 0.5 deg per submap in heading (0.26 m off at its last one);
    matches with a's submaps (exact) pull every submap towards them against b's chain (which
    the graph trusts about as much as a match per link), and the placement keeps each fitted
    submap where the graph put it."""
    a, b, robots = _line_robots(6)
    drift = (0.0, 0.0, math.radians(0.5))
    sent = [b[0]]
    for k in range(1, 6):
        sent.append(compose(compose(sent[-1], drift), compose(invert(b[k - 1]), b[k])))
    sent = np.array(sent + [sent[-1]])
    robots["b"] = RobotSubmaps(robots["b"].submaps, sent, IDENTITY)
    jg = JointGraph()
    for m in [_true_match(a, b, k, k) for k in range(6)]:
        jg.add_candidate(m, robots)
    for m in [_true_match(a, b, k + 1, k) for k in range(5)]:
        jg.add_candidate(m, robots)
    fitted = jg.optimise(robots, ["a", "b"])

    # Where each of b's submaps lies seen from a's beside it: what the merged map draws.
    def seen_from_a(a_poses, b_poses, k):
        return compose(invert(a_poses[k]), b_poses[k])

    truth = [seen_from_a(a, b, k) for k in range(6)]
    before = [_off(truth[k], seen_from_a(a, [tuple(p) for p in sent], k)) for k in range(6)]
    after = [_off(truth[k], seen_from_a(fitted["a"], fitted["b"], k)) for k in range(6)]
    assert before[5][0] > 0.25
    assert max(m for m, _ in after) < 0.03 and max(r for _, r in after) < math.radians(0.3)
    frame, corrections = placement(robots["b"], fitted["b"])
    for k, G in fitted["b"].items():
        placed = compose(frame, compose(corrections.get(k, IDENTITY), tuple(sent[k])))
        assert _off(G, placed)[0] < 1e-9
    assert 5 not in corrections  # the newest finished submap defines the frame


def _send(robot_map, grid, submap, seq, poses=None):
    for patch in whole_grid_patches(grid, 10**6):
        robot_map.apply(patch, seq, submap, poses)


def test_a_corrected_robot_map_places_its_submaps_and_keeps_what_was_sent(window_in):
    grids = [_submap(w, [w]) for w in A_SUBMAPS]
    sent = np.array([[0.0, 0.0, 0.0], [3.0, -0.5, 0.5]])
    m = RobotMap(SPEC, LOGODDS_MODEL)
    for k, g in enumerate(grids):
        _send(m, g, k, k + 1, sent)
    correction = {1: (0.2, -0.1, 0.05)}
    box = m.correct(correction)
    assert box is not None
    corrected = [tuple(sent[0]), compose(correction[1], tuple(sent[1]))]
    expected = render(grids, corrected, SPEC, LOGODDS_MODEL)
    w = window_in(m.layer, expected)
    assert np.array_equal(m.layer["value"][w], expected["value"])
    as_sent = render(grids, [tuple(p) for p in sent], SPEC, LOGODDS_MODEL)
    w = window_in(m.sent_layer(), as_sent)
    assert np.array_equal(m.sent_layer()["value"][w], as_sent["value"])
    # New poses from the robot keep the correction on top of them.
    moved = sent + np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    _send(m, robot_grid(SPEC), 2, 5, moved)
    expected = render(
        grids, [tuple(moved[0]), compose(correction[1], tuple(moved[1]))], SPEC, LOGODDS_MODEL
    )
    w = window_in(m.layer, expected)
    assert np.array_equal(m.layer["value"][w], expected["value"])


def _cells(grid):
    """A copy of a grid's value and known channels, with its window."""
    out = robot_grid(SPEC)
    i0, j0, i1, j1 = grid.bounds
    out.ensure(i0, j0, i1 - 1, j1 - 1)
    out["value"][:], out["known"][:] = grid["value"], grid["known"]
    return out


def test_a_robot_resumed_after_corrections_keeps_its_old_submaps_where_the_graph_put_them(
    window_in,
):
    grids = [_submap(w, [w]) for w in A_SUBMAPS]
    sent = np.array([[0.0, 0.0, 0.0], [3.0, -0.5, 0.5]])
    m = RobotMap(SPEC, LOGODDS_MODEL)
    for k, g in enumerate(grids):
        _send(m, g, k, k + 1, sent)
    m.correct({0: (0.15, 0.1, -0.04)})  # the graph bends the older submap only
    placed, held, start = _cells(m.layer), _cells(m.sent_layer()), m.start_correction()
    m.resume_from(10)

    def same(grid, expected):
        w = window_in(grid, expected)
        return np.array_equal(grid["value"][w], expected["value"]) and np.array_equal(
            grid["known"][w] > 0, expected["known"] > 0
        )

    # The robot resumes from the map as it sent it; the merger places it as the graph did.
    assert same(m.sent_layer(), held)
    assert same(m.layer, placed)
    assert m.start_correction() == start
    # A submap the robot starts after resuming lands over both, at its pose as sent.
    new = _submap((1.0, 0.5, 0.3), [(1.0, 0.5, 0.3)])
    pose = (1.0, 0.5, 0.3)
    _send(m, new, 0, 11, np.array([pose]))
    assert same(m.layer, render([placed, new], [IDENTITY, pose], SPEC, LOGODDS_MODEL))
    assert same(m.sent_layer(), render([held, new], [IDENTITY, pose], SPEC, LOGODDS_MODEL))
    assert m.start_correction() == start


def test_the_merger_moves_a_bent_submap_to_where_the_other_robot_saw_it():
    """Known starts, two robots in one room; b sends its second submap 0.12 m and 1.5 deg off
    where it was. At the next refine period the merger's joint graph places it back."""
    config = MergerConfig(joint_graph=True)
    starts = {"a": A_SUBMAPS[0], "b": B_SUBMAPS[0]}
    merger = Merger(["a", "b"], config, 0.1, starts)
    bend = (0.12, 0.05, math.radians(1.5))
    for r, anchors in (("a", A_SUBMAPS), ("b", B_SUBMAPS)):
        poses = [compose(invert(starts[r]), w) for w in anchors]
        if r == "b":
            poses[1] = compose(poses[1], bend)
        poses = np.array(poses + [poses[-1]])
        for k, w in enumerate(anchors):
            _send(merger.maps[r], _submap(w, [w, compose(w, (0.6, 0.0, 0.2))]), k, k + 1, poses)
        _send(merger.maps[r], robot_grid(SPEC), len(anchors), len(anchors) + 1, poses)
        merger.dirty_box[r] = list(merger.maps[r].layer.bounds)
    merger.tick(merger.refine_every)
    placed = compose(
        merger.graph.main.members["b"],
        compose(merger.maps["b"].corrections.get(1, IDENTITY), tuple(merger.maps["b"].poses[1])),
    )
    off_m, off_rad = _off(B_SUBMAPS[1], placed)
    assert off_m < 0.04 and off_rad < math.radians(0.5)
    assert merger.joint.optimisations == 1


def test_the_joint_graph_needs_robots_that_send_submaps():
    with pytest.raises(ValueError, match="merger.joint_graph .* agent.send_submaps"):
        RunConfig().replace(merger={"joint_graph": True})
    config = RunConfig().replace(merger={"joint_graph": True}, agent={"send_submaps": True})
    assert config.merger.joint_graph
