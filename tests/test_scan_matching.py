"""Scan-to-map matching on a real log: perturbed poses come back to the corrected pose."""

import math
from dataclasses import replace

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.agents.local_slam import LocalSlam
from fleetmap.agents.scan_matching import (
    MatcherConfig,
    RecentScansMatcher,
    ScanMatcher,
)
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.matching import PAIRS_HELD_CELLS, VIEW_AGREEMENT, solve3
from fleetmap.gridmap.scan_runs import small_foreground_returns
from fleetmap.gridmap.transform import compose, invert, wrap_angle
from fleetmap.sim.carmen import flaser_angles, read_carmen
from fleetmap.sim.log_player import LogPlayer, carmen_laser_log
from fleetmap.transport.messages import Scan

CAP_M = 20.0


@pytest.fixture(scope="module")
def intel(data_dir):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")


def _capped(scan):
    return np.where(scan.ranges_m >= CAP_M, CAP_M, scan.ranges_m)


def test_perturbed_poses_are_recovered_on_the_intel_map(intel):
    matcher = ScanMatcher()
    origin = invert(intel.scans[0].pose)
    for s in intel.scans[:40]:
        matcher.insert(compose(origin, s.pose), _capped(s), flaser_angles(180), CAP_M)
    rng = np.random.default_rng(0)
    errors = []
    refused = 0
    for s in intel.scans[40:60]:  # scans not yet in the map, near the mapped part
        truth = compose(origin, s.pose)
        guess = (
            truth[0] + rng.uniform(-0.1, 0.1),
            truth[1] + rng.uniform(-0.1, 0.1),
            truth[2] + math.radians(rng.uniform(-3, 3)),
        )
        est, matched = matcher.estimate(guess, _capped(s), flaser_angles(180), CAP_M)
        if not matched:  # too little of the scan falls on the map to trust a match
            assert est == guess
            refused += 1
            continue
        errors.append((math.hypot(est[0] - truth[0], est[1] - truth[1]), abs(est[2] - truth[2])))
        matcher.insert(truth, _capped(s), flaser_angles(180), CAP_M)
    assert refused <= 12  # at least 8 of 20 scans overlap the map enough to be matched
    e = np.array(errors)
    start = np.array([0.1 * math.sqrt(2) / 2, math.radians(1.5)])  # typical size of the guess
    assert np.median(e[:, 0]) < 0.05 and np.median(e[:, 1]) < math.radians(1.0)
    assert np.median(e[:, 0]) < start[0]


def test_an_empty_map_gives_back_the_prediction():
    pose, matched = ScanMatcher().estimate(
        (1.0, 2.0, 0.3), np.full(180, 3.0), flaser_angles(180), 10.0
    )
    assert not matched and pose == (1.0, 2.0, 0.3)


def _room_scan(pose, angles, rng, noise_m=0.01):
    """Ranges [m] from pose to the walls of a 6 x 4 m room whose walls lie inside their cells
    (x = 0.013 and 6.013 m, y = 0.037 and 4.037 m), with Gaussian noise."""
    x, y, th = pose
    c, s = np.cos(th + angles), np.sin(th + angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (6.013 - x) / c, (0.013 - x) / c)
        ty = np.where(s > 0, (4.037 - y) / s, (0.037 - y) / s)
    return np.minimum(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf)) + rng.normal(
        0.0, noise_m, angles.size
    )


def test_matching_is_sub_cell_accurate_against_walls_inside_their_cells():
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    rng = np.random.default_rng(1)
    matcher = ScanMatcher()
    first = (3.0, 2.0, 0.0)
    matcher.insert(first, _room_scan(first, angles, rng), angles, 10.0)
    errors = []
    for k in range(20):
        truth = (3.0 + 0.02 * k, 2.0 - 0.01 * k, 0.01 * k)
        guess = (
            truth[0] + rng.uniform(-0.08, 0.08),
            truth[1] + rng.uniform(-0.08, 0.08),
            truth[2] + math.radians(rng.uniform(-2, 2)),
        )
        est, matched = matcher.estimate(guess, _room_scan(truth, angles, rng), angles, 10.0)
        assert matched
        errors.append((math.hypot(est[0] - truth[0], est[1] - truth[1]), abs(est[2] - truth[2])))
    e = np.array(errors)
    # Walls 1.3 and 3.7 cm into their 5 cm cells: a fit to cell centres would be off by ~1 cm.
    assert np.median(e[:, 0]) < 0.004 and np.max(e[:, 0]) < 0.01
    assert np.max(e[:, 1]) < math.radians(0.2)


