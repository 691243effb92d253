"""Compile (or load from cache) the numba kernels of a run on tiny inputs, so no tick stalls:
the orchestrator calls it once to fill the cache, and every node before it reports ready
(loading them costs a node about a second of CPU, which would otherwise fall in its first
ticks, with every other node waiting; map alignment's kernels load at its first attempt)."""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.delta import CellPatch, apply_patch, extract_dirty, layer_grid
from fleetmap.gridmap.frontiers import extract_frontiers, frontier_mask
from fleetmap.gridmap.gain import GainMap, nearest_view_cell, view_coverage
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.matching import (
    BLOCK_REACH,
    NO_VIEWS,
    SUBBLOCK_REACH,
    NormalCache,
    correlative_search,
    gauss_newton,
    line_information,
    point_to_line,
    pose_prior,
    volume_bounds,
    volume_search,
)
from fleetmap.gridmap.paths import (
    coarsen_classes,
    costs_to_targets,
    obstacle_distance_m,
    shortest_costs,
    traversal_costs,
)
from fleetmap.gridmap.raycast import ScanIntegrator, disc_touches_occupied, first_occupied_m
from fleetmap.gridmap.scan_runs import small_foreground_returns
from fleetmap.gridmap.warp import warp_box


def warm_kernels() -> None:
    spec = GridSpec(0.05)
    grid = robot_grid(spec)
    angles = np.linspace(-np.pi, np.pi, 8, endpoint=False)
    ScanIntegrator().integrate(grid, 0.0, 0.0, 0.0, np.full(8, 0.5), angles, 1.0)
    first_occupied_m(np.zeros((4, 4), bool), 0, 0, 0.05, 0.1, 0.1, angles, 1.0)
    disc_touches_occupied(np.zeros((4, 4), bool), 0, 0, 0.05, 0.1, 0.1, 0.05)
    small_foreground_returns(np.full(8, 0.5), angles, 1.0, 0.5, 0.15)
    patch = extract_dirty(grid, 1000)
    layer = layer_grid(spec)
    if patch is not None:
        apply_patch(
            layer,
            CellPatch(
                patch.i_min,
                patch.j_min,
                patch.width,
                patch.height,
                patch.index,
                patch.value,
                patch.known,
            ),
            0,
        )
    lo = np.zeros((4, 4), np.int16)
    kn = np.zeros((4, 4), np.uint8)
    warp_box(layer, (0.1, 0.0, 0.5), lo, kn, 0, 0, (0, 4), (0, 4))
    classes = classify(grid["value"], grid["known"])
    frontier_mask(classes)
    extract_frontiers(classes, 1)
    coarsen_classes(classes, 2)
    obstacle_distance_m(classes == OCCUPIED, 0.05)
    cost = traversal_costs(classes, 0.05, 1, 0.2, 0.3, 2.0)
    shortest_costs(cost, (32, 32), (33, 33))
    costs_to_targets(cost, (32, 32), classes == FREE)
    field = np.zeros((8, 8))
    pts = np.array([1.0, 2.0])
    correlative_search(field, pts, pts, 4.0, 4.0, 0.0, 1, 1, 0.01, 1.0)
    gauss_newton(field, pts, pts, 4.0, 4.0, 0.0, 1)
    occupied = np.zeros((8, 8), bool)
    sums = np.zeros((8, 8), np.float32)
    # Windows of the scan matcher's reference map: views, so numba's non-contiguous versions.
    window = np.s_[1:7, 1:7]
    hits = np.zeros((8, 8), np.int32)
    point_to_line(
        occupied[window].copy(),
        sums[window],
        sums[window],
        hits[window],
        sums[window],
        sums[window],
        pts,
        pts,
        4.0,
        4.0,
        0.0,
        1,
        2.0,
        1.0,
        pose_prior(4.0, 4.0, 0.0, 1.0, 0.0),
        NormalCache().take((6, 6)),
    )
    # ... and a loop closer's submaps (PointsField.refine and .information): whole arrays.
    point_to_line(
        occupied,
        sums,
        sums,
        hits,
        NO_VIEWS,
        NO_VIEWS,
        pts,
        pts,
        4.0,
        4.0,
        0.0,
        1,
        2.0,
        1.0,
        pose_prior(4.0, 4.0, 0.0, 1.0, 0.0),
        NormalCache().take((8, 8)),
    )
    line_information(occupied, sums, sums, hits, NO_VIEWS, NO_VIEWS, pts, pts, 4.0, 4.0, 0.0, 2.0)
    # Maxima of window_maxima's shape and type, not from it: it imports scipy.ndimage, which
    # costs a node that never matches wide windows 0.5 s of start-up.
    rotated, bounds = volume_bounds(
        np.zeros((8 + BLOCK_REACH, 8 + BLOCK_REACH)), pts, pts, 4.0, 4.0, 0.0, 1, 1, 0.01
    )
    volume_search(
        field,
        np.zeros((8 + SUBBLOCK_REACH, 8 + SUBBLOCK_REACH)),
        rotated,
        bounds,
        4.0,
        4.0,
        1,
        1,
        1.0,
        np.ones((3, 3, 3), bool),
    )
    view_coverage(classes, (32, 32), np.array([33]), np.array([33]), 4.0)
    nearest_view_cell(classes, np.ones((32, 32)), 2, np.array([33]), np.array([33]), 1.0, 0.05)
    GainMap(classes, 2).gain((32, 32))
