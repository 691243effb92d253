"""Loop closure: the pose graph, the map rebuilt at corrected poses, and a real log's loops."""

import math

import numpy as np
import pytest

from fleetmap.agents.agent import Agent, adopt_rebuilt
from fleetmap.agents.config import AgentConfig
from fleetmap.agents.loop_closure import LoopCloser, LoopConfig, LoopEdge
from fleetmap.experiments.studies.pose_graph_solvers import replay_segment
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.submaps import render
from fleetmap.gridmap.transform import compose, invert, wrap_angle
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.log_player import LogPlayer, carmen_laser_log
from fleetmap.transport.messages import Scan


def circle_poses(n: int, radius_m: float) -> list:
    """n poses around a circle, heading along it, the first at the origin facing +x."""
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        out.append((radius_m * math.sin(a), radius_m * (1 - math.cos(a)), wrap_angle(a)))
    return out


def test_a_loop_edge_pulls_a_drifted_circle_back_onto_its_start():
    truth = circle_poses(40, 5.0) + [(0.0, 0.0, 0.0)]
    steps = [compose(invert(a), b) for a, b in zip(truth, truth[1:], strict=False)]
    lc = LoopCloser(np.zeros(1), 0.05)
    pose = truth[0]
    drifted = [pose]
    for s in steps:  # each step turns 1 deg too far: the estimate spirals off
        pose = compose(pose, (s[0], s[1], s[2] + math.radians(1.0)))
        drifted.append(pose)
    lc.poses = list(drifted)
    lc._steps = [compose(invert(a), b) for a, b in zip(drifted, drifted[1:], strict=False)]
    before = math.dist(lc.poses[-1][:2], truth[-1][:2])
    lc.loops = [(LoopEdge(0, len(truth) - 1, 1.0, 0.0), (0.0, 0.0, 0.0))]  # back at the start
    lc._optimise()
    after = math.dist(lc.poses[-1][:2], truth[-1][:2])
    assert before > 3.0
    assert after < 0.05
    assert lc.poses[0] == truth[0]  # node 0 holds the robot's frame
    # the error is spread along the loop, not dumped on the last step
    assert max(math.dist(p[:2], t[:2]) for p, t in zip(lc.poses, truth, strict=True)) < 0.5 * before


def test_odometry_edges_hold_the_translation_a_matcher_slides_along_a_corridor():
    """40 steps of 0.5 m down a corridor. The matcher slides 5 cm too far each step but keeps
    the heading; odometry has the length right and turns 1 deg too far each step. Matched
    steps alone end 2 m off; with the odometry edges (0.05 m / 5 deg against the matched 0.2 m
    / 1 deg) each holds what the other loses."""
    n = 41
    truth = [(0.5 * k, 0.0, 0.0) for k in range(n)]
    matched = [(0.55 * k, 0.0, 0.0) for k in range(n)]
    odometry = [truth[0]]
    for _ in range(n - 1):
        odometry.append(compose(odometry[-1], (0.5, 0.0, math.radians(1.0))))

    def solved(config: LoopConfig) -> list:
        lc = LoopCloser(np.zeros(1), 0.05, config)
        lc.poses, lc.odometry = list(matched), list(odometry)
        lc._steps = [compose(invert(a), b) for a, b in zip(matched, matched[1:], strict=False)]
        lc._optimise()
        return lc.poses

    alone = solved(LoopConfig(step_sigma_m=0.2))
    both = solved(LoopConfig(step_sigma_m=0.2, odometry_edges=True))
    assert math.dist(alone[-1][:2], truth[-1][:2]) == pytest.approx(2.0, abs=0.01)
    # Along the corridor the odometry's length holds (0.05 m against 0.2 m per step: the
    # slide shrinks to 1/17); across it, the odometry's turn leaks in with weight 1/26 per
    # step, 0.04 deg, and bends the end 0.27 m sideways.
    assert abs(both[-1][0] - truth[-1][0]) < 0.15
    assert math.dist(both[-1][:2], truth[-1][:2]) < 0.35
    assert max(abs(p[2]) for p in both) < math.radians(2.0)


