"""Two robots meeting in a doorway: each maps the other as an obstacle and finds no path, so
without yielding both would stop there for good. Real agent cores and the real PyBullet sim
core stepped together (no transport)."""

import math

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.agents.navigation import GoalApproach
from fleetmap.gridmap.scoring import TruthRaster
from fleetmap.gridmap.transform import apply, invert
from fleetmap.sim.config import SimConfig
from fleetmap.sim.simulation import Simulation
from fleetmap.sim.worlds import World
from fleetmap.transport.messages import Goal, Scan

pytestmark = pytest.mark.sim

TICK_S = 0.1
# Navigation on its own: exact odometry and noiseless rays, no scan matching.
EXACT_SIM = SimConfig(lidar_noise_m=0.0, perfect_odometry=True)


def _two_rooms() -> World:
    """8 x 4 m, a wall at x = 4 m with one 0.9 m door at y = 1.55..2.45 m."""
    occ = np.zeros((80, 160), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:, 80] = True
    occ[31:49, 80] = False
    return World("two rooms", TruthRaster(occ, 0.05, 0, 0))


def _run(agents: list[Agent], sim: Simulation, ticks: int, start_tick: int = 0) -> list[list]:
    """Step sim and agents together; returns each robot's state per tick."""
    c = sim.config
    states: list[list] = [[] for _ in agents]
    for k in range(start_tick, start_tick + ticks):
        ranges = sim.scans()
        commands = []
        for n, agent in enumerate(agents):
            odom = sim.odometry(n)
            scan = Scan(
                agent.robot_id,
                k,
                ranges[n],
                sim.angle_min,
                sim.angle_inc,
                c.lidar_max_range_m,
                odom,
            )
            _, cmd = agent.step(k, scan, odom)
            commands.append((cmd.v_mps, cmd.w_radps))
            states[n].append(agent.state)
        sim.move(commands)
    return states


def _goal_in_own_frame(sim: Simulation, n: int, goal_id: int, xy: tuple[float, float]) -> Goal:
    local = apply(invert(sim.starts[n]), *xy)
    return Goal(f"r{n}", 0, goal_id, local[0], local[1])


@pytest.mark.slow
@pytest.mark.parametrize("max_yields", [0, 1])
def test_robots_that_block_each_other_in_a_door_yield_by_rank_and_both_get_through(max_yields):
    # Facing each other across the door, 3 m apart; each wants the other's room.
    starts = [(2.5, 2.0, 0.0), (5.5, 2.0, math.pi)]
    goals = [(7.0, 2.0), (1.0, 2.0)]
    sim = Simulation(_two_rooms(), starts, EXACT_SIM, 0)
    config = AgentConfig(max_yields=max_yields, scan_matching=False)
    agents = [Agent(f"r{n}", config, TICK_S, rank=n) for n in range(2)]
    for _ in range(10):  # a first look around before the goals arrive
        _run(agents, sim, 1)
    for n, agent in enumerate(agents):
        agent.on_goal(_goal_in_own_frame(sim, n, 1, goals[n]))
    states = _run(agents, sim, 600, start_tick=10)
    reached = [math.dist(sim.poses[n][:2], goals[n]) < 0.5 for n in range(2)]
    if max_yields == 0:  # the old behaviour: both give up in front of the door
        assert [s[-1] for s in states] == ["unreachable", "unreachable"]
        assert reached == [False, False]
    else:
        # Rank 0 waits 2 s after backing away, rank 1 waits 4 s: rank 0 goes through first and
        # rank 1 finds it in the door, so it gives up until the merger's next goal.
        assert "blocked" in states[0] and "blocked" in states[1]
        assert reached[0] and states[0][-1] == "reached"
        assert states[1][-1] == "unreachable"
        agents[1].on_goal(_goal_in_own_frame(sim, 1, 2, goals[1]))
        _run(agents, sim, 400, start_tick=610)
        assert math.dist(sim.poses[1][:2], goals[1]) < 0.5
    sim.close()