def test_a_prediction_beyond_the_fits_reach_is_found_by_the_search():
    """Guesses 0.12-0.14 m off along the room (past the fit's 0.1 m pairing reach, inside the
    0.15 m search window): from the guess the fit pairs only the walls along the room, about
    60 % of the points, and would keep the guess's offset; the matcher searches the window
    then, and ends within a centimetre."""
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    rng = np.random.default_rng(4)
    matcher = ScanMatcher()
    first = (3.0, 2.0, 0.0)
    matcher.insert(first, _room_scan(first, angles, rng), angles, 10.0)
    for k in range(10):
        truth = (3.0 + 0.01 * k, 2.0, 0.0)
        off = rng.uniform(0.12, 0.14) * (1 if k % 2 else -1)
        guess = (truth[0] + off, truth[1], truth[2])
        est, matched = matcher.estimate(guess, _room_scan(truth, angles, rng), angles, 10.0)
        assert matched
        assert math.hypot(est[0] - truth[0], est[1] - truth[1]) < 0.01


@pytest.mark.parametrize("recovery_deg", [0.0, 20.0])
def test_a_heading_off_past_the_window_is_found_by_the_wider_search(recovery_deg):
    """Guesses 8-15 deg and up to 0.2 m off (a slip, or a rare draw while turning fast), past
    the 4 deg, 0.15 m window: without the recovery search no scan matches and each keeps its
    guess; with it every scan ends within a centimetre and 0.2 deg."""
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    rng = np.random.default_rng(7)
    matcher = ScanMatcher(replace(MatcherConfig(), recovery_window_rad=math.radians(recovery_deg)))
    first = (3.0, 2.0, 0.0)
    matcher.insert(first, _room_scan(first, angles, rng), angles, 10.0)
    for k in range(10):
        truth = (3.0 + 0.01 * k, 2.0, math.radians(2.0 * k))
        sign = 1 if k % 2 else -1
        off_rad = math.radians(rng.uniform(8.0, 15.0)) * sign
        off_m = rng.uniform(0.0, 0.2) * sign
        guess = (truth[0] + off_m, truth[1] - off_m / 2, truth[2] + off_rad)
        est, matched = matcher.estimate(guess, _room_scan(truth, angles, rng), angles, 10.0)
        if recovery_deg == 0.0:
            assert not matched and est == guess
        else:
            assert matched
            assert math.hypot(est[0] - truth[0], est[1] - truth[1]) < 0.01
            assert abs(wrap_angle(est[2] - truth[2])) < math.radians(0.2)
    assert matcher.scans_recovered == (0 if recovery_deg == 0.0 else 10)