def test_adopting_a_rebuilt_map_marks_exactly_the_changed_cells_dirty():
    spec = GridSpec(0.05)
    angles = np.linspace(-math.pi, math.pi, 90, endpoint=False)
    old, fresh = robot_grid(spec), robot_grid(spec)
    ScanIntegrator().integrate(old, 0.0, 0.0, 0.0, np.full(90, 2.0), angles, 5.0)
    old["dirty"][:] = 0  # all delivered
    ScanIntegrator().integrate(fresh, 0.0, 0.0, 0.0, np.full(90, 2.0), angles, 5.0)
    ScanIntegrator().integrate(fresh, 4.0, 0.0, 0.0, np.full(90, 2.0), angles, 5.0)
    old_cells = {
        (r + old.j0, c + old.i0): (old["value"][r, c], old["known"][r, c])
        for r, c in zip(*np.nonzero(old["known"]), strict=True)
    }
    grid = adopt_rebuilt(old, fresh)
    assert grid is fresh and grid.bounds == old.bounds
    rows, cols = np.nonzero(grid["known"])
    changed = [
        (r, c)
        for r, c in zip(rows, cols, strict=True)
        if old_cells.get((r + grid.j0, c + grid.i0)) != (grid["value"][r, c], grid["known"][r, c])
    ]
    assert len(changed) > 1000  # the second scan's cells
    assert all(grid["dirty"][r, c] for r, c in changed)
    assert int(grid["dirty"].sum()) == len(changed)  # the first scan's cells stay delivered


def test_loop_closure_and_matcher_settings_reject_bad_values():
    with pytest.raises(ValueError, match="window_m"):
        LoopConfig(window_m=0.0)
    with pytest.raises(ValueError, match="counts"):
        LoopConfig(submap_scans=0)
    with pytest.raises(ValueError, match="agent.matcher"):
        AgentConfig(scan_matching=True, matcher="icp")
    assert not AgentConfig(scan_matching=False, loop_closure=True).closes_loops
    assert AgentConfig().closes_loops  # the default: noisy odometry, matched, loops closed
    with pytest.raises(ValueError, match="needs agent.loop_closure"):
        AgentConfig(scan_matching=True, loop_closure=False, loop_odometry_edges=True)
    with pytest.raises(ValueError, match="odometry_sigma_m"):
        LoopConfig(odometry_sigma_m=-0.1)
    from fleetmap.experiments.config import RunConfig

    with pytest.raises(ValueError, match="set agent.loop_closure = false"):
        RunConfig().replace(run={"encoding": "scan"})
    assert RunConfig().replace(run={"encoding": "scan"}, agent={"loop_closure": False})


@pytest.mark.slow
def test_on_the_intel_log_loop_closure_keeps_a_robot_near_the_corrected_poses(data_dir):
    """The first third of the Intel lab log, raw odometry, matched scan by scan against the
    recent scans (as replay does): without loop closure the estimate drifts about a metre off
    the corrected poses, with it it stays within decimetres, and few loop edges are wrong."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    player = LogPlayer(carmen_laser_log(log, 3, "odometry"), 30.0)
    seg = player.segments[0]
    origin = invert(seg.corrected[0])
    truth = np.array([compose(origin, p) for p in seg.corrected])

    def errors(lc: LoopCloser) -> np.ndarray:
        est, at = np.array(lc.poses), truth[lc.node_scans]
        return np.hypot(est[:, 0] - at[:, 0], est[:, 1] - at[:, 1])

    open_loop, closed = replay_segment(player, 0, False), replay_segment(player, 0)
    wrong = 0
    for edge, z in closed.loops:
        anchor, node = closed.node_scans[edge.anchor], closed.node_scans[edge.node]
        true_z = compose(invert(tuple(truth[anchor])), tuple(truth[node]))
        wrong += math.dist(true_z[:2], z[:2]) > 0.3 or abs(
            wrap_angle(true_z[2] - z[2])
        ) > math.radians(3.0)
    assert np.sqrt(np.mean(errors(open_loop) ** 2)) > 0.7
    assert len(closed.loops) >= 10 and wrong <= 0.1 * len(closed.loops)
    assert np.sqrt(np.mean(errors(closed) ** 2)) < 0.35


@pytest.mark.slow
def test_an_agent_closing_loops_places_its_submaps_at_the_corrected_poses(data_dir, window_in):
    """An agent fed the Intel log's first third (raw odometry, as replay feeds it): loop
    closures move its submaps; its map right after each rebuild is exactly the submaps placed
    at the graph's poses plus that tick's scan (no scan integrated twice), and its trajectory
    stays near the corrected poses."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    player = LogPlayer(carmen_laser_log(log, 3, "odometry"), 30.0)
    seg = player.segments[0]
    config = AgentConfig(scan_matching=True, matcher="recent_scans", loop_closure=True)
    agent = Agent("r0", config, 0.1)
    angles = player.angles
    checked = 0
    for k in range(len(seg.ranges)):
        ranges, odo = player.at(0, k)
        scan = Scan("r0", k, ranges, float(angles[0]), float(angles[1] - angles[0]), 30.0, odo, 0.0)
        before = agent.slam.map_rebuilds
        if checked < 3:
            kept = [(g["value"].copy(), g["known"].copy(), g.i0, g.j0) for g in agent.slam.submaps]
        agent.step(k, scan, odo)
        if agent.slam.map_rebuilds > before and checked < 3:
            checked += 1
            submaps = [
                Grid.of_arrays(GridSpec(0.05), i0, j0, value=v, known=kn) for v, kn, i0, j0 in kept
            ]
            poses = agent.slam.submap_poses()[: len(submaps)]
            expected = render(submaps, poses, GridSpec(0.05), LOGODDS_MODEL)
            ScanIntegrator().integrate(expected, *agent.pose, ranges, angles, 30.0, 0.0)
            got = agent.grid
            window = window_in(got, expected)
            assert np.array_equal(got["value"][window], expected["value"])
            assert np.array_equal(got["known"][window], expected["known"])
    assert checked == 3 and agent.loops_closed >= agent.slam.map_rebuilds >= 3
    assert len(agent.slam.submaps) == len(agent.slam.anchors) >= 2
    origin = invert(seg.corrected[0])
    truth = np.array([compose(origin, p) for p in seg.corrected])
    est = np.array([p[1:] for p in agent.trajectory])
    rmse = float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[: len(est), :2]) ** 2, axis=1))))
    assert rmse < 0.35


