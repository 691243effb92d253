"""Frontier targets with path costs on the global map: what every assignment strategy chooses
from (merger.strategies)."""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.frontiers import extract_frontiers
from fleetmap.gridmap.gain import nearest_view_cell
from fleetmap.gridmap.paths import costs_to_targets, traversal_costs


def _path_threads() -> int:
    """How many robots' path-cost searches run side by side (the kernel releases the GIL):
    while the merger assigns, every other node of the run waits for it (lock step), so other
    cores would idle. Each robot's search is its own, so the costs are the same whatever the
    count; FLEETMAP_PATH_THREADS=1 runs them one at a time (README: Benchmarks)."""
    text = os.environ.get("FLEETMAP_PATH_THREADS")
    if text is None:
        return min(4, os.cpu_count() or 1)
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"FLEETMAP_PATH_THREADS must be a whole number >= 1, got {text!r}")
    return int(text)


PATH_THREADS = _path_threads()
_path_pool = ThreadPoolExecutor(max_workers=PATH_THREADS, thread_name_prefix="paths")


@dataclass(frozen=True)
class Candidate:
    """Robot r's best way to reach frontier f: target point (global frame) and path cost [m].
    seen_xy: for a frontier no path reaches, the frontier's centroid, which the target looks at
    (None when the target is on the frontier itself)."""

    frontier: int
    target_xy: tuple[float, float]
    cost_m: float
    seen_xy: tuple[float, float] | None = None


@dataclass(frozen=True)
class AssignmentProblem:
    """One assignment round on one map (a cluster's fused map).

    candidates : per robot, the frontiers it can reach (path costs on the global map); a robot
        with none is absent or has an empty list.
    frontier_xy : centroid of each frontier (global frame) [m]; frontier_cells its size;
        frontier_rc its cells (rows, cols arrays in classes).
    current : each robot's current target (global frame), None when it has none.
    classes : (H, W) uint8 class map; array cell (0, 0) is lattice (i0, j0); res_m its cell.
    """

    candidates: dict[str, list[Candidate]]
    frontier_xy: list[tuple[float, float]]
    frontier_cells: list[int]
    current: dict[str, tuple[float, float] | None]
    classes: np.ndarray
    i0: int
    j0: int
    res_m: float
    frontier_rc: list[tuple[np.ndarray, np.ndarray]]

    def cell_of(self, xy: tuple[float, float]) -> tuple[int, int]:
        """The (row, col) of classes holding point xy (global frame) [m]."""
        return (math.floor(xy[1] / self.res_m - self.j0), math.floor(xy[0] / self.res_m - self.i0))

    def robots(self) -> list[str]:
        """Robots with at least one candidate, sorted (the tie-break order of every strategy)."""
        return sorted(r for r, c in self.candidates.items() if c)

    def keeps_target(self, robot: str, cand: Candidate, within_m: float = 1.0) -> bool:
        """True when cand is (within within_m of) the robot's current target."""
        cur = self.current.get(robot)
        return cur is not None and math.dist(cur, cand.target_xy) < within_m


def frontier_candidates(
    classes: np.ndarray,
    i0: int,
    j0: int,
    res_m: float,
    robots_xy: dict[str, tuple[float, float]],
    min_cells: int,
    factor: int,
    robot_radius_m: float,
    inflation_m: float,
    unknown_cost: float,
    view_radius_m: float,
) -> tuple[list, dict[str, list[Candidate]]]:
    """Frontier clusters of the global class map and, per robot, the reachable ones.

    classes : (H, W) uint8 global classes; array cell (0, 0) is lattice (i0, j0).
    robots_xy : robot positions in the global frame [m].
    view_radius_m : a frontier no path of the robot's reaches (furniture leaves pockets behind
        gaps narrower than a robot) is offered at the cheapest reachable place that sees it over
        free cells within this distance; 0: never.
    Returns (frontiers, {robot: [Candidate, ...]}).
    """
    frontiers = extract_frontiers(classes, min_cells)
    cell_m = res_m * factor
    cost = traversal_costs(classes, res_m, factor, robot_radius_m, inflation_m, unknown_cost)
    h, w = cost.shape
    targets = np.zeros((h, w), dtype=bool)  # a search stops once every frontier cell is final
    for f in frontiers:
        targets[f.rows // factor, f.cols // factor] = True
    starts = {}
    for robot, (x, y) in robots_xy.items():
        r = int(math.floor((y / res_m - j0) / factor))
        c = int(math.floor((x / res_m - i0) / factor))
        if 0 <= r < h and 0 <= c < w:
            starts[robot] = (r, c)
    searches = {
        robot: _path_pool.submit(costs_to_targets, cost, rc, targets)
        for robot, rc in starts.items()
    }
    out: dict[str, list[Candidate]] = {}
    for robot in robots_xy:
        if robot not in searches:
            out[robot] = []
            continue
        dist = searches[robot].result()
        cands = []
        for f_id, f in enumerate(frontiers):
            rr, cc = f.rows // factor, f.cols // factor
            d = dist[rr, cc]
            k = int(np.argmin(d))
            seen = None
            if np.isfinite(d[k]):
                target = (int(rr[k]), int(cc[k]))
            else:
                target = nearest_view_cell(
                    classes, dist, factor, f.rows, f.cols, view_radius_m, res_m
                )
                if target is None:
                    continue
                seen = (
                    float((i0 + f.centroid_rc[1] + 0.5) * res_m),
                    float((j0 + f.centroid_rc[0] + 0.5) * res_m),
                )
            tx = (i0 + (target[1] + 0.5) * factor) * res_m
            ty = (j0 + (target[0] + 0.5) * factor) * res_m
            cost_m = float(dist[target] * cell_m)
            cands.append(Candidate(f_id, (float(tx), float(ty)), cost_m, seen))
        out[robot] = cands
    return frontiers, out