def test_recent_scans_matching_corrects_the_headings_of_the_sparse_aces_log(data_dir):
    """ACES (scans 0.73 m apart on average), its first third with raw odometry, whose heading
    is off by up to 8 deg there: matched against the last scans in a wide window the estimate
    stays within 2.5 deg of the corrected poses and nearer them than raw odometry (measured:
    RMSE 0.30 m against 0.98 m; on the other two thirds it is the other way round, 1.40 and
    1.12 m against 0.68 and 0.11 m: see the README's Real logs)."""
    log = read_carmen(data_dir / "laser" / "aces" / "aces-corrected.log.gz")
    player = LogPlayer(carmen_laser_log(log, 3, "odometry"), 30.0)
    seg = player.segments[0]
    origin = invert(seg.corrected[0])
    matcher = RecentScansMatcher()
    pose, last = (0.0, 0.0, 0.0), seg.local[0]
    matched, odometry, n_matched = [], [], 0
    for k in range(len(seg.ranges)):
        ranges, odo = player.at(0, k)
        pose = compose(pose, compose(invert(last), odo))
        last = odo
        pose, ok = matcher.match(pose, ranges.astype(np.float64), player.angles, 30.0, 0.0)
        n_matched += ok
        truth = compose(origin, seg.corrected[k])
        matched.append((math.dist(pose[:2], truth[:2]), abs(wrap_angle(pose[2] - truth[2]))))
        odometry.append((math.dist(odo[:2], truth[:2]), abs(wrap_angle(odo[2] - truth[2]))))
    matched, odometry = np.array(matched), np.array(odometry)
    assert n_matched >= 0.9 * len(seg.ranges)
    assert odometry[:, 1].max() > math.radians(6.0)
    assert matched[:, 1].max() < math.radians(2.5)
    rmse = np.sqrt(np.mean(matched[:, 0] ** 2))
    assert rmse < 0.5 and rmse < 0.5 * np.sqrt(np.mean(odometry[:, 0] ** 2))


def _faces_twin(cells, lines, r, c, toward):
    """Whether cell (r, c) was seen from the side of direction toward: its views (the unit
    vectors to the sensor of its hits, summed) agree, and lie on toward's side of its line
    (a cell on no line, or with no views: any side)."""
    _, _, _, hits, view_x, view_y = cells
    view = np.array((view_x[r, c], view_y[r, c]), float)
    normal = np.array((lines[2][r, c], lines[3][r, c]))
    if not (view.any() and normal.any()):
        return True
    if np.sum(view**2) < (VIEW_AGREEMENT * hits[r, c]) ** 2:
        return False
    return (normal @ view) * (normal @ toward) > 0


def _point_to_line_twin(lines, cells, px, py, x, y, th, iterations, max_gap, weight, prior):
    """point_to_line on the whole window's lines (wall_lines), in plain Python; cells: its
    window (occupied, sums of hit positions, counts, sums of views). Pairs are kept while no
    point can have moved PAIRS_HELD_CELLS since they were found."""
    point_x, point_y, normal_x, normal_y = lines
    occupied, _, _, hits, view_x, view_y = cells
    h, w = occupied.shape
    reach = math.ceil(max_gap)
    farthest = max(math.hypot(a, b) for a, b in zip(px, py, strict=True))
    held, pairs, near = None, [None] * px.size, 0
    for _ in range(iterations):
        H, b = np.zeros((3, 3)), np.zeros(3)
        c, s = math.cos(th), math.sin(th)
        again = held is None or not (
            abs(x - held[0]) + abs(y - held[1]) + abs(th - held[2]) * farthest <= PAIRS_HELD_CELLS
        )
        if again:
            held, near = (x, y, th), 0
        used = 0
        for k in range(px.size):
            wx, wy = x + c * px[k] - s * py[k], y + s * px[k] + c * py[k]
            if again:
                r0, c0 = math.floor(wy), math.floor(wx)
                best, q = max_gap * max_gap, None
                for rr in range(max(r0 - reach, 0), min(r0 + reach + 1, h)):
                    for cc in range(max(c0 - reach, 0), min(c0 + reach + 1, w)):
                        d2 = (wx - point_x[rr, cc]) ** 2 + (wy - point_y[rr, cc]) ** 2
                        toward = np.array((x - wx, y - wy))
                        if (
                            occupied[rr, cc]
                            and d2 < best
                            and _faces_twin(cells, lines, rr, cc, toward)
                        ):
                            best, q = d2, (rr, cc)
                near += q is not None
                on_line = q is not None and (normal_x[q] != 0.0 or normal_y[q] != 0.0)
                pairs[k] = q if on_line else None
            q = pairs[k]
            if q is None:
                continue
            nx, ny = normal_x[q], normal_y[q]
            e = nx * (wx - point_x[q]) + ny * (wy - point_y[q])
            J = np.array((nx, ny, nx * (-s * px[k] - c * py[k]) + ny * (c * px[k] - s * py[k])))
            for i in range(3):
                b[i] -= weight * J[i] * e
                for j in range(3):
                    H[i, j] += weight * J[i] * J[j]
            used += 1
        H[0, 0] += prior[3]
        H[1, 1] += prior[3]
        H[2, 2] += prior[4]
        b -= np.array(
            [prior[3] * (x - prior[0]), prior[3] * (y - prior[1]), prior[4] * (th - prior[2])]
        )
        if used < 3:
            break
        H += np.eye(3) * 1e-9
        step = solve3(H, b)
        x, y, th = x + step[0], y + step[1], th + step[2]
        if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-6:
            break
    return x, y, th, near


