"""Warping a layer into another frame by a rigid transform (nearest cell centre)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.grid import Grid
from fleetmap.gridmap.transform import Pose2, invert


@njit(cache=True, inline="always")
def source_cell(r, c, dst_i0, dst_j0, cos_t, sin_t, tx, ty, res, inv):
    """Lattice (i, j) of the source cell under destination array cell (r, c)'s centre, with
    (cos_t, sin_t, tx, ty) the transform T_src_dst and inv = 1 / res: nearest cell centre."""
    x = (dst_i0 + c + 0.5) * res
    y = (dst_j0 + r + 0.5) * res
    return (
        int(math.floor((cos_t * x - sin_t * y + tx) * inv)),
        int(math.floor((sin_t * x + cos_t * y + ty) * inv)),
    )


@njit(cache=True)
def _warp_box(
    src_lo,
    src_known,
    src_i0,
    src_j0,
    dst_lo,
    dst_known,
    dst_i0,
    dst_j0,
    r0,
    r1,
    c0,
    c1,
    cos_t,
    sin_t,
    tx,
    ty,
    res,
):
    """dst[r0:r1, c0:c1] = src sampled at T_src_dst * (dst cell centre)."""
    h, w = src_lo.shape
    inv = 1.0 / res
    for r in range(r0, r1):
        for c in range(c0, c1):
            i, j = source_cell(r, c, dst_i0, dst_j0, cos_t, sin_t, tx, ty, res, inv)
            cs, rs = i - src_i0, j - src_j0
            if 0 <= rs < h and 0 <= cs < w and src_known[rs, cs] != 0:
                dst_lo[r, c] = src_lo[rs, cs]
                dst_known[r, c] = 1
            else:
                dst_lo[r, c] = 0
                dst_known[r, c] = 0


def warp_box(
    src: Grid,
    T_dst_src: Pose2,
    dst_lo: np.ndarray,
    dst_known: np.ndarray,
    dst_i0: int,
    dst_j0: int,
    rows: tuple[int, int],
    cols: tuple[int, int],
    channel: str = "value",
) -> None:
    """Resample src (values of channel, flags "known") into a box of destination arrays.

    dst_lo, dst_known : (H, W) int16 / uint8 arrays of the destination window whose
        array cell (0, 0) is lattice cell (dst_i0, dst_j0) of the destination frame.
    rows, cols : half-open array ranges of the box to fill.
    """
    if src.spec.resolution_m <= 0:
        raise ValueError("source grid has no resolution")
    tx, ty, t = invert(T_dst_src)
    _warp_box(
        src[channel],
        src["known"],
        src.i0,
        src.j0,
        dst_lo,
        dst_known,
        dst_i0,
        dst_j0,
        rows[0],
        rows[1],
        cols[0],
        cols[1],
        math.cos(t),
        math.sin(t),
        tx,
        ty,
        src.spec.resolution_m,
    )


def box_in_frame(
    T_dst_src: Pose2, res_m: float, i_min: int, j_min: int, i_end: int, j_end: int
) -> tuple[int, int, int, int]:
    """Lattice box (end exclusive) in the destination frame that covers a source lattice box."""
    x0, y0, x1, y1 = i_min * res_m, j_min * res_m, i_end * res_m, j_end * res_m
    c, s = math.cos(T_dst_src[2]), math.sin(T_dst_src[2])
    xs = [T_dst_src[0] + c * x - s * y for x in (x0, x1) for y in (y0, y1)]
    ys = [T_dst_src[1] + s * x + c * y for x in (x0, x1) for y in (y0, y1)]
    return (
        math.floor(min(xs) / res_m) - 1,
        math.floor(min(ys) / res_m) - 1,
        math.floor(max(xs) / res_m) + 2,
        math.floor(max(ys) / res_m) + 2,
    )
