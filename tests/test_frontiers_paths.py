"""Frontier mask and clusters, cost maps and shortest paths against naive twins."""

import numpy as np
import pytest
from scipy.sparse import lil_matrix
from scipy.sparse.csgraph import dijkstra

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN, classify
from fleetmap.gridmap.frontiers import extract_frontiers, frontier_mask
from fleetmap.gridmap.paths import (
    coarse_obstacle_distance_m,
    coarsen_classes,
    costs_to_targets,
    shortest_costs,
    trace_path,
    traversal_costs,
)


def naive_frontier_mask(classes):
    from scipy import ndimage

    unknown = ndimage.binary_opening(classes == UNKNOWN, structure=np.ones((3, 3), bool))
    nb = np.zeros_like(unknown)
    nb[1:, :] |= unknown[:-1, :]
    nb[:-1, :] |= unknown[1:, :]
    nb[:, 1:] |= unknown[:, :-1]
    nb[:, :-1] |= unknown[:, 1:]
    return (classes == FREE) & nb


@pytest.mark.parametrize("seed", range(4))
def test_frontier_mask_matches_naive_twin(seed):
    rng = np.random.default_rng(seed)
    p_unknown = (0.6, 0.7, 0.8, 0.9)[seed]  # from a few open unknown cells to most
    p = [p_unknown, (1 - p_unknown) / 2, (1 - p_unknown) / 2]
    classes = rng.choice([UNKNOWN, FREE, OCCUPIED], p=p, size=(37, 53)).astype(np.uint8)
    mask = frontier_mask(classes)
    assert mask.any()
    np.testing.assert_array_equal(mask, naive_frontier_mask(classes))


def test_unknown_thinner_than_three_cells_is_no_frontier():
    """A wall's never-seen inside, 2 cells thick between free cells on both sides, and a crack
    1 cell wide in a surface: no frontier beside them. 3 cells of unknown are one."""
    U, F, W = UNKNOWN, FREE, OCCUPIED
    for width, frontier_cells in ((1, 0), (2, 0), (3, 2 * 5)):
        classes = np.full((7, 6 + width), F, dtype=np.uint8)
        classes[0, :] = classes[-1, :] = W
        classes[1:-1, 3 : 3 + width] = U  # 5 rows of unknown, width cells across
        assert int(frontier_mask(classes).sum()) == frontier_cells, width


def test_frontier_clusters_on_a_tiny_map():
    U, F, W = UNKNOWN, FREE, OCCUPIED
    classes = np.array(
        [
            [U, U, U, U, U, U],
            [U, U, U, U, U, U],
            [U, U, U, U, U, U],
            [F, F, F, W, F, F],
            [F, F, F, W, F, F],
            [F, F, F, W, W, W],
        ],
        dtype=np.uint8,
    )
    clusters = extract_frontiers(classes, min_size=1)
    assert sorted(c.size for c in clusters) == [2, 3]
    assert [c.size for c in extract_frontiers(classes, min_size=3)] == [3]


@pytest.mark.parametrize("seed", range(4))
def test_frontier_clusters_are_scipys_8_connected_components_in_label_order(seed):
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    classes = rng.choice([UNKNOWN, FREE, OCCUPIED], p=[0.75, 0.15, 0.1], size=(61, 83)).astype(
        np.uint8
    )
    labels, n = ndimage.label(naive_frontier_mask(classes), structure=np.ones((3, 3), bool))
    clusters = extract_frontiers(classes, min_size=1)
    assert n > 200 and len(clusters) == n  # hundreds of clusters, of 1 to 6 cells
    for lab, cluster in enumerate(clusters, start=1):
        rows, cols = np.nonzero(labels == lab)  # row-major order, as the clusters keep it
        np.testing.assert_array_equal(cluster.rows, rows)
        np.testing.assert_array_equal(cluster.cols, cols)
    assert [c.size for c in extract_frontiers(classes, min_size=3)] == [
        c.size for c in clusters if c.size >= 3
    ]


def test_classify_uses_the_design_thresholds():
    values = np.array([[-13, -12, 19, 20, 500, -500]])
    known = np.array([[1, 1, 1, 1, 1, 0]])
    assert classify(values, known).tolist() == [
        [FREE, UNKNOWN, UNKNOWN, OCCUPIED, OCCUPIED, UNKNOWN]
    ]


