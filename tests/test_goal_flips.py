"""The merger core against a frontier that comes and goes as the robot nears it: the livelock
found in a 1-robot office run (seed 5), where a wall corner grazed from afar read as open, from
near as closed, and the robot drove back and forth between it and a far frontier for 900 s."""

import numpy as np

from merger.config import MergerConfig
from merger.merger import Merger
from transport.messages import Delta, PoseEstimate

TICK_S = 0.1
RES_M = 0.05
FREE_LO, WALL_LO = -40, 40  # log-odds units
# A corridor 15 m x 1 m along x, cells i in [-100, 200), j in [-10, 10), walls along both
# sides: open at x = +10 m (frontier A, far) and at x = -5 m (frontier B, near) unless B's end
# column is occupied; with top_open, the top wall over x in [0, 10) m is not mapped.
I0, I1, J0, J1 = -100, 200, -10, 10


def corridor_delta(seq: int, x_m: float, b_open: bool = True, top_open: bool = False) -> Delta:
    i, j = np.meshgrid(np.arange(I0, I1), np.arange(J0 - 1, J1 + 1))
    value = np.where((j < J0) | (j >= J1), WALL_LO, FREE_LO)
    value[:, 0] = FREE_LO if b_open else WALL_LO
    known = ~(top_open & (j >= J1) & (i >= 0))
    width, height = I1 - I0, J1 - J0 + 2
    index = ((j - (J0 - 1)) * width + (i - I0)).ravel().astype(np.int64)
    return Delta("r0", seq, seq, (x_m, 0.0, 0.0), I0, J0 - 1, width, height, index,
                 value.ravel().astype(np.int16), known.ravel(), value_type="i2")


def goal_sequence(config: MergerConfig, rounds: int = 30) -> list[str]:
    """Which frontier the robot is sent to, round by round, when it walks towards each goal
    and frontier B closes once it is within 2 m of it and opens again once it is 4 m away."""
    merger = Merger(["r0"], config, TICK_S, {"r0": (0.0, 0.0, 0.0)})
    every = round(config.assign_period_s / TICK_S)
    x_m, sent, target, last_id = -1.0, [], None, -1
    for n in range(rounds):
        b_open = x_m > -3.0
        merger.on_delta(corridor_delta(n + 1, x_m, b_open))
        merger.on_pose(PoseEstimate("r0", n * every, (x_m, 0.0, 0.0)))
        for _, channel, goal in merger.tick(n * every)[0]:
            if channel == "goal" and goal.goal_id != last_id:  # not a repeat of the last
                target, last_id = ("B" if goal.x_m < 0 else "A"), goal.goal_id
                sent.append(target)
        x_m = -3.5 if target == "B" else -1.0  # walked towards it within the round
    return sent


def test_without_the_guard_the_robot_is_sent_back_and_forth_for_good():
    sent = goal_sequence(MergerConfig(strategy="nearest", goal_flip_limit=1000))
    assert len(sent) >= 28  # a new goal nearly every round
    assert sent[:2] == ["B", "A"] and sent[-2:] in (["A", "B"], ["B", "A"])


def test_a_target_the_robot_keeps_being_moved_off_is_set_aside_and_the_other_kept():
    for limit in (1, 3):
        sent = goal_sequence(MergerConfig(strategy="nearest", goal_flip_limit=limit))
        # sent to B once, then back to it `limit` times after being moved off it; then A for good
        assert sent.count("B") == limit
        assert sent[-1] == "A" and len(sent) == 2 * limit


def test_a_target_that_moves_a_little_is_not_a_flip():
    """The nearest cell of a long frontier (the unmapped top wall) moves with the robot: as the
    robot sways 0.4 m to and fro its target does too, a new goal each round, but one within
    set_aside_radius_m of the last is not being moved off it."""
    config = MergerConfig(strategy="nearest", goal_flip_limit=1)
    merger = Merger(["r0"], config, TICK_S, {"r0": (0.0, 0.0, 0.0)})
    every = round(config.assign_period_s / TICK_S)
    goals = []
    for n in range(12):
        x_m = 2.0 + 0.4 * (n % 2)
        merger.on_delta(corridor_delta(n + 1, x_m, top_open=True))
        merger.on_pose(PoseEstimate("r0", n * every, (x_m, 0.0, 0.0)))
        goals += [(x_m, m) for _, ch, m in merger.tick(n * every)[0] if ch == "goal"]
    assert len({g.goal_id for _, g in goals}) >= 10  # a new goal nearly every round
    assert max(abs(g.x_m - x) for x, g in goals) < 0.5  # above the robot: the same frontier
    assert merger.flips_set_aside == 0
