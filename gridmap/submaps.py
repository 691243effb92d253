"""Submaps: small grids, each in the frame of the pose it was started at, that together make a
robot's map once placed by their poses (Cartographer's submaps). A loop closure moves the poses;
the map follows by placing the same submaps again, with no scan integrated twice.

The map is the log-odds sum of the submaps resampled into the robot's frame (nearest cell
centre, as the merger warps robots' maps), clamped once at the end.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import CellModel
from fleetmap.gridmap.grid import Grid, GridSpec, nonzero_box, robot_grid
from fleetmap.gridmap.transform import Pose2, invert
from fleetmap.gridmap.warp import box_in_frame, source_cell


@njit(cache=True)
def _add_warped(
    src_value,
    src_known,
    src_i0,
    src_j0,
    acc,
    count,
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
    sign,
):
    """acc[r0:r1, c0:c1] += sign * src sampled at T_src_dst * (each destination cell centre),
    and count += sign where that source cell is known."""
    h, w = src_value.shape
    inv = 1.0 / res
    for r in range(r0, r1):
        for c in range(c0, c1):
            i, j = source_cell(r, c, dst_i0, dst_j0, cos_t, sin_t, tx, ty, res, inv)
            cs, rs = i - src_i0, j - src_j0
            if 0 <= rs < h and 0 <= cs < w and src_known[rs, cs] != 0:
                acc[r, c] += sign * src_value[rs, cs]
                count[r, c] += sign


@njit(cache=True)
def _place_cells(
    total, count, value, known, out_i0, out_j0, i, j, d_value, d_known, gi, gj, inverse, lo, hi, res
):
    """Add each source cell's change (d_value, d_known) at lattice (i, j) of a grid placed at
    a pose to every destination cell it lies under (nearest cell centre, as _add_warped
    samples); that cell's value and known follow. A destination centre lies within 0.71
    cells of its source centre's image, so its cell is among the 3 x 3 around that image
    (gi, gj). inverse: (cos, sin, tx, ty) of the pose's inverse."""
    inv = 1.0 / res
    ci, si, tx, ty = inverse[0], inverse[1], inverse[2], inverse[3]
    for n in range(i.shape[0]):
        for dj in range(gj[n] - 1, gj[n] + 2):
            for di in range(gi[n] - 1, gi[n] + 2):
                r, col = dj - out_j0, di - out_i0
                si_, sj_ = source_cell(r, col, out_i0, out_j0, ci, si, tx, ty, res, inv)
                if si_ != i[n] or sj_ != j[n]:
                    continue
                total[r, col] += d_value[n]
                count[r, col] += d_known[n]
                value[r, col] = min(max(total[r, col], lo), hi)
                known[r, col] = 1 if count[r, col] > 0 else 0


def place_changes(
    out: Grid,
    pose: Pose2,
    i: np.ndarray,
    j: np.ndarray,
    d_value: np.ndarray,
    d_known: np.ndarray,
    model: CellModel,
) -> tuple[int, int, int, int] | None:
    """Bring out (placed_grid) up to date with changes of cells (i, j) of a grid placed at
    pose: value by d_value, known by d_known (-1, 0, 1). Touches only the cells they lie
    under; returns their lattice box (None: no change)."""
    if i.size == 0:
        return None
    res = out.spec.resolution_m
    c, s = math.cos(pose[2]), math.sin(pose[2])
    x, y = (i + 0.5) * res, (j + 0.5) * res
    gi = np.floor((pose[0] + c * x - s * y) / res).astype(np.int64)
    gj = np.floor((pose[1] + s * x + c * y) / res).astype(np.int64)
    box = (int(gi.min()) - 1, int(gj.min()) - 1, int(gi.max()) + 2, int(gj.max()) + 2)
    out.ensure(box[0], box[1], box[2] - 1, box[3] - 1)
    tx, ty, t = invert(pose)  # as _add samples: the same numbers, the same cells
    _place_cells(
        out["sum"],
        out["count"],
        out["value"],
        out["known"],
        out.i0,
        out.j0,
        i.astype(np.int64),
        j.astype(np.int64),
        d_value.astype(np.int32),
        d_known.astype(np.int16),
        gi,
        gj,
        np.array([math.cos(t), math.sin(t), tx, ty]),
        model.lo,
        model.hi,
        res,
    )
    return box


def finished(grid: Grid, published: bool = False) -> Grid:
    """A submap that takes no more scans: its value and known channels over the box of its
    known cells only (a third of the bytes of a growing robot grid, and a smaller window).
    published: a submap that goes on the wire keeps its dirty, stamp (and sent) channels too,
    so what it has not sent yet still goes out, newest first."""
    kept = ["value", "known"]
    if published:
        kept += [name for name in ("dirty", "stamp", "sent") if name in grid.arrays]
    box = nonzero_box(grid["known"])
    if box is None:
        return Grid.of_arrays(
            grid.spec,
            grid.i0,
            grid.j0,
            **{name: np.zeros((0, 0), grid[name].dtype) for name in kept},
        )
    r0, r1, c0, c1 = box
    return Grid.of_arrays(
        grid.spec,
        grid.i0 + c0,
        grid.j0 + r0,
        **{name: grid[name][r0:r1, c0:c1].copy() for name in kept},
    )


