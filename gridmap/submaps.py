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
    known,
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
    """acc[r0:r1, c0:c1] += src sampled at T_src_dst * (each destination cell centre)."""
    h, w = src_value.shape
    inv = 1.0 / res
    for r in range(r0, r1):
        for c in range(c0, c1):
            i, j = source_cell(r, c, dst_i0, dst_j0, cos_t, sin_t, tx, ty, res, inv)
            cs, rs = i - src_i0, j - src_j0
            if 0 <= rs < h and 0 <= cs < w and src_known[rs, cs] != 0:
                acc[r, c] += src_value[rs, cs]
                known[r, c] = 1


def finished(grid: Grid) -> Grid:
    """A submap that takes no more scans: its value and known channels over the box of its
    known cells only (a third of the bytes of a growing robot grid, and a smaller window)."""
    box = nonzero_box(grid["known"])
    if box is None:
        return Grid.of_arrays(
            grid.spec,
            grid.i0,
            grid.j0,
            value=np.zeros((0, 0), np.int16),
            known=np.zeros((0, 0), np.uint8),
        )
    r0, r1, c0, c1 = box
    return Grid.of_arrays(
        grid.spec,
        grid.i0 + c0,
        grid.j0 + r0,
        value=grid["value"][r0:r1, c0:c1].copy(),
        known=grid["known"][r0:r1, c0:c1].copy(),
    )


def render(
    submaps: list[Grid], poses: list[Pose2], spec: GridSpec, model: CellModel, sent: bool = False
) -> Grid:
    """The robot grid (gridmap.grid.robot_grid) of the submaps placed at poses (each submap's
    frame in the robot's frame) on spec's lattice: values summed, then clamped to the model's
    range. Only the log-odds channels: a counting model's misses are not submapped."""
    if len(submaps) != len(poses):
        raise ValueError(f"{len(submaps)} submaps but {len(poses)} poses")
    if model.has_misses:
        raise ValueError(f"submaps hold log-odds cells, not {model.name} cells")
    out = robot_grid(spec, sent=sent)
    res = spec.resolution_m
    boxes = []
    for g, pose in zip(submaps, poses, strict=True):
        h, w = g.shape
        if h and w:
            boxes.append((g, pose, box_in_frame(pose, res, g.i0, g.j0, g.i0 + w, g.j0 + h)))
    if not boxes:
        return out
    out.ensure(
        min(b[0] for *_, b in boxes),
        min(b[1] for *_, b in boxes),
        max(b[2] for *_, b in boxes),
        max(b[3] for *_, b in boxes),
    )
    acc = np.zeros(out.shape, np.int32)
    known = out["known"]
    for g, pose, (i0, j0, i1, j1) in boxes:
        tx, ty, t = invert(pose)
        _add_warped(
            g["value"],
            g["known"],
            g.i0,
            g.j0,
            acc,
            known,
            out.i0,
            out.j0,
            j0 - out.j0,
            j1 - out.j0,
            i0 - out.i0,
            i1 - out.i0,
            math.cos(t),
            math.sin(t),
            tx,
            ty,
            res,
        )
    out["value"][:] = np.clip(acc, model.lo, model.hi)
    return out