def _room_walls(half_x_m: float, half_y_m: float, step_m: float = 0.01):
    """Points along the four walls of a rectangle centred on the origin [m]."""
    xs = np.arange(-half_x_m, half_x_m, step_m)
    ys = np.arange(-half_y_m, half_y_m, step_m)
    x = np.concatenate([xs, xs, np.full_like(ys, -half_x_m), np.full_like(ys, half_x_m)])
    y = np.concatenate([np.full_like(xs, -half_y_m), np.full_like(xs, half_y_m), ys, ys])
    return x, y


def _seen_from(pose, x, y, every: int, rng):
    """The wall points in the frame of pose, every n-th, with 5 mm of range-like noise."""
    from fleetmap.gridmap.transform import apply

    px, py = apply(invert(pose), x[::every], y[::every])
    return px + rng.normal(0, 0.005, px.size), py + rng.normal(0, 0.005, py.size)


def test_refining_a_loop_match_on_the_walls_lands_within_millimetres():
    """The likelihood field peaks on cell centres; fitting to where the hits fell does not."""
    from fleetmap.gridmap.matching import PointsField

    rng = np.random.default_rng(5)
    x, y = _room_walls(3.013, 2.021)  # walls 1-2 cm off the 5 cm cells' centres
    field = PointsField(x, y, 0.05, 1.5, 1.0)
    true = (0.37, -0.22, 0.03)
    corner = (x < -2.9) | (y < -1.9)  # the scan sees two walls: their biases do not cancel
    px, py = _seen_from(true, x[corner], y[corner], 5, rng)
    guess = (true[0] + 0.06, true[1] - 0.04, true[2] + 0.01)
    coarse, score, _ = field.match(px, py, guess, 0.3, math.radians(3.0), math.radians(0.5))
    fine, near = field.refine(px, py, coarse, 0.05, 0.03)
    assert score > 0.6 and near > 0.95
    coarse_off = math.dist(coarse[:2], true[:2])
    fine_off = math.dist(fine[:2], true[:2])
    assert fine_off < 0.003 and abs(wrap_angle(fine[2] - true[2])) < math.radians(0.1)
    assert fine_off < coarse_off / 2


