"""Assignment strategies, selected by name (merger.strategy).

Built in:
- nearest: each robot takes its cheapest frontier, no coordination (Yamauchi 1998).
- greedy: Burgard et al. 2005, utility minus path cost, utility discounted by the share of a
  frontier a robot at an assigned target would see (walls hide).
- hungarian: optimal one-to-one assignment of robots to frontiers on path cost
  (scipy.optimize.linear_sum_assignment); robots beyond the number of frontiers double up on
  their cheapest one.
- gain: greedy on information gain measured on the map: a target is worth the unknown cells a
  sensor there could see (rays stopped by walls), minus what targets chosen before it already
  claim, so robots are spread by what they will see rather than by distance alone.
- rooms: optimal one-to-one assignment of robots to rooms rather than to frontiers (in the
  manner of Wurm, Stachniss and Burgard 2008): the known free space is cut at doors
  (gridmap.rooms), each robot goes to its cheapest frontier in the room it is given, and a room
  gets a second robot only when there are more robots than rooms.

All of them see path costs on the global map, and give a robot's current target the same
hysteresis bonus, so they differ only in how they coordinate.

Your own strategy: subclass Strategy, give it a name, and register it, either in code with
register_strategy(MyStrategy) or, so that the merger process finds it, as an entry point of your
package in the group "fleetmap.strategies" (see README: Your own strategy).
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from importlib import metadata
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from fleetmap.gridmap.gain import GainMap, view_coverage
from fleetmap.gridmap.paths import coarsen_classes
from fleetmap.merger.assignment import AssignmentProblem, Candidate

if TYPE_CHECKING:
    from fleetmap.merger.config import MergerConfig

ENTRY_POINT_GROUP = "fleetmap.strategies"


class Strategy(ABC):
    """One assignment round: a target per robot (a robot left out gets no goal this round)."""

    name: ClassVar[str]

    def __init__(self, config: MergerConfig):
        self.config = config

    @abstractmethod
    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        """Choose among problem.candidates; return {robot: candidate}."""

    def cost(self, problem: AssignmentProblem, robot: str, cand: Candidate) -> float:
        """Path cost [m] less the hysteresis bonus of the robot's current target."""
        bonus = self.config.hysteresis_m if problem.keeps_target(robot, cand) else 0.0
        return cand.cost_m - bonus

    def sequential(
        self,
        problem: AssignmentProblem,
        utility: Callable[[Candidate], float],
        chosen_one: Callable[[Candidate], None],
    ) -> dict[str, Candidate]:
        """Burgard's sequential assignment: repeatedly give the (robot, candidate) pair of
        highest utility x utility_weight_m - cost to its robot, then tell chosen_one (which
        lowers the utilities the choice covers). Ties go to the first in sorted robot order."""
        left = problem.robots()
        chosen: dict[str, Candidate] = {}
        while left:
            _, robot, cand = max(
                (
                    (utility(x) * self.config.utility_weight_m - self.cost(problem, r, x), r, x)
                    for r in left
                    for x in problem.candidates[r]
                ),
                key=lambda t: t[0],
            )
            chosen[robot] = cand
            left.remove(robot)
            chosen_one(cand)
        return chosen


def one_to_one(costs: dict[str, dict[int, float]]) -> dict[str, int]:
    """The optimal one-to-one matching of robots to options (scipy's linear_sum_assignment)
    given each robot's cost [m] per option it can reach: {robot: option}. A robot is left out
    when the options run out or none of those left to it is reachable."""
    from scipy.optimize import linear_sum_assignment  # see _load_at_start

    robots = sorted(costs)
    options = sorted({o for r in robots for o in costs[r]})
    unreachable = 1e9  # larger than any path cost; such pairs are never kept
    matrix = np.full((len(robots), len(options)), unreachable)
    for a, r in enumerate(robots):
        for b, o in enumerate(options):
            if o in costs[r]:
                matrix[a, b] = costs[r][o]
    return {
        robots[a]: options[b]
        for a, b in zip(*linear_sum_assignment(matrix), strict=True)
        if matrix[a, b] < unreachable
    }


class Nearest(Strategy):
    name = "nearest"

    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        return {
            r: min(problem.candidates[r], key=lambda c, r=r: self.cost(problem, r, c))
            for r in problem.robots()
        }


class Greedy(Strategy):
    name = "greedy"

    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        """Utility 1 per frontier; each chosen target lowers every frontier's utility by the
        share of it a robot there would see (Burgard's visibility discount within
        discount_radius_m, with walls hiding what is behind them: a room another robot is
        sent into is worth little, the room behind its wall keeps its worth)."""
        radius_cells = self.config.discount_radius_m / problem.res_m
        utility = [1.0] * len(problem.frontier_xy)

        def discount(cand: Candidate) -> None:
            view = problem.cell_of(cand.target_xy)
            for f, (rows, cols) in enumerate(problem.frontier_rc):
                if utility[f] > 0.0:
                    utility[f] *= 1.0 - view_coverage(
                        problem.classes, view, rows, cols, radius_cells
                    )

        return self.sequential(problem, lambda x: utility[x.frontier], discount)


def _load_at_start(*modules: str) -> None:
    """Import what a strategy needs when the merger makes it, before it reports ready, not in
    its first assignment tick. Not at this module's top: agents and the sim load it with the
    run's configuration (MergerConfig checks the strategy's name) and would pay for scipy's
    optimize and ndimage (about 1 s of start-up, together) without assigning anything."""
    for name in modules:
        importlib.import_module(name)


