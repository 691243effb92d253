"""Pairwise consistency of loop edges, the maximum clique, and the pose graph against a dense
Gauss-Newton twin."""

import itertools
import math

import numpy as np
import pytest

from fleetmap.gridmap.consistency import (
    CycleNoise,
    cycle_agrees,
    cycle_misclosure,
    maximum_clique,
)
from fleetmap.gridmap.pose_graph import optimise_pose_graph
from fleetmap.gridmap.transform import compose, invert, wrap_angle


def naive_maximum_clique(adjacent: np.ndarray) -> int:
    """Size of the largest clique by trying every subset, largest first."""
    n = adjacent.shape[0]
    for size in range(n, 0, -1):
        for subset in itertools.combinations(range(n), size):
            if all(adjacent[a, b] for a, b in itertools.combinations(subset, 2)):
                return size
    return 0


@pytest.mark.parametrize("seed", range(6))
def test_maximum_clique_matches_trying_every_subset(seed):
    rng = np.random.default_rng(seed)
    n = 11
    upper = np.triu(rng.random((n, n)) < 0.55, 1)
    adjacent = upper | upper.T
    clique = maximum_clique(adjacent)
    assert all(adjacent[a, b] for a, b in itertools.combinations(clique, 2))
    assert len(clique) == naive_maximum_clique(adjacent)


def test_maximum_clique_rejects_a_bad_matrix():
    with pytest.raises(ValueError, match="square"):
        maximum_clique(np.zeros((2, 3), bool))


def square_walk() -> list:
    """Poses every 0.5 m around a 10 x 10 m square, twice: the second lap revisits the first."""
    lap = []
    for side in range(4):
        for k in range(20):
            x, y = [(0.5 * k, 0.0), (10.0, 0.5 * k), (10.0 - 0.5 * k, 10.0), (0.0, 10.0 - 0.5 * k)][
                side
            ]
            lap.append((x, y, wrap_angle(side * math.pi / 2)))
    return lap + lap


def test_pairwise_consistency_rejects_a_planted_wrong_loop_among_true_ones():
    """Eight true loop edges from the second lap to the first (each within 3 cm / 0.5 deg of
    the truth) and one 2 m off that looks as good on its own: only the true ones agree with
    each other, and the maximum clique is exactly them (the wrong one may agree with far apart
    true ones, whose long chains allow metres of drift)."""
    truth = square_walk()
    rng = np.random.default_rng(3)
    # The chain (matched steps) drifts: each step turns 0.2 deg too far.
    chain = [truth[0]]
    for a, b in zip(truth, truth[1:], strict=False):
        s = compose(invert(a), b)
        chain.append(compose(chain[-1], (s[0], s[1], s[2] + math.radians(0.2))))
    travelled = np.arange(len(truth)) * 0.5
    loops = []
    for node in range(84, 160, 9):  # second lap, node - 80 is the same place on the first
        anchor = node - 80
        z = compose(invert(truth[anchor]), truth[node])
        z = (
            z[0] + rng.normal(0, 0.03),
            z[1] + rng.normal(0, 0.03),
            z[2] + rng.normal(0, math.radians(0.5)),
        )
        loops.append((anchor, node, z))
    wrong = (30, 120, compose(compose(invert(truth[30]), truth[120]), (2.0, 0.0, 0.0)))
    loops.insert(4, wrong)
    noise = CycleNoise()
    n = len(loops)
    adjacent = np.zeros((n, n), bool)
    for p, q in itertools.combinations(range(n), 2):
        (a1, n1, z1), (a2, n2, z2) = loops[p], loops[q]
        miss = cycle_misclosure(
            z1, z2, compose(invert(chain[n1]), chain[n2]), compose(invert(chain[a2]), chain[a1])
        )
        length = abs(travelled[n2] - travelled[n1]) + abs(travelled[a1] - travelled[a2])
        adjacent[p, q] = adjacent[q, p] = cycle_agrees(miss, length, noise)
    true = [k for k in range(n) if k != 4]
    assert all(adjacent[p, q] for p, q in itertools.combinations(true, 2))
    assert maximum_clique(adjacent) == true


