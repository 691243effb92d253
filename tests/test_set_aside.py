"""The merger core sets targets aside: for the robot that reached or failed to reach one, for
every robot once one drove to it and reached it (its frontier left is what no sensor resolves
from there) or once two robots failed to reach it. Before, each robot in turn chased a frontier
behind a 0.8 m gap in a thin wall on Stage's hospital_section plan (4 robots, hungarian, seeds 0
and 3), each giving it up only after 40 s or more. A target sent to a robot standing at it is
set aside for that robot only: robots started together on that plan (seed 4) reached such
targets among each other's shadows, banned them for all and ended "explored" at 0.07 coverage."""

import numpy as np
import pytest
from test_goal_flips import FREE_LO, J0, J1, WALL_LO, corridor_delta

from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.transport.messages import Delta, PoseEstimate, Status

TICK_S = 0.1
EVERY = 10  # ticks per assignment round at assign_period_s = 1 s
NEAR, FAR = "B", "A"  # the corridor's frontiers at x = -5 m and x = +10 m


class Team:
    """Robots standing in test_goal_flips' corridor (r0's map is the global one)."""

    def __init__(self, xs_m: list[float]):
        self.robots = [f"r{n}" for n in range(len(xs_m))]
        self.xs_m = xs_m
        self.merger = Merger(
            self.robots,
            MergerConfig(strategy="nearest"),
            TICK_S,
            {r: (0.0, 0.0, 0.0) for r in self.robots},
        )
        self.n = 0
        self.goal_ids = {r: -1 for r in self.robots}
        self.targets: dict[str, str] = {}
        self.explored = False

    def round(self) -> dict[str, str]:
        """One assignment round; each robot's current target, B or A."""
        self.n += 1
        k = self.n * EVERY
        self.merger.on_delta(corridor_delta(self.n, self.xs_m[0]))
        for r, x in zip(self.robots, self.xs_m, strict=True):
            self.merger.on_pose(PoseEstimate(r, k, (x, 0.0, 0.0)))
        out, self.explored, _ = self.merger.tick(k)
        for robot, channel, goal in out:
            if channel == "goal" and goal.goal_id >= 0:
                self.goal_ids[robot] = goal.goal_id
                self.targets[robot] = NEAR if goal.x_m < 0 else FAR
                self.merger.on_status(Status(robot, k, "driving", goal.goal_id))
        return dict(self.targets)

    def ends(self, robot: str, state: str) -> None:
        self.merger.on_status(Status(robot, self.n * EVERY + 1, state, self.goal_ids[robot]))


def test_every_robot_takes_the_nearest_frontier_at_first():
    assert Team([-1.0, 1.0, 2.0]).round() == {"r0": NEAR, "r1": NEAR, "r2": NEAR}


def test_a_target_reached_is_set_aside_for_every_robot():
    team = Team([-1.0, 1.0])
    team.round()
    team.ends("r0", "reached")
    assert team.round() == {"r0": FAR, "r1": FAR}


def test_a_target_reached_where_the_robot_stood_is_set_aside_for_that_robot_only():
    team = Team([-4.5, 1.0])  # r0 is 0.45 m from B's target, within set_aside_radius_m
    team.round()
    team.ends("r0", "reached")
    assert team.round() == {"r0": FAR, "r1": NEAR}


def test_a_reach_does_not_count_as_a_robot_that_gave_up():
    team = Team([-4.5, 1.0, 2.0])
    team.round()
    team.ends("r0", "reached")
    team.round()
    team.ends("r1", "unreachable")
    assert team.round() == {"r0": FAR, "r1": FAR, "r2": NEAR}


def test_one_robot_that_cannot_reach_a_target_leaves_it_to_the_others():
    team = Team([-1.0, 1.0, 2.0])
    team.round()
    team.ends("r0", "unreachable")
    assert team.round() == {"r0": FAR, "r1": NEAR, "r2": NEAR}


def test_a_target_two_robots_cannot_reach_is_set_aside_for_all():
    team = Team([-1.0, 1.0, 2.0])
    team.round()
    team.ends("r0", "unreachable")
    team.round()
    team.ends("r1", "unreachable")
    assert team.round() == {"r0": FAR, "r1": FAR, "r2": FAR}
    events = [(r, event) for _, r, _, event, _, _ in team.merger.goal_log]
    assert events == [
        ("r0", "sent"),
        ("r1", "sent"),
        ("r2", "sent"),
        ("r0", "unreachable"),
        ("r0", "sent"),
        ("r1", "unreachable"),
        ("r1", "sent"),
        ("r2", "sent"),
    ]


