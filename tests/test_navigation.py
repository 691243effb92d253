"""Two robots meeting in a doorway: each maps the other as an obstacle and finds no path, so
without yielding both would stop there for good. Real agent cores and the real PyBullet sim
core stepped together (no transport)."""

import math

import numpy as np
import pytest

from agents.agent import Agent
from agents.config import AgentConfig
from gridmap.scoring import TruthRaster
from gridmap.transform import apply, invert
from sim.config import SimConfig
from sim.simulation import Simulation
from sim.worlds import World
from transport.messages import Goal, Scan

pytestmark = pytest.mark.sim

TICK_S = 0.1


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
            scan = Scan(agent.robot_id, k, ranges[n], sim.angle_min, sim.angle_inc,
                        c.lidar_max_range_m, odom)
            _, cmd = agent.step(k, scan, odom)
            commands.append((cmd.v_mps, cmd.w_radps))
            states[n].append(agent.state)
        sim.move(commands)
    return states


def _goal_in_own_frame(sim: Simulation, n: int, goal_id: int, xy: tuple[float, float]) -> Goal:
    local = apply(invert(sim.starts[n]), *xy)
    return Goal(f"r{n}", 0, goal_id, local[0], local[1])


@pytest.mark.parametrize("max_yields", [0, 1])
def test_robots_that_block_each_other_in_a_door_yield_by_rank_and_both_get_through(max_yields):
    # Facing each other across the door, 3 m apart; each wants the other's room.
    starts = [(2.5, 2.0, 0.0), (5.5, 2.0, math.pi)]
    goals = [(7.0, 2.0), (1.0, 2.0)]
    sim = Simulation(_two_rooms(), starts, SimConfig(lidar_noise_m=0.0), 0)
    config = AgentConfig(max_yields=max_yields)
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
