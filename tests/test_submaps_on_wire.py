"""Submaps on the wire: a robot that closes loops sends its submaps once and their poses when
they move; the merger places them, so a loop closure moves its map by poses alone."""

import math

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.delta import whole_grid_patches
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.submaps import finished, render
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.merger.robot_maps import RobotMap, SubmapError
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.log_player import LogPlayer, carmen_laser_log
from fleetmap.transport.messages import Ack, Delta, Scan

SPEC = GridSpec(0.05)


def _room_submap(pose_in_anchor):
    """A submap of one scan from pose_in_anchor in a 6 x 4 m room centred on its origin."""
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    c, s = np.cos(angles + pose_in_anchor[2]), np.sin(angles + pose_in_anchor[2])
    x, y = pose_in_anchor[:2]
    with np.errstate(divide="ignore"):
        to_x = np.where(c > 0, (3.0 - x) / c, np.where(c < 0, (-3.0 - x) / c, np.inf))
        to_y = np.where(s > 0, (2.0 - y) / s, np.where(s < 0, (-2.0 - y) / s, np.inf))
    g = robot_grid(SPEC)
    ScanIntegrator().integrate(g, *pose_in_anchor, np.minimum(to_x, to_y), angles, 8.0)
    return finished(g)


def _same(layer, expected, window_in) -> bool:
    w = window_in(layer, expected)
    known = layer["known"] > 0
    return (
        np.array_equal(layer["value"][w], expected["value"])
        and np.array_equal(known[w], expected["known"] > 0)
        and int(known.sum()) == int((expected["known"] > 0).sum())
    )


def _send(robot_map, grid, submap, seq, poses=None):
    applied = 0
    for patch in whole_grid_patches(grid, 10**6):
        applied += robot_map.apply(patch, seq, submap, poses)[0]
    return applied


def test_poses_alone_move_the_placed_submaps_and_stale_poses_do_not(window_in):
    submaps = [_room_submap((0.0, 0.0, 0.0)), _room_submap((0.7, -0.3, 0.4))]
    before = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3]])
    after = np.array([[0.0, 0.0, 0.0], [1.3, 0.2, 0.35]])  # a loop closure moved submap 1
    m = RobotMap(SPEC, LOGODDS_MODEL)
    _send(m, submaps[0], 0, seq=1, poses=before)
    assert _send(m, submaps[1], 1, seq=2) > 1000
    assert _same(m.layer, render(submaps, list(map(tuple, before)), SPEC, LOGODDS_MODEL), window_in)

    no_cells = whole_grid_patches(robot_grid(SPEC), 1)[0]
    applied, box = m.apply(no_cells, 3, 0, after)
    moved = render(submaps, list(map(tuple, after)), SPEC, LOGODDS_MODEL)
    assert applied == 0 and box is not None  # no cell came, yet the layer moved
    assert _same(m.layer, moved, window_in)
    assert m.apply(no_cells, 2, 0, before) == (0, None)  # older poses, arriving late: ignored
    assert _same(m.layer, moved, window_in)

    # The robot resumes from this layer: it stays, its submaps go, and a late delta of theirs
    # (an older seq) changes nothing.
    m.resume_from(4)
    assert not m.sends_submaps and _same(m.layer, moved, window_in)
    assert _send(m, submaps[1], 1, seq=3, poses=before) == 0
    assert _same(m.layer, moved, window_in)


def test_submap_deltas_the_merger_cannot_hold_are_refused():
    from fleetmap.gridmap.cells import COUNTING

    no_cells = whole_grid_patches(robot_grid(SPEC, misses=True), 1)[0]
    with pytest.raises(SubmapError, match="log-odds"):
        RobotMap(SPEC, COUNTING).apply(no_cells, 1, 0, None)
    with pytest.raises(SubmapError, match="submap 4096"):
        RobotMap(SPEC, LOGODDS_MODEL).apply(no_cells, 1, 4096, None)
    with pytest.raises(SubmapError, match="shape"):
        RobotMap(SPEC, LOGODDS_MODEL).apply(no_cells, 1, 0, np.zeros((2, 2)))


@pytest.mark.slow
def test_a_loop_closure_moves_the_mergers_map_with_no_cell_resent(data_dir, window_in):
    """An agent on the Intel log's first third (raw odometry, as replay feeds it) closing
    loops, its deltas through the wire codec to a merger: after each loop closure that moved
    its map, the deltas carry the new poses and cells of the growing submap only, and the
    merger's layer equals the submaps placed at the new poses, bit for bit."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    player = LogPlayer(carmen_laser_log(log, 3, "odometry"), 30.0)
    config = AgentConfig(matcher="recent_scans", max_delta_cells=10**6, send_submaps=True)
    agent = Agent("r0", config, 0.1)
    merger = Merger(["r0"], MergerConfig(), 0.1, {"r0": (0.0, 0.0, 0.0)})
    angles, step = player.angles, float(player.angles[1] - player.angles[0])
    moved, checked, pose_bytes = False, 0, 0
    for k in range(len(player.segments[0].ranges)):
        ranges, odo = player.at(0, k)
        rebuilds = agent.slam.map_rebuilds
        out, _ = agent.step(k, Scan("r0", k, ranges, float(angles[0]), step, 30.0, odo, 0.0), odo)
        moved |= agent.slam.map_rebuilds > rebuilds
        deltas = [Delta.decode(m.encode()) for ch, m in out if ch == "delta"]
        for d in deltas:
            merger.on_delta(d)
        agent.on_ack(Ack("r0", k, np.array([d.seq for d in deltas], np.int64)))
        if deltas and moved:  # the publish tick after a loop closure
            growing = len(agent.slam.submaps) - 1  # and the one before, if it just finished
            assert {d.submap for d in deltas if d.index.size} <= {growing - 1, growing}
            sent = [d.submap_poses for d in deltas if d.submap_poses is not None]
            assert len(sent) == 1 and np.array_equal(sent[0], agent.slam.placed_poses())
            pose_bytes += sent[0].nbytes
            assert _same(merger.layers["r0"], agent.published_map(), window_in)
            moved, checked = False, checked + 1
    assert checked >= 3
    # What the map's cells would have cost on the wire against what the poses did.
    assert pose_bytes * 10 < sum(agent.rebuild_bytes)
