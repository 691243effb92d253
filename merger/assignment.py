"""Frontier targets with path costs on the global map, and coordinated assignment
(Burgard et al. 2005: utility minus cost, utility discounted around assigned targets)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gridmap.frontiers import extract_frontiers
from gridmap.paths import coarsen_classes, shortest_costs, traversal_costs


@dataclass(frozen=True)
class Candidate:
    """Robot r's best way to reach frontier f: target point (global frame) and path cost [m]."""

    frontier: int
    target_xy: tuple[float, float]
    cost_m: float


def frontier_candidates(classes: np.ndarray, i0: int, j0: int, res_m: float,
                        robots_xy: dict[str, tuple[float, float]], min_cells: int, factor: int,
                        robot_radius_m: float, inflation_m: float, unknown_cost: float
                        ) -> tuple[list, dict[str, list[Candidate]]]:
    """Frontier clusters of the global class map and, per robot, the reachable ones.

    classes : (H, W) uint8 global classes; array cell (0, 0) is lattice (i0, j0).
    robots_xy : robot positions in the global frame [m].
    Returns (frontiers, {robot: [Candidate, ...]}).
    """
    frontiers = extract_frontiers(classes, min_cells)
    coarse = coarsen_classes(classes, factor)
    cell_m = res_m * factor
    cost = traversal_costs(coarse, cell_m, robot_radius_m, inflation_m, unknown_cost)
    h, w = coarse.shape
    out: dict[str, list[Candidate]] = {}
    for robot, (x, y) in robots_xy.items():
        r = int(math.floor((y / res_m - j0) / factor))
        c = int(math.floor((x / res_m - i0) / factor))
        if not (0 <= r < h and 0 <= c < w):
            out[robot] = []
            continue
        dist, _ = shortest_costs(cost, (r, c))
        cands = []
        for f_id, f in enumerate(frontiers):
            rr, cc = f.rows // factor, f.cols // factor
            d = dist[rr, cc]
            k = int(np.argmin(d))
            if not np.isfinite(d[k]):
                continue
            tx = (i0 + (cc[k] + 0.5) * factor) * res_m
            ty = (j0 + (rr[k] + 0.5) * factor) * res_m
            cands.append(Candidate(f_id, (float(tx), float(ty)), float(d[k] * cell_m)))
        out[robot] = cands
    return frontiers, out


def assign_greedy(candidates: dict[str, list[Candidate]], frontier_xy: list[tuple[float, float]],
                  current: dict[str, tuple[float, float] | None], utility_weight_m: float,
                  discount_radius_m: float, hysteresis_m: float) -> dict[str, Candidate]:
    """Burgard's coordinated assignment.

    Repeatedly give the (robot, frontier) pair of highest utility x weight - cost to its robot,
    then discount the utility of frontiers within discount_radius_m of the chosen target.
    A robot's current target (if still a candidate within 1 m) earns hysteresis_m.
    Robots are taken in sorted order on ties, so the result is deterministic.
    """
    utility = [1.0] * len(frontier_xy)
    left = sorted(r for r, c in candidates.items() if c)
    chosen: dict[str, Candidate] = {}
    while left:
        best = None
        for robot in left:
            cur = current.get(robot)
            for cand in candidates[robot]:
                score = utility[cand.frontier] * utility_weight_m - cand.cost_m
                if cur is not None and math.dist(cur, cand.target_xy) < 1.0:
                    score += hysteresis_m
                if best is None or score > best[0]:
                    best = (score, robot, cand)
        if best is None:
            break
        _, robot, cand = best
        chosen[robot] = cand
        left.remove(robot)
        for f, xy in enumerate(frontier_xy):
            d = math.dist(xy, cand.target_xy)
            if d < discount_radius_m:
                utility[f] *= d / discount_radius_m
    return chosen
