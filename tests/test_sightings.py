"""Robots seeing each other: the sightings an agent publishes, and the merger holding merge
hypotheses against them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetmap.agents.config import AgentConfig
from fleetmap.agents.local_slam import LocalSlam
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.grid import Grid, GridSpec
from fleetmap.gridmap.transform import compose, invert
from fleetmap.merger.clusters import MergeGraph
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.sightings import SightingLog
from fleetmap.transport.messages import MAX_SIGHTINGS, DecodeError, PoseEstimate, Scan

SPEC = GridSpec(0.05)


def _room_layer(width_m: float = 12.0, depth_m: float = 4.0, wall_at_m: float | None = None):
    """A robot's map of a room, every cell seen free (a wall across it at x = wall_at_m)."""
    h, w = int(depth_m / 0.05), int(width_m / 0.05)
    value = np.full((h, w), -60, np.int16)
    if wall_at_m is not None:
        value[:, int(wall_at_m / 0.05)] = 60
    return Grid.of_arrays(SPEC, 0, 0, value=value, known=np.ones((h, w), np.uint8))


def _walk(log: SightingLog, true_T: tuple, ticks: range, seen_by_r0: bool = True) -> None:
    """r0 stands at (1, 2) (its frame) while r1 drives along y = 2 from x = 3 to 5 in r0's
    frame; r1's own frame is true_T from r0's. r0's scan sees r1's body where it is."""
    for k in ticks:
        x = 3.0 + 0.05 * k
        log.observe("r0", k, (1.0, 2.0, 0.0), ((x, 2.0),) if seen_by_r0 else ())
        log.observe("r1", k, compose(invert(true_T), (x, 2.0, 0.0)), ())


def test_a_robot_seen_where_the_hypothesis_puts_it_supports_it_and_unseen_refutes_it():
    true_T = (2.0, -1.0, 0.4)  # r1's frame in r0's
    log = SightingLog(["r0", "r1"])
    _walk(log, true_T, range(10))
    layer = _room_layer()
    right = log.evidence("r0", "r1", true_T, layer, LOGODDS_MODEL, 6.0)
    assert (right.supports, right.contradictions) == (10, 0) and not right.refutes(3)
    # A map placed one 3 m room along: r1 would be 3 m further, in r0's clear view, unseen.
    wrong_T = compose((3.0, 0.0, 0.0), true_T)
    wrong = log.evidence("r0", "r1", wrong_T, layer, LOGODDS_MODEL, 6.0)
    assert (wrong.supports, wrong.contradictions) == (0, 10) and wrong.refutes(3)


def test_a_robot_out_of_sight_says_nothing():
    true_T = (2.0, -1.0, 0.4)
    log = SightingLog(["r0", "r1"])
    _walk(log, true_T, range(10), seen_by_r0=False)
    behind_a_wall = _room_layer(wall_at_m=2.0)
    out = log.evidence("r0", "r1", true_T, behind_a_wall, LOGODDS_MODEL, 6.0)
    assert (out.supports, out.contradictions) == (0, 0)
    far = log.evidence("r0", "r1", true_T, _room_layer(), LOGODDS_MODEL, 1.5)
    assert (far.supports, far.contradictions) == (0, 0)  # beyond the range


def test_a_robot_beside_a_nearer_thing_unseen_says_nothing_against_the_hypothesis():
    """r1 drives along y = 2 at x = 3..3.45 beside a post (cells occupied at x = 2, y
    2.1-2.3, a metre nearer r0 than r1): its returns do not stand out on that side, so r0's
    scan cannot pick it out, and its not being seen is no contradiction. Seen, it still
    counts for the hypothesis."""
    true_T = (2.0, -1.0, 0.4)
    layer = _room_layer()
    layer["value"][42:46, 40] = 60  # the post, beside the line of sight, not across it
    unseen = SightingLog(["r0", "r1"])
    _walk(unseen, true_T, range(10), seen_by_r0=False)
    out = unseen.evidence("r0", "r1", true_T, layer, LOGODDS_MODEL, 6.0)
    assert (out.supports, out.contradictions) == (0, 0)
    seen = SightingLog(["r0", "r1"])
    _walk(seen, true_T, range(10))
    assert seen.evidence("r0", "r1", true_T, layer, LOGODDS_MODEL, 6.0).supports == 10
    # Without the post, the same unseen ticks count against it.
    plain = unseen.evidence("r0", "r1", true_T, _room_layer(), LOGODDS_MODEL, 6.0)
    assert plain.contradictions == 10