@pytest.mark.parametrize("sided", [True, False])
def test_a_loop_match_is_not_fitted_to_the_far_face_of_a_thin_wall(sided):
    """A submap saw a 0.1 m wall (y = 0 .. 0.1 m) from below and the end wall (x = 3 m); a
    scan from above sees the wall's top face and the same end wall. With the views its hits
    were seen from, the top face's points pair with nothing; without, they pair with the
    bottom face two cells away and pull the match down."""
    from fleetmap.gridmap.matching import PointsField

    rng = np.random.default_rng(6)
    along = np.arange(-3.0, 3.0, 0.02)
    end = np.arange(-2.0, 2.0, 0.02)
    x = np.concatenate([along, np.full(end.size, 3.0)]) + rng.normal(
        0, 0.005, along.size + end.size
    )
    y = np.concatenate([np.zeros(along.size), end]) + rng.normal(0, 0.005, along.size + end.size)
    sensor = (0.0, -1.5)  # where the submap's scans were taken
    dx, dy = sensor[0] - x, sensor[1] - y
    views = (dx / np.hypot(dx, dy), dy / np.hypot(dx, dy)) if sided else None
    field = PointsField(x, y, 0.05, 1.5, 1.0, views)
    truth = (0.0, 1.5, 0.0)  # the scan's pose in the submap's frame
    px = np.concatenate([along, np.full(end.size, 3.0)])
    py = np.concatenate([np.full(along.size, 0.1), end]) - truth[1]  # in the scan's frame
    py = py + rng.normal(0, 0.005, py.size)
    fine, _ = field.refine(px, py, truth, 0.05, 0.03)
    if sided:
        assert abs(fine[1] - truth[1]) < 0.01
    else:
        assert fine[1] - truth[1] < -0.05  # the faces are 0.1 m apart


def test_a_corridor_pins_a_loop_across_it_and_barely_along_it():
    from fleetmap.agents.loop_closure import _scaled_information
    from fleetmap.gridmap.matching import PointsField

    rng = np.random.default_rng(6)
    xs = np.arange(-6.0, 6.0, 0.01)
    x, y = np.concatenate([xs, xs]), np.concatenate([np.full_like(xs, -1.0), np.full_like(xs, 1.0)])
    corridor = PointsField(x, y, 0.05, 1.5, 1.0)
    pose = (0.4, 0.1, 0.0)
    px, py = _seen_from(pose, x, y, 5, rng)
    H = corridor.information(px, py, pose)[:2, :2]
    assert H[1, 1] > 100 * H[0, 0]  # across (y) against along (x)
    info = _scaled_information(H, 0.03, 30.0)
    sigmas = 1 / np.sqrt(np.linalg.eigvalsh(info))
    assert sigmas == pytest.approx([0.9, 0.03], rel=1e-6)  # along capped at 30 x 3 cm
    rx, ry = _room_walls(3.013, 2.021)
    room = PointsField(rx, ry, 0.05, 1.5, 1.0)
    qx, qy = _seen_from(pose, rx, ry, 5, rng)
    Hr = room.information(qx, qy, pose)[:2, :2]
    assert Hr[0, 0] > 0.3 * Hr[1, 1] and Hr[1, 1] > 0.3 * Hr[0, 0]  # a room pins both


def _ring_path(side_m: float, margin_m: float, step_m: float, turn_rad: float, laps: int):
    """Poses around a square (its corners at margin_m and side_m - margin_m), straight at
    step_m per tick, turning on the spot at the corners by turn_rad per tick."""
    lo, hi = margin_m, side_m - margin_m
    corners = [(lo, lo), (hi, lo), (hi, hi), (lo, hi)]
    out = []
    for _ in range(laps):
        for c in range(4):
            (x0, y0), (x1, y1) = corners[c], corners[(c + 1) % 4]
            heading = c * math.pi / 2
            n = int(round(math.dist((x0, y0), (x1, y1)) / step_m))
            out += [
                (x0 + (x1 - x0) * t / n, y0 + (y1 - y0) * t / n, wrap_angle(heading))
                for t in range(n)
            ]
            out += [
                (x1, y1, wrap_angle(heading + turn_rad * t))
                for t in range(int(round(math.pi / 2 / turn_rad)))
            ]
    return out


