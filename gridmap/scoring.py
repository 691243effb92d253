"""Scoring a map against a world's truth raster (docs/concepts.md: Scoring)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.transform import Pose2, invert

REACH_MARGIN_M = 0.5  # free cells within this distance of where the robot centre can go
WALL_TOLERANCE_CELLS = 2  # map and truth obstacles match within this distance [cells]


@dataclass(frozen=True)
class TruthRaster:
    """The world at a resolution: occupied (H, W) bool, row 0 at the lowest y.

    Array cell (0, 0) is world lattice cell (i0, j0), covering [i0*res, (i0+1)*res) x ...
    """

    occupied: np.ndarray
    resolution_m: float
    i0: int
    j0: int

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Array (row, col) holding world point (x, y)."""
        return (
            math.floor(y_m / self.resolution_m) - self.j0,
            math.floor(x_m / self.resolution_m) - self.i0,
        )

    def clearance_m(self) -> np.ndarray:
        """Distance from each cell centre to the nearest obstacle cell's edge [m] (0 inside)."""
        d = ndimage.distance_transform_edt(~self.occupied) * self.resolution_m
        return np.maximum(d - 0.5 * self.resolution_m, 0.0)


def drivable_regions(truth: TruthRaster, robot_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The connected regions the robot centre can drive (free space eroded by the radius):
    (H, W) labels, 0 where the centre cannot be, and each label's size in cells (index 0 is 0)."""
    ok = truth.clearance_m() >= robot_radius_m
    labels, _ = ndimage.label(ok, structure=np.ones((3, 3), dtype=bool))
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels, sizes


def centre_region(
    truth: TruthRaster, starts_xy: list[tuple[float, float]], robot_radius_m: float
) -> np.ndarray:
    """Cells the robot centre can reach: free space eroded by the radius, connected to a start."""
    labels, _ = drivable_regions(truth, robot_radius_m)
    keep = set()
    h, w = labels.shape
    for x, y in starts_xy:
        r, c = truth.cell_of(x, y)
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"start ({x}, {y}) lies outside the truth raster")
        if labels[r, c] == 0:
            raise ValueError(
                f"start ({x:.2f}, {y:.2f}) is within {robot_radius_m} m of an obstacle"
            )
        keep.add(labels[r, c])
    return np.isin(labels, sorted(keep))


def reachable_area(
    truth: TruthRaster, starts_xy: list[tuple[float, float]], robot_radius_m: float
) -> np.ndarray:
    """Free cells within REACH_MARGIN_M, through free space, of the robot-centre region."""
    centre = centre_region(truth, starts_xy, robot_radius_m)
    steps = int(round(REACH_MARGIN_M / truth.resolution_m))
    free = ~truth.occupied
    # Geodesic growth: alternate 4- and 8-neighbour steps to approximate Euclidean distance.
    cross = ndimage.generate_binary_structure(2, 1)
    square = np.ones((3, 3), dtype=bool)
    grown = centre.copy()
    for k in range(steps):
        grown = ndimage.binary_dilation(grown, structure=cross if k % 2 else square, mask=free)
    return grown


