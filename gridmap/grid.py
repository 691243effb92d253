"""Grids on a signed integer lattice whose arrays grow as the robot explores.

Cell (i, j) covers [i*res, (i+1)*res) x [j*res, (j+1)*res) in the grid's own frame.
In arrays row = j - j0 (row 0 at the lowest y) and column = i - i0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LATTICE_LIMIT = 2**20  # |i|, |j| must stay below this (wire bound as well)


@dataclass(frozen=True)
class GridSpec:
    """Resolution of a lattice; the lattice origin is the frame origin."""

    resolution_m: float = 0.05

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise ValueError(f"resolution_m must be positive and finite, got {self.resolution_m}")

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Lattice cell (i, j) holding the point (x, y)."""
        return math.floor(x_m / self.resolution_m), math.floor(y_m / self.resolution_m)

    def center_of(self, i: int, j: int) -> tuple[float, float]:
        return (i + 0.5) * self.resolution_m, (j + 0.5) * self.resolution_m


class Grid:
    """A growable window of the lattice holding named channels (arrays of equal shape).

    Parameters
    ----------
    spec : the lattice.
    channels : name -> (dtype, fill value); e.g. {"value": (np.int16, 0), "known": (np.uint8, 0)}.
    tile : growth granularity in cells; the window always spans whole tiles.
    """

    def __init__(self, spec: GridSpec, channels: dict[str, tuple[type, int]], tile: int = 64):
        if tile <= 0:
            raise ValueError(f"tile must be positive, got {tile}")
        self.spec = spec
        self.tile = tile
        self._fills = dict(channels)
        self.i0 = 0  # lattice column of array column 0
        self.j0 = 0  # lattice row of array row 0
        self.arrays: dict[str, np.ndarray] = {
            name: np.full((0, 0), fill, dtype=dtype) for name, (dtype, fill) in channels.items()
        }

    @classmethod
    def of_arrays(cls, spec: GridSpec, i0: int, j0: int, **arrays: np.ndarray) -> Grid:
        """A grid over existing arrays of equal shape whose cell (0, 0) is lattice (i0, j0)."""
        shapes = {a.shape for a in arrays.values()}
        if len(shapes) != 1:
            raise ValueError(f"channel shapes differ: {shapes}")
        grid = cls(spec, {name: (a.dtype.type, 0) for name, a in arrays.items()})
        grid.arrays = dict(arrays)
        grid.i0, grid.j0 = i0, j0
        return grid

    def add_channel(self, name: str, dtype: type, fill: int | float) -> None:
        """A new channel, every cell at fill."""
        if name in self.arrays:
            raise ValueError(f"channel {name!r} exists")
        self._fills[name] = (dtype, fill)
        self.arrays[name] = np.full(self.shape, fill, dtype=dtype)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.arrays.values())).shape

    @property
    def bounds(self) -> tuple[int, int, int, int]:
        """(i_min, j_min, i_end, j_end) of the window, end exclusive."""
        h, w = self.shape
        return self.i0, self.j0, self.i0 + w, self.j0 + h

    def ensure(self, i_min: int, j_min: int, i_max: int, j_max: int) -> None:
        """Grow the window so it holds lattice cells i_min..i_max, j_min..j_max (inclusive)."""
        for v in (i_min, j_min, i_max, j_max):
            if abs(v) >= LATTICE_LIMIT:
                raise ValueError(f"lattice coordinate {v} is outside +-{LATTICE_LIMIT}")
        h, w = self.shape
        if (
            h
            and w
            and i_min >= self.i0
            and j_min >= self.j0
            and i_max < self.i0 + w
            and j_max < self.j0 + h
        ):
            return
        if h and w:
            i_min, j_min = min(i_min, self.i0), min(j_min, self.j0)
            i_max, j_max = max(i_max, self.i0 + w - 1), max(j_max, self.j0 + h - 1)
        t = self.tile
        ni0, nj0 = (i_min // t) * t, (j_min // t) * t
        ni1, nj1 = (i_max // t + 1) * t, (j_max // t + 1) * t
        for name, old in self.arrays.items():
            dtype, fill = old.dtype, self._fills[name][1]
            new = np.full((nj1 - nj0, ni1 - ni0), fill, dtype=dtype)
            if h and w:
                r, c = self.j0 - nj0, self.i0 - ni0
                new[r : r + h, c : c + w] = old
            self.arrays[name] = new
        self.i0, self.j0 = ni0, nj0

    def ensure_disc(self, x_m: float, y_m: float, radius_m: float) -> None:
        """Grow the window to hold every cell within radius_m of (x, y)."""
        res = self.spec.resolution_m
        self.ensure(
            math.floor((x_m - radius_m) / res) - 1,
            math.floor((y_m - radius_m) / res) - 1,
            math.floor((x_m + radius_m) / res) + 1,
            math.floor((y_m + radius_m) / res) + 1,
        )

    def to_index(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Array (row, col) of lattice cells (i, j)."""
        return np.asarray(j) - self.j0, np.asarray(i) - self.i0


def nonzero_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Array (r0, r1, c0, c1), end exclusive, of the box of mask's nonzero cells; None if none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


NEVER_SENT = -32768  # the "sent" channel of a cell whose value never went out


def robot_grid(spec: GridSpec, misses: bool = False, sent: bool = False) -> Grid:
    """A robot's local map: value (log-odds units, or the cell model's value), known flag,
    dirty flag and the per-scan stamp; misses too for counting models; with sent, the
    quantized value last transmitted (quantized deltas)."""
    channels = {
        "value": (np.int16, 0),
        "known": (np.uint8, 0),
        "dirty": (np.uint8, 0),
        "stamp": (np.int32, -1),
    }
    if misses:
        channels["misses"] = (np.int16, 0)
    if sent:
        channels["sent"] = (np.int16, NEVER_SENT)
    return Grid(spec, channels)