@pytest.mark.slow
def test_the_pose_graph_done_ahead_is_the_one_done_in_the_tick():
    """update_ahead then update gives what update alone gives, loops and rebuilt maps too."""
    from fleetmap.agents.local_slam import LocalSlam
    from fleetmap.gridmap.scoring import TruthRaster
    from fleetmap.sim.odometry import Odometry
    from fleetmap.sim.scene import Scene

    occ = np.zeros((400, 400), bool)  # a 3 m wide corridor around a 14 x 14 m block
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    occ[60:340, 60:340] = True  # bare walls: the scan matcher slides along the corridor
    scene = Scene(TruthRaster(occ, 0.05, 0, 0), 1, 0.2)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    path = _ring_path(20.0, 1.5, 0.05, math.radians(5.0), 2)[:1800]  # back past the start
    odometer = Odometry((0.05, 0.01, 0.05, 0.01), np.random.default_rng(1))
    lidar = np.random.default_rng(2)
    # Scans held close to the odometry, which drifts: a loop closure then moves the poses
    # enough to place the map again, the path this test is about.
    config = AgentConfig(match_translation_weight=200.0)
    inline, ahead = LocalSlam(config), LocalSlam(config)
    rebuilt_inline, rebuilt_ahead = [], []
    for k, pose in enumerate(path):
        if k:
            odometer.update(path[k - 1], pose)
        scene.place([pose])
        ranges = scene.cast([pose], angles, 10.0, False)[0]
        ranges = np.where(ranges < 10.0, ranges + lidar.normal(0, 0.01, ranges.size), ranges)
        scan = Scan(
            "r0",
            k,
            ranges.astype(np.float32),
            float(angles[0]),
            float(angles[1] - angles[0]),
            10.0,
            odometer.pose,
        )
        before = ahead.pose
        ahead.update_ahead(scan)
        assert ahead.pose == before  # the last tick's until this tick's update
        got = ahead.update(scan, odometer.pose), inline.update(scan, odometer.pose)
        assert ahead.pose == inline.pose
        for out, grid in zip((rebuilt_ahead, rebuilt_inline), got, strict=True):
            if grid is not None:
                out.append(grid["value"].copy())
    scene.close()
    assert inline.loops_closed > 0 and inline.map_rebuilds > 0
    assert (ahead.loops_closed, ahead.map_rebuilds) == (inline.loops_closed, inline.map_rebuilds)
    assert all(np.array_equal(a, b) for a, b in zip(rebuilt_ahead, rebuilt_inline, strict=True))


def test_a_tick_done_ahead_whose_update_never_came_does_not_hold_the_pose():
    """An agent frozen past its lease wakes with a tick done ahead that the run went past: the
    estimate goes on from the next tick instead of staying at the pose from before it."""
    from fleetmap.agents.local_slam import LocalSlam

    slam = LocalSlam(AgentConfig(scan_matching=False))

    def scan(tick):
        return Scan(
            "r0",
            tick,
            np.full(8, 3.0, np.float32),
            -math.pi,
            math.pi / 4,
            10.0,
            (0.1 * tick, 0.0, 0.0),
        )

    slam.update(scan(0), scan(0).odom)
    slam.update_ahead(scan(1))
    assert slam.pose == (0.0, 0.0, 0.0)  # tick 1's update() never comes
    slam.update_ahead(scan(5))
    slam.update(scan(5), scan(5).odom)
    assert slam.pose == pytest.approx((0.5, 0.0, 0.0))
    slam.update_ahead(scan(6))
    with pytest.raises(AssertionError, match="after tick 6"):
        slam.update_ahead(scan(4))  # older than the tick done ahead: out of order


def test_the_rival_search_runs_only_for_a_match_scoring_rival_from():
    """In a corridor the scan fits along it: the rival of a searched match scores nearly as
    well as the match (before its Gauss-Newton step, which the rival does not get). Asked for
    a rival only from a score above the match's, the match is the same and its own score
    stands in for the rival (no margin), so a caller's margin gate rejects it as it would
    have."""
    from fleetmap.gridmap.matching import PointsField

    rng = np.random.default_rng(3)
    xs = np.arange(-4.0, 4.0, 0.01)
    x = np.concatenate([xs, xs])
    y = np.concatenate([np.full_like(xs, -0.8), np.full_like(xs, 0.8)])
    field = PointsField(x, y, 0.05, 1.5, 1.0)
    true = (0.3, 0.05, 0.02)
    near = np.abs(x - 0.3) < 2.5
    px, py = _seen_from(true, x[near], y[near], 4, rng)
    args = (px, py, (0.0, 0.0, 0.0), 0.6, math.radians(3.0), math.radians(0.5), 0.3)
    pose, score, rival = field.match(*args, math.radians(3.0))
    assert score > 0.9 and rival > 0.8  # searched: along a corridor the scan fits as well
    lazy_pose, lazy_score, lazy_rival = field.match(*args, math.radians(3.0), score + 0.01)
    assert lazy_pose == pose and lazy_score == score and lazy_rival == score
    _, _, again = field.match(*args, math.radians(3.0), score - 0.01)
    assert again == rival
