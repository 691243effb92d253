"""The merger core against a frontier that comes and goes as the robot nears it: the livelock
found in a 1-robot office run (seed 5), where a wall corner grazed from afar read as open, from
near as closed, and the robot drove back and forth between it and a far frontier for 900 s."""

import numpy as np

from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.transport.messages import Delta, Goal, PoseEstimate, Status

TICK_S = 0.1
FREE_LO, WALL_LO = -40, 40  # log-odds units
# A corridor 15 m x 1 m along x at 5 cm, cells i in [-100, 200), j in [-10, 10), walls along
# both sides: open at x = +10 m (frontier A, far) and at x = -5 m (frontier B, near) unless
# their end columns are walls; with top_open_from_m the top wall from there to x = 10 m is not
# mapped.
I0, I1, J0, J1 = -100, 200, -10, 10


def corridor_delta(
    seq: int,
    x_m: float,
    b_open: bool = True,
    a_open: bool = True,
    top_open_from_m: float | None = None,
) -> Delta:
    i, j = np.meshgrid(np.arange(I0, I1), np.arange(J0 - 1, J1 + 1))
    value = np.where((j < J0) | (j >= J1), WALL_LO, FREE_LO)
    value[:, 0] = FREE_LO if b_open else WALL_LO
    value[:, -1] = FREE_LO if a_open else WALL_LO
    top_i = I1 if top_open_from_m is None else round(top_open_from_m / 0.05)
    known = ~((j >= J1) & (i >= top_i))
    width, height = I1 - I0, J1 - J0 + 2
    index = ((j - (J0 - 1)) * width + (i - I0)).ravel().astype(np.int64)
    return Delta(
        "r0",
        seq,
        seq,
        (x_m, 0.0, 0.0),
        I0,
        J0 - 1,
        width,
        height,
        index,
        value.ravel().astype(np.int16),
        known.ravel(),
        value_type="i2",
    )


class Corridor:
    """One robot in the corridor and the merger core, one assignment round at a time."""

    def __init__(self, config: MergerConfig):
        self.merger = Merger(["r0"], config, TICK_S, {"r0": (0.0, 0.0, 0.0)})
        self.every = round(config.assign_period_s / TICK_S)
        self.n = 0
        self.goal: Goal | None = None

    def round(self, x_m: float, **ends) -> list[Goal]:
        """The map as seen from x_m, then one round: the new goals (not repeats of the last)."""
        self.n += 1
        k = self.n * self.every
        self.merger.on_delta(corridor_delta(self.n, x_m, **ends))
        self.merger.on_pose(PoseEstimate("r0", k, (x_m, 0.0, 0.0)))
        new = [
            g
            for _, ch, g in self.merger.tick(k)[0]
            if ch == "goal" and (self.goal is None or g.goal_id != self.goal.goal_id)
        ]
        self.goal = new[-1] if new else self.goal
        return new

    def flip_flop(self, rounds: int) -> list[str]:
        """Frontier B closes once the robot is within 2 m of it and opens again once it is 4 m
        away; the robot walks towards its goal within each round. Which one it is sent to."""
        sent = []
        for _ in range(rounds):
            x_m = -3.5 if self.goal is not None and self.goal.x_m < 0 else -1.0
            sent += ["B" if g.x_m < 0 else "A" for g in self.round(x_m, b_open=x_m > -3.0)]
        return sent


def test_without_the_guard_the_robot_is_sent_back_and_forth_for_good():
    sent = Corridor(MergerConfig(strategy="nearest", goal_flip_limit=1000)).flip_flop(30)
    assert len(sent) >= 28  # a new goal nearly every round
    assert sent[:2] == ["B", "A"] and sent[-2:] in (["A", "B"], ["B", "A"])


def test_a_target_the_robot_keeps_being_moved_off_is_deferred_and_the_other_kept():
    for limit in (1, 3):
        corridor = Corridor(MergerConfig(strategy="nearest", goal_flip_limit=limit))
        sent = corridor.flip_flop(30)
        # sent to B once, then back to it `limit` times after being moved off it; then A for good
        assert sent.count("B") == limit
        assert sent[-1] == "A" and len(sent) == 2 * limit
        assert corridor.merger.flips_deferred >= 1


def test_the_deferral_ends_with_the_goal_kept_or_when_nothing_else_is_left():
    corridor = Corridor(MergerConfig(strategy="nearest", goal_flip_limit=1))
    assert corridor.flip_flop(6) == ["B", "A"]
    k = corridor.n * corridor.every
    corridor.merger.on_status(Status("r0", k, "reached", corridor.goal.goal_id))
    # A done: B is offered again, before an opening in the top wall 9 m away
    assert [g.x_m < 0 for g in corridor.round(-1.0, top_open_from_m=8.0)] == [True]

    corridor = Corridor(MergerConfig(strategy="nearest", goal_flip_limit=1))
    assert corridor.flip_flop(6) == ["B", "A"]
    new = corridor.round(-1.0, a_open=False)  # A is gone: the deferred B is all there is
    assert [g.x_m < 0 for g in new] == [True]
    assert not corridor.merger.finished


def test_a_target_that_moves_a_little_is_not_a_flip():
    """The nearest cell of a long frontier (the unmapped top wall) moves with the robot: as the
    robot sways 0.4 m to and fro its target does too, a new goal each round, but one within
    set_aside_radius_m of the last is not being moved off it."""
    corridor = Corridor(MergerConfig(strategy="nearest", goal_flip_limit=1))
    goals = []
    for n in range(12):
        x_m = 2.0 + 0.4 * (n % 2)
        goals += [(x_m, g) for g in corridor.round(x_m, top_open_from_m=0.0)]
    assert len(goals) >= 10  # a new goal nearly every round
    assert max(abs(g.x_m - x) for x, g in goals) < 0.5  # above the robot: the same frontier
    assert corridor.merger.flips_deferred == 0
