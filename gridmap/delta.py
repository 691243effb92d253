"""Map deltas: the changed cells of a grid in a lattice box, extracted and applied by sequence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fleetmap.gridmap.grid import Grid, GridSpec


@dataclass(frozen=True)
class CellPatch:
    """Cells of one grid inside a lattice box.

    index: (N,) int64 sorted flat indices into the box, row-major (row = j - j_min);
    value: (N,) int16 cell values (log-odds units by default); known: (N,) bool;
    misses: (N,) int16 for counting cell models, else None.
    """

    i_min: int
    j_min: int
    width: int
    height: int
    index: np.ndarray
    value: np.ndarray
    known: np.ndarray
    misses: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.index.shape[0]
        if (
            self.value.shape != (n,)
            or self.known.shape != (n,)
            or (self.misses is not None and self.misses.shape != (n,))
        ):
            raise ValueError(
                f"patch arrays differ in length: {n}, {self.value.shape}, {self.known.shape}"
            )
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"patch box must be non-empty, got {self.width}x{self.height}")

    @property
    def n_cells(self) -> int:
        return int(self.index.shape[0])

    def lattice_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Lattice (i, j) of every cell in the patch."""
        j, i = np.divmod(self.index, self.width)
        return i + self.i_min, j + self.j_min

    def cells_box(self) -> tuple[int, int, int, int] | None:
        """Lattice (i_min, j_min, i_end, j_end), end exclusive, of the cells the patch holds
        (None when it holds none): a patch may claim a far larger box than its cells."""
        if self.index.size == 0:
            return None
        i, j = self.lattice_cells()
        return int(i.min()), int(j.min()), int(i.max()) + 1, int(j.max()) + 1


def extract_dirty(grid: Grid, max_cells: int, newest_first: bool = False) -> CellPatch | None:
    """Take up to max_cells dirty cells and clear their dirty flags: the lowest rows first, or
    with newest_first those the latest scans touched (by the grid's per-scan stamp).

    The values are the cells' current absolute values, so applying any newer patch wins.
    """
    dirty = grid["dirty"]
    any_rows = np.flatnonzero(dirty.any(axis=1))  # cheap: only rows holding dirty cells
    if any_rows.size == 0:
        return None
    r_lo = int(any_rows[0])
    rows, cols = np.nonzero(dirty[r_lo : int(any_rows[-1]) + 1])
    rows = rows + r_lo
    if rows.size > max_cells:
        if newest_first:
            stamps = grid["stamp"][rows, cols]
            keep = np.argsort(-stamps.astype(np.int64), kind="stable")[:max_cells]
        else:
            keep = slice(0, max_cells)
        rows, cols = rows[keep], cols[keep]
    dirty[rows, cols] = 0
    return patch_from_cells(
        grid, rows, cols, grid["value"], grid["known"], grid.arrays.get("misses")
    )


def count_dirty(grid: Grid) -> int:
    """Cells changed since they were last sent (or whose delta went unacknowledged)."""
    return int(np.count_nonzero(grid["dirty"])) if grid.shape[0] else 0


def patch_from_cells(
    grid: Grid,
    rows: np.ndarray,
    cols: np.ndarray,
    values: np.ndarray,
    known: np.ndarray,
    misses: np.ndarray | None = None,
) -> CellPatch:
    """A patch holding the given array cells of grid, with values, known flags (and misses)
    read from the (H, W) arrays of the grid's window."""
    r0, r1 = int(rows.min()), int(rows.max())
    c0, c1 = int(cols.min()), int(cols.max())
    width = c1 - c0 + 1
    index = (rows - r0).astype(np.int64) * width + (cols - c0)
    order = np.argsort(index, kind="stable")
    rows, cols, index = rows[order], cols[order], index[order]
    return CellPatch(
        i_min=grid.i0 + c0,
        j_min=grid.j0 + r0,
        width=width,
        height=r1 - r0 + 1,
        index=index,
        value=values[rows, cols].astype(np.int16),
        known=known[rows, cols] > 0,
        misses=None if misses is None else misses[rows, cols].astype(np.int16),
    )


def box_patch(grid: Grid, r0: int, r1: int, c0: int, c1: int) -> CellPatch:
    """A dense patch: every cell of array rows r0:r1 and columns c0:c1 (known or not)."""
    h, w = r1 - r0, c1 - c0
    if h <= 0 or w <= 0:
        raise ValueError(f"empty box rows {r0}:{r1} columns {c0}:{c1}")
    sl = np.s_[r0:r1, c0:c1]
    misses = grid.arrays.get("misses")
    return CellPatch(
        grid.i0 + c0,
        grid.j0 + r0,
        w,
        h,
        np.arange(h * w, dtype=np.int64),
        grid["value"][sl].ravel().astype(np.int16),
        grid["known"][sl].ravel() > 0,
        None if misses is None else misses[sl].ravel().astype(np.int16),
    )