def give_up_both(team: Team) -> None:
    """r0, then r1, give up B; then both give up A: every frontier is set aside for both."""
    for target in (NEAR, FAR):
        for robot in team.robots:
            if team.round()[robot] == target:
                team.ends(robot, "unreachable")


def test_set_asides_are_lifted_once_every_frontier_is_set_aside():
    team = Team([-1.0, 1.0])
    team.round()
    give_up_both(team)
    assert team.round() == {"r0": NEAR, "r1": NEAR}
    assert team.merger.set_aside_lifts == 1 and not team.explored


def test_exploration_ends_when_every_frontier_is_set_aside_again_on_a_map_that_did_not_grow():
    team = Team([-1.0, 1.0])
    team.round()
    give_up_both(team)
    give_up_both(team)
    rounds = [team.round() and team.explored for _ in range(3)]
    assert team.merger.set_aside_lifts == 1
    assert rounds == [False, False, True]  # end_after_rounds (3) rounds without a candidate


def test_a_robot_left_without_a_goal_beside_a_reachable_frontier_counts_as_idle():
    """idle_with_frontier_s: r1 gave up the far frontier and the near one is set aside for
    all, so while r0 still drives to the far one r1 gets none, frontiers reachable for it:
    each such round is one assignment period idle. frontier_cells: the corridor's two open
    ends, each a column of free cells across the corridor and its two walls (corridor_delta
    frees the whole end column)."""
    team = Team([-1.0, 1.0])
    team.round()
    team.ends("r0", "reached")  # near: reached from afar, set aside for both
    assert team.round() == {"r0": FAR, "r1": FAR}
    team.ends("r1", "unreachable")  # far: set aside for r1 only
    for _ in range(3):
        team.round()
    assert team.merger.idle_with_frontier_s == {"r0": 0.0, "r1": 3.0}
    assert team.merger.frontier_cells() == {"reachable": 2 * (J1 - J0 + 2), "unreachable": 0}


def furniture_outline_delta(seq: int) -> Delta:
    """Beside the corridor, beyond its top wall: a 12 x 12 cell box whose wall ring holds a
    ring of free cells round an unknown 8 x 8 inside, as rays that went a cell into a piece
    of furniture leave it. Its free ring is a frontier of 32 cells (corners have no unknown
    4-neighbour) that no robot can reach."""
    n = 12
    r, c = np.mgrid[:n, :n]
    ring = np.minimum(np.minimum(r, n - 1 - r), np.minimum(c, n - 1 - c))  # 0 at the edge
    keep = ring <= 1
    value = np.where(ring == 0, WALL_LO, FREE_LO)[keep]
    return Delta(
        "r0",
        seq,
        seq,
        (0.0, 0.0, 0.0),
        0,
        J1 + 3,
        n,
        n,
        np.flatnonzero(keep.ravel()).astype(np.int64),
        value.astype(np.int16),
        np.ones(value.size, bool),
        value_type="i2",
    )


def test_a_frontier_no_robot_can_reach_is_counted_apart():
    """frontier_cells: the inside of a box outline is a frontier, but not one a robot in a
    closed corridor (or an open one) can reach; the corridor's open end is."""
    merger = Merger(["r0"], MergerConfig(strategy="nearest"), TICK_S, {"r0": (0.0, 0.0, 0.0)})
    merger.on_delta(corridor_delta(1, 0.0, b_open=False, a_open=False))
    merger.on_delta(furniture_outline_delta(2))
    merger.on_pose(PoseEstimate("r0", 10, (0.0, 0.0, 0.0)))
    assert merger.frontier_cells() == {"reachable": 0, "unreachable": 32}
    merger.on_delta(corridor_delta(3, 0.0, b_open=False, a_open=True))
    assert merger.frontier_cells() == {"reachable": J1 - J0 + 2, "unreachable": 32}


def pocket_delta(seq: int) -> Delta:
    """test_strategies' pocket room (a gap of 0.3 m in a row of desks) as r0's whole map."""
    return delta_of_classes(pocket_classes(), seq)