def test_point_to_line_working_out_lines_where_needed_equals_the_whole_window(intel):
    """The refinement computes a cell's line only when a scan point comes near it, into room
    kept from call to call; on the Intel map it gives the pose, to the bit, of the same fit to
    every line of the window."""
    from fleetmap.gridmap.matching import NormalCache, point_to_line, pose_prior, wall_lines

    matcher = ScanMatcher()
    origin = invert(intel.scans[0].pose)
    for s in intel.scans[:40]:
        matcher.insert(compose(origin, s.pose), _capped(s), flaser_angles(180), CAP_M)
    rng = np.random.default_rng(1)
    res = matcher.resolution_m
    checked = 0
    room = NormalCache()  # one for every call, as the scan matcher keeps: nothing carries over
    for s in intel.scans[40:50]:
        truth = compose(origin, s.pose)
        cells, i0, j0 = matcher._wall_cells_at(truth, CAP_M + 0.2)
        ok = np.isfinite(_capped(s)) & (_capped(s) < CAP_M)
        a = flaser_angles(180)[ok]
        px, py = _capped(s)[ok] * np.cos(a) / res, _capped(s)[ok] * np.sin(a) / res
        x = truth[0] / res - i0 + rng.uniform(-2, 2)
        y = truth[1] / res - j0 + rng.uniform(-2, 2)
        th = truth[2] + rng.uniform(-0.03, 0.03)
        prior = pose_prior(x, y, th, 0.25, 0.0)
        lazy = point_to_line(
            *cells, px, py, x, y, th, 10, 2.0, 4.0, prior, room.take(cells[0].shape)
        )
        twin = _point_to_line_twin(wall_lines(*cells), cells, px, py, x, y, th, 10, 2.0, 4.0, prior)
        assert lazy == twin
        checked += int(lazy[3] > 0.5 * px.size)  # most points paired: a real fit
    assert checked >= 5


@pytest.mark.slow
@pytest.mark.parametrize("matcher", ["map", "recent_scans"])
def test_matching_ahead_of_the_tick_changes_nothing(intel, matcher):
    """The agent node matches a scan when it arrives, before its clock; the agent must end
    where one matching inside step ends, bit for bit (poses, trajectory, map)."""
    player = LogPlayer(carmen_laser_log(intel, 2, "odometry"), CAP_M)
    config = AgentConfig(scan_matching=True, matcher=matcher)
    ahead, inside = Agent("r0", config, 0.1), Agent("r0", config, 0.1)
    angles = player.angles
    for k in range(150):
        ranges, odo = player.at(0, k)
        scan = Scan(
            "r0", k, ranges, float(angles[0]), float(angles[1] - angles[0]), CAP_M, odo, 0.0
        )
        ahead.match_ahead(scan)
        ahead.match_ahead(scan)  # a second call for the same tick does nothing
        ahead.step(k, scan, odo)
        inside.step(k, scan, odo)
    assert inside.scans_matched > 50  # the matcher did correct poses, not only pass odometry
    assert ahead.scans_matched == inside.scans_matched
    assert ahead.trajectory == inside.trajectory
    assert np.array_equal(ahead.grid["value"], inside.grid["value"])


def _with_teammate(pose, angles, ranges, centre, radius_m=0.2):
    """ranges with a teammate's round body at centre in the way, and which beams hit it."""
    x, y, th = pose
    dx, dy = np.cos(th + angles), np.sin(th + angles)
    ox, oy = centre[0] - x, centre[1] - y
    along = ox * dx + oy * dy
    miss2 = ox**2 + oy**2 - along**2
    t = along - np.sqrt(np.maximum(radius_m**2 - miss2, 0.0))
    on_body = (miss2 < radius_m**2) & (t > 0) & (t < ranges)
    return np.where(on_body, t, ranges), on_body