def whole_grid_patches(grid: Grid, chunk_cells: int) -> list[CellPatch]:
    """Every cell of grid ever set (known, or a value), exact, in patches of whole rows of the
    grid's window, each at most chunk_cells cells (or one row, if a row holds more). An empty
    grid gives one empty patch. A snapshot for a restarted merger, or the merger's copy of a
    map for a restarted robot."""
    misses = grid.arrays.get("misses")
    rows, cols = np.nonzero((grid["known"] > 0) | (grid["value"] != 0))
    if rows.size == 0:
        empty = np.zeros(0, np.int64)
        return [
            CellPatch(
                grid.i0,
                grid.j0,
                1,
                1,
                empty,
                empty.astype(np.int16),
                empty.astype(bool),
                None if misses is None else empty.astype(np.int16),
            )
        ]
    # Chunk boundaries at row starts, so no row is split (rows come sorted).
    starts = np.searchsorted(rows, np.arange(int(rows[-1]) + 2), side="left")
    out, a = [], 0
    while a < rows.size:
        last_row = int(np.searchsorted(starts, a + chunk_cells, side="right")) - 1
        b = max(int(starts[last_row]), int(starts[rows[a] + 1]))  # at least one row
        out.append(
            patch_from_cells(grid, rows[a:b], cols[a:b], grid["value"], grid["known"], misses)
        )
        a = b
    return out


def restore_cells(grid: Grid, patches: list[CellPatch], value_step: int = 1) -> None:
    """Write exact patches into a robot grid (gridmap.grid.robot_grid): their values, known
    flags (and misses), none of them dirty; with a "sent" channel, each cell's value as it
    went out in steps of value_step (they came from the merger, which holds them)."""
    for p in patches:
        box = p.cells_box()
        if box is None:
            continue
        grid.ensure(box[0], box[1], box[2] - 1, box[3] - 1)
        r, c = grid.to_index(*p.lattice_cells())
        grid["value"][r, c] = p.value
        grid["known"][r, c] = p.known
        if p.misses is not None and "misses" in grid.arrays:
            grid["misses"][r, c] = p.misses
        if "sent" in grid.arrays:
            grid["sent"][r, c] = np.round(p.value / value_step).astype(np.int16)


def copy_cells(grid: Grid) -> Grid:
    """A copy of grid with its own arrays."""
    return Grid.of_arrays(
        grid.spec, grid.i0, grid.j0, **{k: a.copy() for k, a in grid.arrays.items()}
    )


def mark_dirty(grid: Grid, i: np.ndarray, j: np.ndarray) -> None:
    """Mark lattice cells dirty again (their delta was not acknowledged)."""
    r, c = grid.to_index(i, j)
    h, w = grid.shape
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    grid["dirty"][r[inside], c[inside]] = 1


def layer_grid(spec: GridSpec, misses: bool = False) -> Grid:
    """A mirror of a robot's grid: values, known flags and the seq that last set each cell
    (and misses, for counting cell models)."""
    channels = {"value": (np.int16, 0), "known": (np.uint8, 0), "seq": (np.int64, -1)}
    if misses:
        channels["misses"] = (np.int16, 0)
    return Grid(spec, channels)


@njit(cache=True)
def _apply_cells(value, known, seq_of, misses, rows, cols, values, knowns, missed, seq):
    n_applied = 0
    with_misses = missed.shape[0] == rows.shape[0]
    for k in range(rows.shape[0]):
        r = rows[k]
        c = cols[k]
        if seq > seq_of[r, c]:
            seq_of[r, c] = seq
            value[r, c] = values[k]
            known[r, c] = knowns[k]
            if with_misses:
                misses[r, c] = missed[k]
            n_applied += 1
    return n_applied


def apply_patch(layer: Grid, patch: CellPatch, seq: int) -> int:
    """Apply a patch to a layer mirror: a cell takes the value only from a newer seq.

    Duplicates and reordering change nothing. Returns the number of cells applied. The layer
    grows to the cells the patch holds, not to the box it claims: a one-cell delta in a box of
    millions must not size the layer to the box.
    """
    box = patch.cells_box()
    if box is None:
        return 0
    layer.ensure(box[0], box[1], box[2] - 1, box[3] - 1)
    i, j = patch.lattice_cells()
    r, c = layer.to_index(i, j)
    has_misses = "misses" in layer.arrays
    if has_misses != (patch.misses is not None):
        raise ValueError("a patch with misses goes to a layer with misses, and only there")
    misses = layer["misses"] if has_misses else np.zeros((1, 1), np.int16)
    missed = patch.misses.astype(np.int16) if has_misses else np.zeros(0, np.int16)
    return int(
        _apply_cells(
            layer["value"],
            layer["known"],
            layer["seq"],
            misses,
            r.astype(np.int64),
            c.astype(np.int64),
            patch.value.astype(np.int16),
            patch.known.astype(np.uint8),
            missed,
            np.int64(seq),
        )
    )