def render(
    submaps: list[Grid], poses: list[Pose2], spec: GridSpec, model: CellModel, sent: bool = False
) -> Grid:
    """The robot grid (gridmap.grid.robot_grid) of the submaps placed at poses (each submap's
    frame in the robot's frame) on spec's lattice: values summed, then clamped to the model's
    range. Only the log-odds channels: a counting model's misses are not submapped."""
    placed = _placed(submaps, poses, spec, model)
    out = robot_grid(spec, sent=sent)
    if placed:
        out.ensure(
            min(b[0] for *_, b in placed),
            min(b[1] for *_, b in placed),
            max(b[2] for *_, b in placed),
            max(b[3] for *_, b in placed),
        )
        _sum_into(out, placed, out.bounds, model)
    return out


def _placed(
    submaps: list[Grid], poses: list[Pose2], spec: GridSpec, model: CellModel
) -> list[tuple[Grid, Pose2, tuple[int, int, int, int]]]:
    """Each non-empty submap with its pose and the lattice box it covers in the robot frame."""
    if len(submaps) != len(poses):
        raise ValueError(f"{len(submaps)} submaps but {len(poses)} poses")
    if model.has_misses:
        raise ValueError(f"submaps hold log-odds cells, not {model.name} cells")
    res = spec.resolution_m
    placed = []
    for g, pose in zip(submaps, poses, strict=True):
        h, w = g.shape
        if h and w:
            placed.append((g, pose, box_in_frame(pose, res, g.i0, g.j0, g.i0 + w, g.j0 + h)))
    return placed


def _sum_into(
    out: Grid,
    placed: list[tuple[Grid, Pose2, tuple[int, int, int, int]]],
    box: tuple[int, int, int, int],
    model: CellModel,
) -> None:
    """out's value and known over lattice box (inside its window) from the placed submaps."""
    bi0, bj0, bi1, bj1 = box
    acc = np.zeros((bj1 - bj0, bi1 - bi0), np.int32)
    count = np.zeros(acc.shape, np.int16)
    for g, pose, _ in placed:
        _add(acc, count, bi0, bj0, g, pose, box, 1)
    sl = np.s_[bj0 - out.j0 : bj1 - out.j0, bi0 - out.i0 : bi1 - out.i0]
    out["value"][sl] = np.clip(acc, model.lo, model.hi)
    out["known"][sl] = count > 0


def _add(
    acc: np.ndarray,
    count: np.ndarray,
    acc_i0: int,
    acc_j0: int,
    g: Grid,
    pose: Pose2,
    box: tuple[int, int, int, int],
    sign: int,
) -> None:
    """Add (sign 1) or take away (-1) submap g placed at pose into acc and count, arrays whose
    cell (0, 0) is lattice (acc_i0, acc_j0), over lattice box where g reaches."""
    h, w = g.shape
    if not (h and w):
        return
    res = g.spec.resolution_m
    i0, j0, i1, j1 = box_in_frame(pose, res, g.i0, g.j0, g.i0 + w, g.j0 + h)
    r0, r1 = max(j0, box[1]) - acc_j0, min(j1, box[3]) - acc_j0
    c0, c1 = max(i0, box[0]) - acc_i0, min(i1, box[2]) - acc_i0
    if r1 <= r0 or c1 <= c0:
        return
    tx, ty, t = invert(pose)
    _add_warped(
        g["value"],
        g["known"],
        g.i0,
        g.j0,
        acc,
        count,
        acc_i0,
        acc_j0,
        r0,
        r1,
        c0,
        c1,
        math.cos(t),
        math.sin(t),
        tx,
        ty,
        res,
        sign,
    )


def placed_grid(spec: GridSpec) -> Grid:
    """A map kept as a running sum of placed submaps (place, then settle): value and known
    as a robot's map has them, and the unclamped sum and the number of known submap cells
    under each cell."""
    return Grid(
        spec,
        {
            "value": (np.int16, 0),
            "known": (np.uint8, 0),
            "sum": (np.int32, 0),
            "count": (np.int16, 0),
        },
    )


def place(out: Grid, g: Grid, pose: Pose2, box: tuple[int, int, int, int], sign: int = 1) -> None:
    """Add submap g placed at pose to out's sum (sign -1: take it away) over lattice box (out
    grows to it); settle then brings value and known up to date."""
    i0, j0, i1, j1 = box
    if i1 <= i0 or j1 <= j0:
        return
    out.ensure(i0, j0, i1 - 1, j1 - 1)
    _add(out["sum"], out["count"], out.i0, out.j0, g, pose, box, sign)


def settle(out: Grid, box: tuple[int, int, int, int], model: CellModel) -> None:
    """out's value (the sum clamped to the model's range) and known over lattice box."""
    i0, j0, i1, j1 = box
    if i1 <= i0 or j1 <= j0:
        return
    out.ensure(i0, j0, i1 - 1, j1 - 1)
    sl = np.s_[j0 - out.j0 : j1 - out.j0, i0 - out.i0 : i1 - out.i0]
    out["value"][sl] = np.clip(out["sum"][sl], model.lo, model.hi)
    out["known"][sl] = out["count"][sl] > 0
