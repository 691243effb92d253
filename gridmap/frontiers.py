"""Frontiers: free cells next to open unknown space, grouped into 8-connected clusters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import FREE, UNKNOWN


@njit(cache=True, inline="always")
def _block_unknown(classes, r, c):
    """Is the 3 x 3 block centred on (r, c) inside the array and all UNKNOWN?"""
    h, w = classes.shape
    if r < 1 or r > h - 2 or c < 1 or c > w - 2:
        return False
    for rr in range(r - 1, r + 2):
        for cc in range(c - 1, c + 2):
            if classes[rr, cc] != UNKNOWN:
                return False
    return True


@njit(cache=True, inline="always")
def _open_unknown(classes, r, c):
    """Is UNKNOWN cell (r, c) within a 3 x 3 block of UNKNOWN cells (in the unknown's
    morphological opening by that block)? Cells beyond the array edge are not unknown."""
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            if _block_unknown(classes, r + dr, c + dc):
                return True
    return False


@njit(cache=True)
def _frontier_mask(classes, out):
    h, w = classes.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = 0
            if classes[r, c] != FREE:
                continue
            if r > 0 and classes[r - 1, c] == UNKNOWN and _open_unknown(classes, r - 1, c):
                out[r, c] = 1
            elif r < h - 1 and classes[r + 1, c] == UNKNOWN and _open_unknown(classes, r + 1, c):
                out[r, c] = 1
            elif c > 0 and classes[r, c - 1] == UNKNOWN and _open_unknown(classes, r, c - 1):
                out[r, c] = 1
            elif c < w - 1 and classes[r, c + 1] == UNKNOWN and _open_unknown(classes, r, c + 1):
                out[r, c] = 1


def frontier_mask(classes: np.ndarray) -> np.ndarray:
    """(H, W) bool: FREE cells with a 4-neighbour in open unknown space.

    Open unknown is every UNKNOWN cell within a 3 x 3 block of UNKNOWN cells. Thinner unknown
    is the inside of a wall (a 0.1 m wall is 2 cells) or a crack in a surface, between cells
    seen on both sides: no beam can enter it, so a free cell beside it is no place to explore
    from, and counting it would keep a finished map from ever reading as explored.

    classes : (H, W) uint8 from gridmap.cells.classify. Cells beyond the array edge are not
    counted as unknown, so a frontier never sits on the window border by construction.
    """
    return _frontier_cells(classes).astype(bool)


def _frontier_cells(classes: np.ndarray) -> np.ndarray:
    """frontier_mask as (H, W) uint8, what the labelling kernel takes."""
    classes = np.ascontiguousarray(classes, dtype=np.uint8)
    out = np.empty(classes.shape, dtype=np.uint8)
    _frontier_mask(classes, out)
    return out


@dataclass(frozen=True)
class Frontier:
    """One 8-connected cluster of frontier cells (array coordinates of the map it came from)."""

    rows: np.ndarray
    cols: np.ndarray
    centroid_rc: tuple[float, float]

    @property
    def size(self) -> int:
        return int(self.rows.size)


@njit(cache=True)
def _label_8connected(mask):
    """Labels 1..n of the 8-connected components of mask (H, W uint8), numbered in raster order
    of their first cell (as scipy.ndimage.label numbers them); flat int32 array and n. A flood
    fill touches only the mask's cells, where a labelling pass over the whole map took 4 ms."""
    h, w = mask.shape
    flat = mask.ravel()
    labels = np.zeros(h * w, dtype=np.int32)
    stack = np.empty(h * w, dtype=np.int64)
    n = 0
    for start in range(h * w):
        if flat[start] == 0 or labels[start] != 0:
            continue
        n += 1
        labels[start] = n
        top = 0
        stack[0] = start
        while top >= 0:
            u = stack[top]
            top -= 1
            r = u // w
            c = u % w
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    rr = r + dr
                    cc = c + dc
                    if rr < 0 or rr >= h or cc < 0 or cc >= w:
                        continue
                    v = rr * w + cc
                    if flat[v] != 0 and labels[v] == 0:
                        labels[v] = n
                        top += 1
                        stack[top] = v
    return labels, n


def extract_frontiers(classes: np.ndarray, min_size: int) -> list[Frontier]:
    """8-connected frontier clusters of at least min_size cells, in label order."""
    if min_size < 1:
        raise ValueError(f"min_size must be >= 1, got {min_size}")
    flat, n = _label_8connected(_frontier_cells(classes))
    if n == 0:
        return []
    cells = np.flatnonzero(flat)  # frontier cells only, in flat order
    order = cells[np.argsort(flat[cells], kind="stable")]
    counts = np.bincount(flat[cells], minlength=n + 1)
    starts = np.concatenate([[0], np.cumsum(counts[1:])])
    w = classes.shape[1]
    out = []
    for lab in range(1, n + 1):
        if counts[lab] < min_size:
            continue
        idx = order[starts[lab - 1] : starts[lab]]
        rows, cols = np.divmod(idx, w)
        out.append(Frontier(rows, cols, (float(rows.mean()), float(cols.mean()))))
    return out


def cell_centres_m(frontiers: list[Frontier], i0: int, j0: int, resolution_m: float) -> np.ndarray:
    """(N, 2) centres [m] of every cell of the frontiers of a class map whose cell (0, 0) is
    lattice cell (i0, j0)."""
    if not frontiers:
        return np.zeros((0, 2))
    rows = np.concatenate([f.rows for f in frontiers])
    cols = np.concatenate([f.cols for f in frontiers])
    return np.stack([(i0 + cols + 0.5) * resolution_m, (j0 + rows + 0.5) * resolution_m], axis=1)