def test_returns_on_a_teammate_are_told_apart_from_the_walls():
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    rng = np.random.default_rng(2)
    pose = (3.0, 2.0, 0.3)
    walls = _room_scan(pose, angles, rng)
    for centre in [(3.8, 2.3), (1.0, 1.0), (5.5, 3.6)]:  # near, far, by a corner
        ranges, on_body = _with_teammate(pose, angles, walls, centre)
        moving = small_foreground_returns(ranges, angles, 10.0, 0.5, 0.15)
        assert on_body.sum() >= 3
        assert np.array_equal(moving, on_body)
    # A narrower scan: a run at its edge has no known beam beyond, so it is kept.
    ranges = np.full(180, 5.0)
    ranges[:3] = ranges[90:93] = 1.0
    moving = small_foreground_returns(ranges, np.linspace(-1.5, 1.5, 180), 10.0, 0.5, 0.15)
    assert np.flatnonzero(moving).tolist() == [90, 91, 92]


def _small_foreground_twin(ranges, angles, max_range_m, max_width_m, jump_m):
    """small_foreground_returns in plain NumPy: rolled so that no run crosses the array's end,
    runs cut where neighbours differ by more than jump_m, each judged by its ends."""
    hit = np.isfinite(ranges) & (ranges > 0) & (ranges < max_range_m)
    n = ranges.size
    out = np.zeros(n, bool)
    if n < 2 or not hit.any():
        return out
    r = np.where(hit, ranges, np.inf)
    wraps = n * abs((angles[-1] - angles[0]) / (n - 1)) >= 2 * math.pi - 1e-6
    shift = 0
    with np.errstate(invalid="ignore"):
        if wraps:
            nxt = np.roll(r, -1)
            breaks = ~(np.isfinite(r) & np.isfinite(nxt)) | (np.abs(r - nxt) > jump_m)
            if not breaks.any():
                return out
            shift = int(np.argmax(breaks)) + 1
            r, angles = np.roll(r, -shift), np.roll(angles, -shift)
        before = np.concatenate([[r[-1] if wraps else -np.inf], r[:-1]])
        after = np.concatenate([r[1:], [r[0] if wraps else -np.inf]])
        ends = ~(np.isfinite(r) & np.isfinite(after)) | (np.abs(r - after) > jump_m)
        ends[-1] = True
        starts = np.concatenate([[True], ends[:-1]])
        first, last = np.flatnonzero(starts), np.flatnonzero(ends)
        x, y = r * np.cos(angles), r * np.sin(angles)
        width = np.hypot(x[first] - x[last], y[first] - y[last])
        small = np.isfinite(r[first]) & (width <= max_width_m)
        small &= (before[first] > r[first] + jump_m) & (after[last] > r[last] + jump_m)
    return np.roll(small[np.cumsum(starts) - 1], shift)


def test_foreground_runs_kernel_agrees_with_its_numpy_twin():
    rng = np.random.default_rng(5)
    levels = np.array([0.0, 0.5, 0.55, 1.0, 2.0, 3.0, 10.0, np.inf, np.nan])
    differing = with_runs = 0
    for _ in range(2000):
        n = int(rng.integers(1, 60))
        wraps = rng.random() < 0.5
        angles = (
            np.linspace(-np.pi, np.pi, n, endpoint=False) if wraps else np.linspace(-1.5, 1.5, n)
        )
        ranges = rng.choice(levels, n) + rng.normal(0.0, 0.03, n) * (rng.random() < 0.5)
        got = small_foreground_returns(ranges, angles, 10.0, 0.5, 0.15)
        differing += not np.array_equal(
            got, _small_foreground_twin(ranges, angles, 10.0, 0.5, 0.15)
        )
        with_runs += got.any()
    assert differing == 0
    assert with_runs > 500  # the cases hold runs to find, not only empty answers