def test_a_cycle_of_exact_measurements_closes():
    a, b = (1.0, 2.0, 0.3), (4.0, -1.0, 2.0)
    n1, n2 = (1.5, 2.2, 0.1), (3.0, -0.5, 1.9)
    miss = cycle_misclosure(
        compose(invert(a), n1),
        compose(invert(b), n2),
        compose(invert(n1), n2),
        compose(invert(b), a),
    )
    assert miss[0] < 1e-12 and miss[1] < 1e-12
    assert cycle_agrees(miss, 0.0, CycleNoise())
    assert not cycle_agrees((0.5, 0.0), 1.0, CycleNoise())  # 0.5 m after 1 m of chain
    assert cycle_agrees((0.5, 0.0), 20.0, CycleNoise())  # ... but not after 20 m
    with pytest.raises(ValueError, match="match_m"):
        CycleNoise(match_m=0.0)


def dense_gauss_newton(poses, edges, iterations=30):
    """The naive twin of optimise_pose_graph: every pose but the first as unknowns, a dense
    Jacobian by central differences, normal equations solved by numpy, no robust loss."""
    x = np.array(poses[1:], dtype=np.float64).ravel()
    first = poses[0]

    def residuals(x):
        P = [first] + [tuple(p) for p in x.reshape(-1, 3)]
        out = []
        for i, j, z, w_xy, w_th in edges:
            e = compose(invert(z), compose(invert(P[i]), P[j]))
            out += [w_xy * e[0], w_xy * e[1], w_th * wrap_angle(e[2])]
        return np.array(out)

    for _ in range(iterations):
        r = residuals(x)
        J = np.column_stack(
            [(residuals(x + d) - residuals(x - d)) / 2e-7 for d in np.eye(x.size) * 1e-7]
        )
        x = x - np.linalg.solve(J.T @ J, J.T @ r)
    return [first] + [tuple(p) for p in x.reshape(-1, 3)]


def test_the_pose_graph_matches_a_dense_gauss_newton_twin():
    """Ten poses with noisy odometry edges and two loop edges: the sparse solver's optimum and
    the dense twin's agree to 1e-6 (a Huber scale far beyond every residual: plain least
    squares)."""
    rng = np.random.default_rng(5)
    truth = [
        (2.0 * math.cos(a), 2.0 * math.sin(a), wrap_angle(a + math.pi / 2))
        for a in np.linspace(0, 2 * math.pi, 10, endpoint=False)
    ]
    edges = []
    for i, j in [(k, k + 1) for k in range(9)] + [(0, 9), (2, 7)]:
        z = compose(invert(truth[i]), truth[j])
        z = (z[0] + rng.normal(0, 0.05), z[1] + rng.normal(0, 0.05), z[2] + rng.normal(0, 0.02))
        edges.append((i, j, z, 1 / 0.05, 1 / 0.02))
    start = [truth[0]]
    for _i, _j, z, *_ in edges[:9]:
        start.append(compose(start[-1], z))
    ei = np.array([e[0] for e in edges])
    ej = np.array([e[1] for e in edges])
    z = np.array([e[2] for e in edges])
    got = optimise_pose_graph(
        start,
        ei,
        ej,
        z,
        np.array([e[3] for e in edges]),
        np.array([e[4] for e in edges]),
        huber_sigmas=1e6,
        max_iterations=100,
    )
    twin = dense_gauss_newton(start, edges)
    assert np.abs(np.array(got) - np.array(twin)).max() < 1e-6
    # the loops moved the chain: the twins agree on a solution, not on the start
    assert np.abs(np.array(got) - np.array(start)).max() > 0.05