def truth_cells_in_map(
    truth: TruthRaster, T_world_map: Pose2, res_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame lattice cell (i, j) holding each truth cell centre; two (H, W) int64 arrays."""
    h, w = truth.occupied.shape
    return world_cells_in_map(h, w, truth.resolution_m, truth.i0, truth.j0, T_world_map, res_m)


def world_cells_in_map(
    h: int, w: int, world_res_m: float, i0: int, j0: int, T_world_map: Pose2, res_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame lattice cell (i, j) holding the centre of each cell of an (h, w) world-frame
    window at world_res_m whose first cell is world lattice cell (i0, j0)."""
    tr = world_res_m
    X, Y = np.meshgrid((np.arange(w) + i0 + 0.5) * tr, (np.arange(h) + j0 + 0.5) * tr)
    tx, ty, t = invert(T_world_map)
    c, s = math.cos(t), math.sin(t)
    return (
        np.floor((c * X - s * Y + tx) / res_m).astype(np.int64),
        np.floor((s * X + c * Y + ty) / res_m).astype(np.int64),
    )


def resample_to_truth(
    classes: np.ndarray, res_m: float, i0: int, j0: int, T_world_map: Pose2, truth: TruthRaster
) -> np.ndarray:
    """The map's classes at every truth cell centre (nearest cell), UNKNOWN outside the map."""
    h, w = truth.occupied.shape
    gi, gj = truth_cells_in_map(truth, T_world_map, res_m)
    col, row = gi - i0, gj - j0
    mh, mw = classes.shape
    inside = (row >= 0) & (row < mh) & (col >= 0) & (col < mw)
    out = np.full((h, w), UNKNOWN, dtype=np.uint8)
    out[inside] = classes[row[inside], col[inside]]
    return out


class Scorer:
    """Scores class maps against one truth raster. Everything about the truth is computed once,
    so scoring a map every sim second costs a few passes over the raster and no distance
    transform (the monitor scores every sim second, and the sim waits for its verdict)."""

    def __init__(self, truth: TruthRaster, reachable: np.ndarray):
        if reachable.shape != truth.occupied.shape:
            raise ValueError(
                f"reachable {reachable.shape} differs from truth {truth.occupied.shape}"
            )
        occ = truth.occupied
        self.truth = truth
        self.reachable = reachable
        self.near_obstacle = ndimage.distance_transform_edt(~occ) <= WALL_TOLERANCE_CELLS
        self.deep_in_obstacle = ndimage.distance_transform_edt(occ) > 1
        self.walls = occ & (ndimage.distance_transform_edt(~reachable) <= 2)  # faces reached
        self.n_reachable = int(reachable.sum())
        self.n_walls = int(self.walls.sum())
        # A wall is recalled when a map obstacle lies within WALL_TOLERANCE_CELLS (Euclidean):
        # the flat indices, in the raster padded by the tolerance, of each wall's disc.
        t = WALL_TOLERANCE_CELLS
        dr, dc = np.mgrid[-t : t + 1, -t : t + 1]
        disc = dr**2 + dc**2 <= t * t
        self._padded_shape = (occ.shape[0] + 2 * t, occ.shape[1] + 2 * t)
        wr, wc = np.nonzero(self.walls)
        self._wall_discs = (
            (wr[:, None] + t + dr[disc]) * self._padded_shape[1] + wc[:, None] + t + dc[disc]
        )

    def score_on_truth(self, on_truth: np.ndarray) -> dict:
        """Coverage, occupied precision, wall recall and false free of a class map sampled at
        the truth cells (resample_to_truth)."""
        if on_truth.shape != self.truth.occupied.shape:
            raise ValueError(
                f"map on truth {on_truth.shape} differs from truth {self.truth.occupied.shape}"
            )
        map_free = on_truth == FREE
        map_occ = on_truth == OCCUPIED
        n_occ, n_free = int(map_occ.sum()), int(map_free.sum())
        t = WALL_TOLERANCE_CELLS
        padded = np.zeros(self._padded_shape, dtype=bool)
        padded[t : t + map_occ.shape[0], t : t + map_occ.shape[1]] = map_occ
        walls_seen = int(padded.ravel()[self._wall_discs].any(axis=1).sum())
        n_reach, n_walls = self.n_reachable, self.n_walls
        return {
            "coverage": float((self.reachable & map_free).sum() / n_reach) if n_reach else 0.0,
            "occ_precision": float((map_occ & self.near_obstacle).sum() / n_occ) if n_occ else 0.0,
            "wall_recall": float(walls_seen / n_walls) if n_walls else 0.0,
            "false_free": float((map_free & self.deep_in_obstacle).sum() / n_free)
            if n_free
            else 0.0,
        }


def score_classes(on_truth: np.ndarray, truth: TruthRaster, reachable: np.ndarray) -> dict:
    """Coverage, occupied precision, wall recall and false free of a class map on the truth grid.

    on_truth : (H, W) uint8 classes sampled at the truth cells (resample_to_truth).
    """
    return Scorer(truth, reachable).score_on_truth(on_truth)


def score_map(
    classes: np.ndarray,
    res_m: float,
    i0: int,
    j0: int,
    T_world_map: Pose2,
    truth: TruthRaster,
    reachable: np.ndarray,
) -> dict:
    """Score a class map (its own lattice window and resolution) placed in the world."""
    return score_classes(
        resample_to_truth(classes, res_m, i0, j0, T_world_map, truth), truth, reachable
    )
