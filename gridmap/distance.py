"""Exact Euclidean distance transform of a cell mask (Felzenszwalb & Huttenlocher 2012, squared
distances in integers), a numba kernel in place of scipy.ndimage.distance_transform_edt where a
node calls it every scan: on a 446 x 446 window of an office map it takes a fraction of scipy's
time, and the distances are the same floats (both are the square root of the exact integer
squared distance)."""

from __future__ import annotations

import numpy as np
from numba import njit


def squared_distance_cells(occupied: np.ndarray) -> np.ndarray:
    """Squared distance [cells^2] from each cell's centre to the nearest True cell's centre,
    int64; -1 everywhere when no cell is True."""
    occupied = np.asarray(occupied)
    if occupied.ndim != 2:
        raise ValueError(f"the distance transform takes a 2-D mask, got shape {occupied.shape}")
    squared = np.empty(occupied.shape, dtype=np.int64)
    _squared_distances(np.ascontiguousarray(occupied, dtype=np.bool_), squared)
    return squared


def distance_cells(occupied: np.ndarray) -> np.ndarray:
    """Distance [cells] from each cell's centre to the nearest True cell's centre, float64;
    inf everywhere when no cell is True (scipy's transform has no answer then)."""
    squared = squared_distance_cells(occupied)
    out = squared.astype(np.float64)
    out[squared < 0] = np.inf
    return np.sqrt(out, out=out)


@njit(cache=True, inline="always")
def lower_envelope(f, apex, bound):
    """The lower envelope of the parabolas (x - q)^2 + f[q] over q with f[q] >= 0 (negative:
    none at q): apex[0..k] their q in order, parabola m lowest for bound[m] <= x <= bound[m + 1]
    (bound[0] = -inf, bound[k + 1] = inf). Returns k, -1 when f has no parabola."""
    k = -1
    for q in range(f.shape[0]):
        if f[q] < 0:
            continue
        if k < 0:
            k = 0
            apex[0] = q
            bound[0] = -np.inf
            bound[1] = np.inf
            continue
        while True:
            p = apex[k]
            s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s <= bound[k]:
                k -= 1  # bound[0] is -inf, so k stays >= 0
            else:
                break
        k += 1
        apex[k] = q
        bound[k] = s
        bound[k + 1] = np.inf
    return k


@njit(cache=True)
def _squared_distances(occupied, out):
    """out[r, c] = squared distance [cells^2] to the nearest True cell, or -1 when there is none.

    Pass 1 finds each cell's nearest True cell in its column; pass 2 takes, along each row, the
    lower envelope of the parabolas (c - q)^2 + column distance of q, exactly in integers."""
    h, w = occupied.shape
    column = np.full((h, w), -1, dtype=np.int64)
    last = np.full(w, -1, dtype=np.int64)  # row of the latest True cell in each column
    for r in range(h):  # row by row, so the arrays are read in memory order
        for c in range(w):
            if occupied[r, c]:
                last[c] = r
            if last[c] >= 0:
                column[r, c] = (r - last[c]) * (r - last[c])
    last[:] = -1
    for r in range(h - 1, -1, -1):
        for c in range(w):
            if occupied[r, c]:
                last[c] = r
            if last[c] >= 0:
                d = (last[c] - r) * (last[c] - r)
                if column[r, c] < 0 or d < column[r, c]:
                    column[r, c] = d
    apex = np.empty(w, dtype=np.int64)  # columns whose parabolas form the lower envelope
    bound = np.empty(w + 1, dtype=np.float64)  # where each envelope parabola takes over
    for r in range(h):
        f = column[r]
        k = lower_envelope(f, apex, bound)
        if k < 0:
            for q in range(w):
                out[r, q] = -1
            continue
        k = 0
        for q in range(w):
            while bound[k + 1] < q:
                k += 1
            p = apex[k]
            out[r, q] = (q - p) * (q - p) + f[p]
