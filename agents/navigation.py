"""Planning on the robot's local grid (Dijkstra on an inflated cost map, unknown traversable at a
cost) and following the path (pure pursuit with turning in place)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.cells import LOGODDS_MODEL, CellModel
from fleetmap.gridmap.grid import Grid
from fleetmap.gridmap.paths import shortest_costs, trace_path, traversal_costs
from fleetmap.gridmap.transform import Pose2, wrap_angle

TURN_IN_PLACE_RAD = 0.6  # heading error [rad] above which pure pursuit turns in place


@dataclass
class GoalApproach:
    """How near a goal a robot has come: the shortest path planned to it so far, and the tick
    it was last shortened by progress_m. A robot that drives but comes no nearer (back and forth
    between two routes of its own map) shows as no shorter plan for a long time."""

    best_m: float = math.inf
    best_tick: int = -1
    progress_m: float = 0.5

    def planned(self, tick: int, length_m: float) -> None:
        if length_m < self.best_m - self.progress_m:
            self.best_m, self.best_tick = length_m, tick

    def stalled(self, tick: int, after_ticks: int) -> bool:
        """A plan was made, but none progress_m shorter than the best in after_ticks ticks."""
        return self.best_tick >= 0 and tick - self.best_tick >= after_ticks


def path_length_m(pose: Pose2, path: list[tuple[float, float]]) -> float:
    """Length of the polyline from the pose through the waypoints [m]."""
    points = [(pose[0], pose[1]), *path]
    return sum(math.dist(a, b) for a, b in zip(points[:-1], points[1:], strict=True))


def plan_path(
    grid: Grid,
    pose: Pose2,
    goal_xy: tuple[float, float],
    factor: int,
    robot_radius_m: float,
    inflation_m: float,
    unknown_cost: float,
    goal_slack_m: float = 0.6,
    model: CellModel = LOGODDS_MODEL,
) -> list[tuple[float, float]] | None:
    """Waypoints (x, y) [m] in the grid frame from pose to the reachable cell nearest goal_xy
    (within goal_slack_m), or None when no such cell is reachable."""
    res = grid.spec.resolution_m
    grid.ensure_disc(goal_xy[0], goal_xy[1], 1.0)
    grid.ensure_disc(pose[0], pose[1], 1.0)
    cell = res * factor
    cost = traversal_costs(
        model.classify_grid(grid), res, factor, robot_radius_m, inflation_m, unknown_cost
    )

    def rc(x: float, y: float) -> tuple[int, int]:
        return (
            int(math.floor((y / res - grid.j0) / factor)),
            int(math.floor((x / res - grid.i0) / factor)),
        )

    start = rc(pose[0], pose[1])
    target = _nearest_free(cost, rc(*goal_xy), max(1, int(round(goal_slack_m / cell))))
    if target is None:
        return None
    if target == start:
        return [goal_xy]
    dist, parent = shortest_costs(cost, start, target)  # A*, stops at the target
    if not np.isfinite(dist[target]):
        return None
    cells = trace_path(parent, target)
    if not cells:
        return None
    return [
        ((grid.i0 + (c + 0.5) * factor) * res, (grid.j0 + (r + 0.5) * factor) * res)
        for r, c in cells[1:]
    ]


def _nearest_free(cost: np.ndarray, goal: tuple[int, int], slack: int) -> tuple[int, int] | None:
    """The traversable cell nearest goal within slack cells (the goal itself if it is)."""
    h, w = cost.shape
    r0, r1 = max(goal[0] - slack, 0), min(goal[0] + slack + 1, h)
    c0, c1 = max(goal[1] - slack, 0), min(goal[1] + slack + 1, w)
    if r0 >= r1 or c0 >= c1:
        return None
    rr, cc = np.mgrid[r0:r1, c0:c1]
    off = np.hypot(rr - goal[0], cc - goal[1])
    off[~np.isfinite(cost[r0:r1, c0:c1]) | (off > slack)] = np.inf
    k = int(np.argmin(off))
    if not np.isfinite(off.flat[k]):
        return None
    return r0 + k // (c1 - c0), c0 + k % (c1 - c0)


def pure_pursuit(
    pose: Pose2,
    path: list[tuple[float, float]],
    lookahead_m: float,
    v_max_mps: float,
    w_max_radps: float,
    turn_in_place_rad: float = TURN_IN_PLACE_RAD,
) -> tuple[float, float, int]:
    """Velocity (v, w) toward the path point lookahead_m ahead; returns the index of the
    nearest waypoint so the caller can drop passed ones."""
    x, y, yaw = pose
    d = [math.hypot(px - x, py - y) for px, py in path]
    nearest = int(np.argmin(d))
    target = path[-1]
    for px, py in path[nearest:]:
        if math.hypot(px - x, py - y) >= lookahead_m:
            target = (px, py)
            break
    heading = math.atan2(target[1] - y, target[0] - x)
    err = wrap_angle(heading - yaw)
    w = max(-w_max_radps, min(w_max_radps, 2.5 * err))
    if abs(err) > turn_in_place_rad:
        return 0.0, w, nearest  # turn in place first
    v = (
        v_max_mps
        * math.cos(err)
        * min(1.0, math.hypot(path[-1][0] - x, path[-1][1] - y) / 0.5 + 0.3)
    )
    return max(0.0, min(v_max_mps, v)), w, nearest