def pocket_classes() -> np.ndarray:
    from test_strategies import pocket_map

    return pocket_map(gap_cells=6)


def delta_of_classes(classes: np.ndarray, seq: int) -> Delta:
    """r0's whole map of a class map, each known cell at a wall's or free space's log-odds."""
    from fleetmap.gridmap.cells import OCCUPIED, UNKNOWN

    h, w = classes.shape
    value = np.where(classes == OCCUPIED, WALL_LO, FREE_LO).astype(np.int16)
    return Delta(
        "r0",
        seq,
        seq,
        (0.5, 3.45, 0.0),
        0,
        0,
        w,
        h,
        np.arange(h * w, dtype=np.int64),
        value.ravel(),
        (classes != UNKNOWN).ravel(),
        value_type="i2",
    )


def test_a_place_a_pocket_was_looked_at_from_sets_the_pocket_aside():
    """A frontier behind a gap too narrow is offered at a place that sees it; once the robot
    got there, the frontier is set aside, not offered again from the next place that sees it
    (in the idle-robot-office world that walk sent one robot 890 goals)."""
    config = MergerConfig(strategy="nearest", view_radius_m=4.0)
    merger = Merger(["r0"], config, TICK_S, {"r0": (0.0, 0.0, 0.0)})
    merger.on_delta(pocket_delta(1))
    merger.on_pose(PoseEstimate("r0", EVERY, (0.5, 3.45, 0.0)))
    goals = [g for _, ch, g in merger.tick(EVERY)[0] if ch == "goal" and g.goal_id >= 0]
    assert len(goals) == 1 and goals[0].y_m > 3.05  # on the robot's side of the desks
    merger.on_status(Status("r0", EVERY, "driving", goals[0].goal_id))
    merger.on_pose(PoseEstimate("r0", 2 * EVERY, (goals[0].x_m, goals[0].y_m, 0.0)))
    merger.on_status(Status("r0", 2 * EVERY, "reached", goals[0].goal_id))
    assert merger.set_aside["r0"] == [pytest.approx((goals[0].x_m, goals[0].y_m))]
    (pocket,) = merger.looked_at  # the frontier it looked at, beyond the desks
    assert pocket[1] < 2.9
    # not offered again from another place, such as the one nearest the room's other side
    # (the map did not change: the test's robot has no lidar)
    for k in range(3, 8):
        merger.on_pose(PoseEstimate("r0", k * EVERY, (3.5, 3.45, 0.0)))
        out = merger.tick(k * EVERY)[0]
        assert [g for _, ch, g in out if ch == "goal" and g.goal_id >= 0] == []


def test_a_robot_moved_off_a_frontier_too_often_looks_at_a_pocket_instead():
    """A frontier that comes and goes (B), deferred for the robot after it was moved off it
    goal_flip_limit times, is not offered alone while a pocket behind desks waits to be looked
    at: alone, it sent one robot of the one-robot office (seed 4) back and forth between the
    two for 400 s."""
    from fleetmap.gridmap.cells import FREE, UNKNOWN

    classes = pocket_classes()
    classes[95:110, 55:70] = UNKNOWN  # B: an unknown patch in the robot's half of the room
    merger = Merger(
        ["r0"], MergerConfig(strategy="nearest", view_radius_m=4.0), TICK_S, {"r0": (0.0,) * 3}
    )
    merger.on_delta(delta_of_classes(classes, 1))
    merger.on_pose(PoseEstimate("r0", EVERY, (0.5, 3.45, 0.0)))
    (b,) = [g for _, ch, g in merger.tick(EVERY)[0] if ch == "goal" and g.goal_id >= 0]
    assert b.y_m > 4.6 and merger.looking_at["r0"] is None  # B first: a path reaches it
    merger.on_status(Status("r0", EVERY, "driving", b.goal_id))
    merger.deferred["r0"].append((b.x_m, b.y_m))
    goals = [g for _, ch, g in merger.tick(2 * EVERY)[0] if ch == "goal" and g.goal_id >= 0]
    assert len(goals) == 1 and 3.05 < goals[0].y_m < 4.6  # a place beside the desks
    assert merger.looking_at["r0"][1] < 2.9  # looking at the pocket beyond them
    assert classes[int(goals[0].y_m / 0.05), int(goals[0].x_m / 0.05)] == FREE