class Hungarian(Strategy):
    name = "hungarian"

    def __init__(self, config: MergerConfig):
        super().__init__(config)
        _load_at_start("scipy.optimize")

    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        robots = problem.robots()
        if not robots:
            return {}
        by_frontier = {r: {x.frontier: x for x in problem.candidates[r]} for r in robots}
        matched = one_to_one(
            {r: {f: self.cost(problem, r, x) for f, x in by_frontier[r].items()} for r in robots}
        )
        chosen = {r: by_frontier[r][f] for r, f in matched.items()}
        for r in robots:  # more robots than frontiers they can reach: double up, cheapest first
            if r not in chosen:
                chosen[r] = min(problem.candidates[r], key=lambda c, r=r: self.cost(problem, r, c))
        return chosen


class InformationGain(Strategy):
    name = "gain"

    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        """Burgard's sequential greedy with utility = visible unknown share of the sensor disc
        (gridmap.gain) around the target; each choice claims what its target will see."""
        c = self.config
        factor = c.planning_factor  # gain needs no finer cells than planning
        cell_m = problem.res_m * factor
        gains = GainMap(
            coarsen_classes(problem.classes, factor), max(1, round(c.gain_radius_m / cell_m))
        )

        def cell(xy: tuple[float, float]) -> tuple[int, int]:
            r, col = problem.cell_of(xy)
            return r // factor, col // factor

        utility = {
            x.target_xy: gains.gain(cell(x.target_xy))
            for r in problem.robots()
            for x in problem.candidates[r]
        }

        def claim(cand: Candidate) -> None:
            gains.claim(cell(cand.target_xy))
            for xy in utility:  # only views that overlap the claimed one lose gain
                if math.dist(xy, cand.target_xy) < 2 * c.gain_radius_m + cell_m:
                    utility[xy] = gains.gain(cell(xy))

        return self.sequential(problem, lambda x: utility[x.target_xy], claim)


class Rooms(Strategy):
    name = "rooms"

    def __init__(self, config: MergerConfig):
        super().__init__(config)
        _load_at_start("scipy.optimize", "fleetmap.gridmap.rooms")

    def assign(self, problem: AssignmentProblem) -> dict[str, Candidate]:
        """Hungarian on robots x rooms, the cost of a room being the robot's cheapest frontier
        in it; robots left over when rooms run out are matched again, rooms reused."""
        from fleetmap.gridmap.rooms import RoomMap, frontier_rooms  # see _load_at_start

        factor = self.config.planning_factor  # rooms need no finer cells than planning
        rooms = RoomMap(
            coarsen_classes(problem.classes, factor),
            problem.res_m * factor,
            self.config.passage_width_m,
        )
        room_of = frontier_rooms(
            rooms, [(rows // factor, cols // factor) for rows, cols in problem.frontier_rc]
        )
        best: dict[str, dict[int, tuple[float, Candidate]]] = {}
        for r in problem.robots():
            best[r] = {}
            for cand in problem.candidates[r]:
                room, cost = room_of[cand.frontier], self.cost(problem, r, cand)
                if room not in best[r] or cost < best[r][room][0]:
                    best[r][room] = (cost, cand)
        chosen: dict[str, Candidate] = {}
        left = sorted(best)
        while left:
            matched = one_to_one({r: {room: best[r][room][0] for room in best[r]} for r in left})
            if not matched:  # every robot here has a room, so a round always matches one
                break
            chosen.update({r: best[r][room][1] for r, room in matched.items()})
            left = [r for r in left if r not in chosen]
        return chosen


_BUILTIN: dict[str, type[Strategy]] = {
    s.name: s for s in (Nearest, Greedy, Hungarian, InformationGain, Rooms)
}
_registered: dict[str, type[Strategy]] = {}


def register_strategy(cls: type[Strategy]) -> type[Strategy]:
    """Register a Strategy subclass under cls.name in this process (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise TypeError(f"{cls!r} is not a Strategy subclass")
    if not isinstance(getattr(cls, "name", None), str) or not cls.name:
        raise TypeError(f"{cls.__name__} needs a class attribute name (a non-empty string)")
    _registered[cls.name] = cls
    return cls


def available_strategies() -> dict[str, type[Strategy]]:
    """Every strategy by name: built in, registered in code, and from installed entry points."""
    found = dict(_BUILTIN)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in found:
            found[ep.name] = ep  # loaded only when asked for
    found.update(_registered)
    return found


def is_known_strategy(name: str) -> bool:
    """True when name is a strategy available_strategies() would list. Entry points are looked
    up only for a name neither built in nor registered: the lookup reads every installed
    package's metadata (about 20 ms), and every MergerConfig checks its strategy's name (a
    sweep of 240 runs makes hundreds of them before it starts)."""
    if name in _BUILTIN or name in _registered:
        return True
    return any(ep.name == name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP))


def make_strategy(name: str, config: MergerConfig) -> Strategy:
    """The strategy called name, set up with the merger's config."""
    known = available_strategies()
    if name not in known:
        raise ValueError(
            f"unknown assignment strategy {name!r} (known: {', '.join(sorted(known))})"
        )
    cls = known[name]
    if isinstance(cls, metadata.EntryPoint):
        cls = cls.load()
        if not (isinstance(cls, type) and issubclass(cls, Strategy)):
            raise ValueError(
                f"entry point {name!r} of {ENTRY_POINT_GROUP} is not a Strategy subclass: {cls!r}"
            )
    return cls(config)