def test_goal_approach_counts_a_plan_shorter_than_the_best_by_half_a_metre_as_progress():
    # Driving straight at 0.5 m/s, replanning each second (10 ticks): never stalled.
    steady = GoalApproach()
    for s in range(60):
        steady.planned(10 * s, 30.0 - 0.5 * s)
        assert not steady.stalled(10 * s, 400)
    # Back and forth between two routes, 12 m and 14 m long: stalled 400 ticks after the
    # first plan, and not a tick earlier.
    swaying = GoalApproach()
    for s in range(60):
        swaying.planned(10 * s, 12.0 if s % 2 else 14.0)
        assert swaying.stalled(10 * s, 400) == (10 * s >= 10 + 400)
    # Plans 1 m shorter each second till a wall found at 10 s makes the next 10 m longer
    # (21 m -> 31 m): no progress till a plan is below 20.5 m, at 21 s.
    detour = GoalApproach()
    lengths = [30.0 - s for s in range(10)] + [41.0 - s for s in range(10, 30)]
    progress_ticks = []
    for s, length in enumerate(lengths):
        detour.planned(10 * s, length)
        if detour.best_tick == 10 * s:
            progress_ticks.append(10 * s)
        if s == 20:  # 11 s since the last progress
            assert detour.stalled(200, 110) and not detour.stalled(200, 111)
    assert progress_ticks == [10 * s for s in range(10)] + [10 * s for s in range(21, 30)]
    assert not GoalApproach().stalled(10**6, 1)  # nothing planned yet


@pytest.mark.parametrize("stall_after_s", [2.0, 40.0])
def test_a_robot_that_comes_no_nearer_its_goal_gives_it_up(stall_after_s):
    """The robot is held still (its commands turn it, never move it) with blocked_after_s long:
    the goal ends as unreachable stall_after_s after its first plan."""
    sim = Simulation(_two_rooms(), [(1.0, 2.0, 0.0)], EXACT_SIM, 0)
    config = AgentConfig(stall_after_s=stall_after_s, blocked_after_s=1000.0, scan_matching=False)
    agent = Agent("r0", config, TICK_S)
    agent.on_goal(_goal_in_own_frame(sim, 0, 1, (3.0, 2.0)))
    states = []
    for k in range(round(45.0 / TICK_S)):
        ranges = sim.scans()
        odom = sim.odometry(0)
        scan = Scan("r0", k, ranges[0], sim.angle_min, sim.angle_inc, 10.0, odom)
        _, cmd = agent.step(k, scan, odom)
        sim.move([(0.0, cmd.w_radps)])
        states.append(agent.state)
    sim.close()
    first_plan = states.index("driving")
    gave_up = states.index("unreachable")
    assert gave_up - first_plan == round(stall_after_s / TICK_S)
    assert set(states[first_plan:gave_up]) == {"driving"}


def _door_world(width_m: float) -> World:
    """8 x 4 m, a 0.2 m wall at x = 4 m with a door of width_m centred on y = 2 m."""
    occ = np.zeros((80, 160), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:, 80:84] = True
    half = round(width_m / 0.05 / 2)
    occ[40 - half : 40 + half, 80:84] = False
    return World("door", TruthRaster(occ, 0.05, 0, 0))


@pytest.mark.parametrize("offset_m", [0.13, 0.2])
def test_a_robot_that_hits_a_tight_door_frame_backs_off_aligns_and_gets_through(offset_m):
    """0.3 m before a 0.6 m door (0.2 m wider than the robot), offset_m off its axis: the robot
    turns into the door and hits its frame. It used to back off 0.15 m and hit it again, till it
    gave up (the Stage hospital_section plan's 0.65 m doors held a 1-robot run for 200 s); it
    now backs off 0.4 m and turns in place until it faces the path, and gets through."""
    sim = Simulation(_door_world(0.6), [(3.7, 2.0 + offset_m, 0.0)], EXACT_SIM, 0)
    agent = Agent("r0", AgentConfig(scan_matching=False), TICK_S)
    _run([agent], sim, 10)
    agent.on_goal(_goal_in_own_frame(sim, 0, 1, (6.0, 2.0)))
    states = _run([agent], sim, 300, start_tick=10)[0]
    assert sim.collisions[0] > 0  # it did hit the frame
    assert states[-1] == "reached" and math.dist(sim.poses[0][:2], (6.0, 2.0)) < 0.5
    sim.close()