def naive_coarsen(classes, f):
    h, w = classes.shape
    out = np.zeros((-(-h // f), -(-w // f)), np.uint8)
    for R in range(out.shape[0]):
        for C in range(out.shape[1]):
            block = classes[R * f : (R + 1) * f, C * f : (C + 1) * f]
            out[R, C] = (
                OCCUPIED
                if (block == OCCUPIED).any()
                else (FREE if (block == FREE).any() else UNKNOWN)
            )
    return out


def test_coarsen_matches_naive_twin():
    classes = np.random.default_rng(3).integers(0, 3, (31, 45)).astype(np.uint8)
    for f in (1, 2, 3):
        np.testing.assert_array_equal(coarsen_classes(classes, f), naive_coarsen(classes, f))


def naive_costs(cost, start):
    h, w = cost.shape
    g = lil_matrix((h * w, h * w))
    for r in range(h):
        for c in range(w):
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (
                        (dr or dc)
                        and 0 <= rr < h
                        and 0 <= cc < w
                        and np.isfinite(cost[rr, cc])
                        and (np.isfinite(cost[r, c]) or (r, c) == start)
                    ):
                        cu = cost[r, c] if np.isfinite(cost[r, c]) else 1.0
                        g[r * w + c, rr * w + cc] = np.hypot(dr, dc) * 0.5 * (cu + cost[rr, cc])
    return dijkstra(g.tocsr(), indices=start[0] * w + start[1]).reshape(h, w)


@pytest.mark.parametrize("seed", range(3))
def test_shortest_costs_match_scipy_dijkstra(seed):
    rng = np.random.default_rng(seed)
    cost = rng.uniform(1.0, 4.0, (14, 17))
    cost[rng.random(cost.shape) < 0.2] = np.inf
    start = (7, 8)
    dist, parent = shortest_costs(cost, start)
    np.testing.assert_allclose(dist, naive_costs(cost, start), rtol=1e-12)
    goal = tuple(int(v) for v in np.argwhere(np.isfinite(dist))[-1])
    path = trace_path(parent, goal)
    assert path[0] == start and path[-1] == goal
    astar, _ = shortest_costs(cost, start, goal)  # A* with early exit: same cost at the goal
    assert astar[goal] == pytest.approx(dist[goal], rel=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_costs_to_targets_equal_the_full_dijkstra_bit_for_bit(seed):
    """Dial's buckets settle cells in another order than the heap; each cell's cost is still
    the least of the same float sums, so the bits agree (on a map with wide cost ranges and
    many near-ties: costs drawn from few values)."""
    rng = np.random.default_rng(seed)
    cost = rng.choice([1.0, 1.1, 2.0, 3.3, 10.0, 22.0], size=(60, 80))
    cost[rng.random(cost.shape) < 0.25] = np.inf
    targets = rng.random(cost.shape) < 0.01
    start = (int(rng.integers(60)), int(rng.integers(80)))
    full, _ = shortest_costs(cost, start)
    near = costs_to_targets(cost, start, targets)
    assert np.array_equal(near[targets], full[targets])
    assert np.isfinite(full[targets]).sum() > 5  # some targets reached, some perhaps not
    everything = costs_to_targets(cost, start, np.ones_like(targets))
    assert np.array_equal(everything, full)
    huge = np.where(np.isfinite(cost), cost * 1e6, np.inf)  # too many buckets: the heap
    assert np.array_equal(
        costs_to_targets(huge, start, targets)[targets], shortest_costs(huge, start)[0][targets]
    )


def test_costs_to_targets_refuse_what_buckets_cannot_order():
    cost = np.full((5, 5), 2.0)
    with pytest.raises(ValueError, match="finite cost >= 1"):
        costs_to_targets(np.full((5, 5), 0.5), (2, 2), cost > 0)
    with pytest.raises(ValueError, match="outside"):
        costs_to_targets(cost, (5, 0), cost > 0)
    with pytest.raises(ValueError, match="differ in shape"):
        costs_to_targets(cost, (2, 2), np.ones((4, 5), bool))
    lethal_start = cost.copy()
    lethal_start[2, 2] = np.inf  # a robot inside the inflation zone can still leave
    assert costs_to_targets(lethal_start, (2, 2), cost > 0)[2, 3] == 0.5 * (1.0 + 2.0)


def test_traversal_costs_inflate_obstacles_and_price_unknown():
    classes = np.full((9, 9), FREE, np.uint8)
    classes[4, 4] = OCCUPIED
    classes[0, :] = UNKNOWN
    cost = traversal_costs(
        classes,
        0.1,
        1,
        robot_radius_m=0.16,
        inflation_m=0.35,
        unknown_cost=3.0,
        inflated_cost=8.0,
        near_wall_m=0.0,
    )
    assert np.isinf(cost[4, 4]) and np.isinf(cost[4, 6]) and np.isinf(cost[6, 4])  # <= 0.21 m
    assert cost[4, 7] == 9.0 and cost[2, 6] == 9.0  # 0.3 m and 0.28 m: inflated, passable
    assert cost[4, 8] == 1.0  # 0.4 m: free
    assert cost[0, 0] == 3.0


def naive_coarse_distance(occupied, res_m, f):
    """Every coarse centre against every occupied fine centre."""
    H, W = -(-occupied.shape[0] // f), -(-occupied.shape[1] // f)
    rr, cc = np.nonzero(occupied)
    out = np.full((H, W), np.inf)
    for R in range(H):
        for C in range(W):
            if rr.size:  # centres in metres: fine (r + 0.5) res, coarse (R + 0.5) f res
                out[R, C] = (
                    np.hypot((R + 0.5) * f - (rr + 0.5), (C + 0.5) * f - (cc + 0.5)).min() * res_m
                )
    return out


def test_coarse_obstacle_distance_matches_naive_twin():
    rng = np.random.default_rng(5)
    for density, max_m in ((0.03, 0.4), (0.01, 0.6), (0.3, 0.1), (0.002, 5.0)):
        occupied = rng.random((23, 30)) < density
        for f in (1, 2, 3):
            got = coarse_obstacle_distance_m(occupied, 0.05, f, max_m=max_m)
            want = naive_coarse_distance(occupied, 0.05, f)
            want[want > max_m] = np.inf
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
            assert np.isinf(got).sum() == np.isinf(want).sum()
            assert np.isfinite(got).any()


def slanted_corridor(theta_rad, width_m, res_m=0.05, n=80):
    """Two one-cell walls through the middle of an n x n free map, parallel at theta_rad,
    width_m apart between their centre lines; (classes, the middle's (row, col))."""
    classes = np.full((n, n), FREE, np.uint8)
    rr, cc = np.mgrid[0:n, 0:n]
    x, y = (cc + 0.5) * res_m - n * res_m / 2, (rr + 0.5) * res_m - n * res_m / 2
    across = -x * np.sin(theta_rad) + y * np.cos(theta_rad)
    half_cell = 0.5 * res_m * (abs(np.cos(theta_rad)) + abs(np.sin(theta_rad)))
    for side in (-0.5, 0.5):
        classes[np.abs(across - side * width_m) <= half_cell] = OCCUPIED
    return classes


CORRIDOR_RAD = np.radians(20)


def corridor_passes(cost, factor, n=80, theta_rad=CORRIDOR_RAD):
    """A search from the corridor's middle reaches a point 1.5 m along it."""
    mid = n // 2 // factor
    along = 1.5 / (0.05 * factor)
    end = (int(mid + along * np.sin(theta_rad)), int(mid + along * np.cos(theta_rad)))
    return np.isfinite(costs_to_targets(cost, (mid, mid), np.ones(cost.shape, bool))[end])


def test_a_slanted_door_a_robot_fits_through_stays_open_on_coarse_cells():
    # A corridor 0.65 m between wall centres at 20 degrees, a 0.4 m robot: its centre has
    # 0.1 m to spare. Coarsened to 10 cm, every block touching the walls' staircase is a
    # whole wall cell and the corridor closes; distances from the fine cells keep it open.
    classes = slanted_corridor(CORRIDOR_RAD, 0.65)
    kw = dict(robot_radius_m=0.2, inflation_m=0.3, unknown_cost=2.0)
    assert corridor_passes(traversal_costs(classes, 0.05, 2, **kw), 2)
    assert not corridor_passes(traversal_costs(coarsen_classes(classes, 2), 0.1, 1, **kw), 2)
    # Too narrow for the robot stays closed.
    narrow = slanted_corridor(CORRIDOR_RAD, 0.4)
    assert not corridor_passes(traversal_costs(narrow, 0.05, 2, **kw), 2)


def test_a_robot_in_a_slanted_door_gets_frontier_candidates():
    """The idle-robot cause on a tiny map: a robot standing in a 0.65 m door (walls at 20
    degrees) with unknown space beyond both ends. Planned on coarsened walls the door was
    closed around it, so the merger offered it nothing and the agent could not leave."""
    from fleetmap.merger.assignment import frontier_candidates

    classes = slanted_corridor(CORRIDOR_RAD, 0.65)
    rr, cc = np.mgrid[0:80, 0:80]
    classes[np.hypot(rr - 39.5, cc - 39.5) > 30] = UNKNOWN
    frontiers, cands = frontier_candidates(
        classes,
        0,
        0,
        0.05,
        {"r0": (2.0, 2.0)},
        8,
        2,
        robot_radius_m=0.2,
        inflation_m=0.4,
        unknown_cost=2.0,
        view_radius_m=4.0,
    )
    assert len(frontiers) >= 2 and len(cands["r0"]) >= 2  # both ends of the door