def test_a_merge_the_sightings_refute_is_undone_and_the_clusters_restored():
    config = MergerConfig()
    graph = MergeGraph(["r0", "r1"], SPEC, config, None)
    layers = {"r0": _room_layer(), "r1": _room_layer()}
    for r, layer in layers.items():
        graph.update_layer(r, layer, (0, 0, layer.shape[1], layer.shape[0]))
    true_T = (2.0, -1.0, 0.4)
    wrong_T = compose((3.0, 0.0, 0.0), true_T)
    _walk(graph.sightings, true_T, range(10))
    a, b = graph.cluster_of("r0"), graph.cluster_of("r1")
    assert not graph._sighting_evidence(a.members, {"r1": true_T}, layers).refutes(3)
    graph._merge(10.0, a, b, wrong_T, 0.9, layers)
    assert len(graph.clusters) == 1
    undone = graph.check_merges(12.0, layers)
    assert len(undone) == 1 and undone[0].conflicts is None
    assert undone[0].sightings.contradictions >= 3
    assert sorted(sorted(c.members) for c in graph.clusters) == [["r0"], ["r1"]]
    assert graph.cluster_of("r1").members["r1"] == (0.0, 0.0, 0.0)


def _room_scan(pose, angles):
    """Ranges [m] from pose to the walls of a 6 x 4 m room (x 0..6, y 0..4)."""
    x, y, th = pose
    c, s = np.cos(th + angles), np.sin(th + angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (6.0 - x) / c, (0.0 - x) / c)
        ty = np.where(s > 0, (4.0 - y) / s, (0.0 - y) / s)
    return np.minimum(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf))


def test_the_agent_places_a_teammate_it_sees_at_the_body_centre():
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    slam = LocalSlam(AgentConfig(), LOGODDS_MODEL)
    pose, centre = (0.0, 0.0, 0.0), (2.5, 0.8)  # the robot at (1, 1.5) of the room
    start = (1.0, 1.5, 0.0)
    ranges = _room_scan(start, angles)
    x, y = centre[0] + start[0], centre[1] + start[1]  # the teammate, in the room
    dx, dy = np.cos(angles), np.sin(angles)
    ox, oy = x - start[0], y - start[1]
    along = ox * dx + oy * dy
    miss2 = ox**2 + oy**2 - along**2
    t = along - np.sqrt(np.maximum(0.2**2 - miss2, 0.0))
    on_body = (miss2 < 0.2**2) & (t > 0) & (t < ranges)
    ranges = np.where(on_body, t, ranges).astype(np.float32)
    assert on_body.sum() >= 4
    scan = Scan("r0", 0, ranges, float(angles[0]), float(angles[1] - angles[0]), 10.0, pose)
    slam.update(scan, pose)
    seen = slam.sightings_at(0)
    assert len(seen) == 1 and math.dist(seen[0], centre) < 0.05
    assert slam.sightings_at(1) == ()


@pytest.mark.parametrize(
    "seen, reason",
    [
        ([[1.0, 2.0]] * (MAX_SIGHTINGS + 1), "out_of_range"),
        ([[1.0, float("nan")]], "non_finite"),
        ([[1.0]], "field_type"),
        ([[True, 1.0]], "field_type"),
        ({"x": 1.0}, "field_type"),
    ],
)
def test_a_pose_estimate_with_bad_sightings_is_refused(seen, reason):
    import msgpack

    payload = msgpack.packb(
        {"v": 1, "type": "pose", "robot": "r0", "k": 3, "pose": [0.0, 0.0, 0.0], "seen": seen}
    )
    with pytest.raises(DecodeError) as e:
        PoseEstimate.decode(payload)
    assert e.value.reason == reason


def test_a_pose_estimate_keeps_its_sightings_through_the_wire():
    p = PoseEstimate("r0", 3, (1.0, 2.0, 0.5), ((1.5, -2.0), (4.0, 0.25)))
    assert PoseEstimate.decode(p.encode()) == p
    old = PoseEstimate("r0", 3, (1.0, 2.0, 0.5))  # without any: an empty tuple
    assert PoseEstimate.decode(old.encode()).seen == ()