def _corridor_scan(pose, angles, rng, noise_m=0.01):
    """Ranges [m] from pose to the walls of a long corridor along x (y = 0.037 and 2.037 m):
    nothing in range ahead or behind, so only the walls' sides are seen."""
    x, y, th = pose
    s = np.sin(th + angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        ty = np.where(s > 0, (2.037 - y) / s, (0.037 - y) / s)
    ranges = np.where(ty > 0, ty, np.inf) + rng.normal(0.0, noise_m, angles.size)
    return np.where(ranges < 10.0, ranges, np.inf)


@pytest.mark.parametrize("moving_width_m", [0.5, 0.0])
def test_a_teammate_driving_beside_the_robot_does_not_hold_its_estimate_back(moving_width_m):
    rng = np.random.default_rng(3)
    slam = LocalSlam(AgentConfig(moving_width_m=moving_width_m), LOGODDS_MODEL)
    inc = 2 * np.pi / 360
    angles = -np.pi + inc * np.arange(360)
    # Down a corridor, a teammate 0.6 m to the side drives along at the same speed: its body
    # stays where it was relative to the robot, as if neither moved. Along the corridor only
    # the teammate, the odometry (here exact) and where the walls' ends at 10 m range fall
    # tell where the robot is.
    for k in range(40):
        truth = (0.1 * k, 1.0, 0.0)
        scan = _corridor_scan(truth, angles, rng)
        ranges, _ = _with_teammate(truth, angles, scan, (truth[0], 1.6))
        odom = (0.1 * k, 0.0, 0.0)  # in the start frame: the robot starts at (0, 1)
        slam.update(Scan("r0", k, ranges, -np.pi, inc, 10.0, odom), odom)
    if moving_width_m:
        assert abs(slam.pose[0] - 3.9) < 0.3
    else:  # matched to the teammate's body, the estimate stays at the start
        assert abs(slam.pose[0]) < 0.5


@pytest.mark.sim
@pytest.mark.parametrize("sided", [True, False])
def test_a_robot_going_through_a_door_is_not_pulled_back_by_the_wall_beside_it(sided):
    """A 0.1 m wall with a door splits a 4 x 16 m hall; the robot drives through the door, its
    scans matched from exact odometry. Past the door it sees the wall's far face for the
    first time, two cells from the near face it mapped before: paired with the near face,
    those points pull the estimate back, towards the wall's thickness; only the hall's ends,
    8 m away, hold it."""
    from fleetmap.gridmap.scoring import TruthRaster
    from fleetmap.sim.scene import Scene

    occ = np.zeros((320, 80), bool)  # 4 x 16 m at 0.05 m
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    occ[160:162, :] = True  # the wall: y = 8.0 .. 8.1 m
    occ[160:162, 30:50] = False  # its door: x = 1.5 .. 2.5 m
    scene = Scene(TruthRaster(occ, 0.05, 0, 0), 1, 0.2)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    rng = np.random.default_rng(4)
    # Headed 25 deg off the walls, so the map (the robot's start frame) sees them slanted.
    path = [(2.0, 6.0 + 0.05 * k, math.radians(115.0)) for k in range(70)]
    start = invert(path[0])
    matcher = ScanMatcher(MatcherConfig(sided_walls=sided))
    estimate, errors = compose(start, path[0]), []
    for k, world in enumerate(path):
        truth = compose(start, world)
        if k:
            estimate = compose(estimate, compose(invert(compose(start, path[k - 1])), truth))
        scene.place([world])
        ranges = scene.cast([world], angles, 10.0, False)[0]
        ranges = np.where(ranges < 10.0, ranges + rng.normal(0, 0.01, ranges.size), ranges)
        estimate, _ = matcher.match(estimate, ranges, angles, 10.0)
        errors.append(math.hypot(estimate[0] - truth[0], estimate[1] - truth[1]))
    scene.close()
    # Seeds 4-7: at most 0.6-1.0 cm sided, 2.6-3.2 cm without sides.
    if sided:
        assert max(errors) < 0.015
    else:
        assert max(errors) > 0.02
