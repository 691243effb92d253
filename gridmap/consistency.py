"""Pairwise consistency maximisation (Mangelson et al., ICRA 2018): of a set of measured
relative poses that should close cycles with trusted chains, keep the largest subset whose
members agree with each other pair by pair, so one wrong match cannot pull a graph out of shape
however well it scored on its own.

Two loop edges a1 -> n1 (measured z1) and a2 -> n2 (z2) agree when the cycle
z1, chain(n1 -> n2), inv(z2), chain(a2 -> a1) comes back to where it started within what the
chains' drift and the matches' noise allow. The largest set of pairwise agreeing edges is the
maximum clique of the agreement graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle


@dataclass(frozen=True)
class CycleNoise:
    """How far a cycle of two matches and two chains may miss closing and still agree.

    A match is off by up to match_m / match_rad (one sigma); a chain of path length L [m]
    drifts by drift_m_per_m x L and drift_rad_per_m x L (one sigma). Heading drift along a
    chain also moves its end: that is in drift_m_per_m. A cycle agrees when its misclosure is
    within gate_sigmas sigmas in translation and in rotation."""

    match_m: float = 0.05
    match_rad: float = math.radians(1.0)
    drift_m_per_m: float = 0.03
    drift_rad_per_m: float = math.radians(0.3)
    gate_sigmas: float = 3.0

    def __post_init__(self) -> None:
        for name in ("match_m", "match_rad", "drift_m_per_m", "drift_rad_per_m", "gate_sigmas"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"cycle noise {name} must be positive, got {getattr(self, name)!r}"
                )


def cycle_misclosure(
    z1: Pose2, z2: Pose2, chain_n1_n2: Pose2, chain_a2_a1: Pose2
) -> tuple[float, float]:
    """(translation [m], |rotation| [rad]) by which z1, chain(n1 -> n2), inv(z2),
    chain(a2 -> a1) misses the identity."""
    e = compose(compose(compose(z1, chain_n1_n2), invert(z2)), chain_a2_a1)
    return math.hypot(e[0], e[1]), abs(wrap_angle(e[2]))


def cycle_agrees(misclosure: tuple[float, float], chain_length_m: float, noise: CycleNoise) -> bool:
    """Whether a cycle's misclosure is within noise.gate_sigmas of what two matches and
    chains of chain_length_m [m] in all allow."""
    t, r = misclosure
    sigma_t = math.hypot(math.sqrt(2.0) * noise.match_m, noise.drift_m_per_m * chain_length_m)
    sigma_r = math.hypot(math.sqrt(2.0) * noise.match_rad, noise.drift_rad_per_m * chain_length_m)
    return t <= noise.gate_sigmas * sigma_t and r <= noise.gate_sigmas * sigma_r


def maximum_clique(adjacent: np.ndarray, max_expansions: int = 20_000) -> list[int]:
    """The largest set of vertices all adjacent to each other (ascending indices).

    adjacent : (n, n) symmetric bool matrix (the diagonal is ignored).
    Branch and bound with a greedy-colouring bound (Tomita and Seki 2003, MCQ) on neighbour
    sets held as bit masks. Exact unless the search needs more than max_expansions
    expansions, when the largest clique found so far is returned (still a clique, maybe not the
    largest)."""
    a = np.asarray(adjacent, dtype=bool)
    n = a.shape[0]
    if a.ndim != 2 or a.shape != (n, n):
        raise ValueError(f"adjacency must be square, got {a.shape}")
    a = a & a.T
    np.fill_diagonal(a, False)
    neighbours = [sum(1 << int(u) for u in np.flatnonzero(a[v])) for v in range(n)]
    best: list[int] = []
    expansions = 0

    def colour_order(candidates: list[int]) -> tuple[list[int], list[int]]:
        """Candidates in order of greedy colour class, with each one's colour number (an
        upper bound on the clique size among it and those before it)."""
        classes: list[list[int]] = []
        masks: list[int] = []
        for v in candidates:
            for k, mask in enumerate(masks):
                if not neighbours[v] & mask:
                    classes[k].append(v)
                    masks[k] |= 1 << v
                    break
            else:
                classes.append([v])
                masks.append(1 << v)
        order, bound = [], []
        for k, cls in enumerate(classes, start=1):
            order += cls
            bound += [k] * len(cls)
        return order, bound

    def expand(clique: list[int], candidates: list[int]) -> None:
        nonlocal best, expansions
        order, bound = colour_order(candidates)
        for idx in range(len(order) - 1, -1, -1):
            if len(clique) + bound[idx] <= len(best) or expansions >= max_expansions:
                return
            expansions += 1
            v = order[idx]
            grown = clique + [v]
            rest = [u for u in order[:idx] if neighbours[v] >> u & 1]
            if rest:
                expand(grown, rest)
            elif len(grown) > len(best):
                best = grown

    # Vertices by degree, highest first: big cliques are found early and prune the rest.
    expand([], sorted(range(n), key=lambda v: -bin(neighbours[v]).count("1")))
    return sorted(best)
