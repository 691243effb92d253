"""The global map: the sum of every robot's layer warped into the global frame.

Sums are int32 and clamped only when read (to the cell model's bounds; counting models also sum
their misses); known is the OR of the layers. When a layer changes
(or its alignment does) only that layer's cells in the touched box are re-warped, and the sum is
corrected by the difference, so nothing is double-counted or lost.
"""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.cells import LOGODDS_MODEL, CellModel
from fleetmap.gridmap.grid import Grid, GridSpec
from fleetmap.gridmap.transform import Pose2
from fleetmap.gridmap.warp import box_in_frame, warp_box


class Fusion:
    """Global sum of warped layers on the global lattice (one growable window for all)."""

    def __init__(self, spec: GridSpec, robots: list[str], model: CellModel = LOGODDS_MODEL):
        self.model = model
        channels = {"sum": (np.int32, 0), "nknown": (np.uint8, 0), "changed": (np.uint8, 0)}
        if model.has_misses:
            channels["msum"] = (np.int32, 0)
        for r in robots:
            channels[f"lo:{r}"] = (np.int16, 0)
            channels[f"kn:{r}"] = (np.uint8, 0)
            if model.has_misses:
                channels[f"mi:{r}"] = (np.int16, 0)
        self.grid = Grid(spec, channels)
        self.alignments: dict[str, Pose2] = {}

    def set_alignment(self, robot: str, T_global_r: Pose2, layer: Grid) -> None:
        """Place a layer with T_global_r; a changed alignment re-warps that layer only."""
        old = self.alignments.get(robot)
        if old == T_global_r:
            return
        if old is not None:
            self._clear(robot)
        self.alignments[robot] = T_global_r
        h, w = layer.shape
        if h and w:
            self.update(robot, layer, layer.bounds)

    def update(self, robot: str, layer: Grid, box: tuple[int, int, int, int]) -> None:
        """Re-warp the cells of layer's lattice box (i_min, j_min, i_end, j_end) into the sum."""
        T = self.alignments.get(robot)
        if T is None:
            return  # not placed yet
        res = self.grid.spec.resolution_m
        gi0, gj0, gi1, gj1 = box_in_frame(T, res, *box)
        self.grid.ensure(gi0, gj0, gi1 - 1, gj1 - 1)
        g = self.grid
        rows = (gj0 - g.j0, gj1 - g.j0)
        cols = (gi0 - g.i0, gi1 - g.i0)
        sl = np.s_[rows[0] : rows[1], cols[0] : cols[1]]
        lo, kn = g[f"lo:{robot}"], g[f"kn:{robot}"]
        old_lo, old_kn = lo[sl].astype(np.int32), kn[sl].copy()
        warp_box(layer, T, lo, kn, g.i0, g.j0, rows, cols)
        d_lo = lo[sl].astype(np.int32) - old_lo
        d_kn = kn[sl].astype(np.int16) - old_kn.astype(np.int16)
        d_mi = None
        if self.model.has_misses:
            mi = g[f"mi:{robot}"]
            old_mi = mi[sl].astype(np.int32)
            warp_box(layer, T, mi, kn, g.i0, g.j0, rows, cols, channel="misses")
            d_mi = mi[sl].astype(np.int32) - old_mi
        self._apply_difference(sl, d_lo, d_kn, d_mi)

    def remove(self, robot: str) -> None:
        """Take the robot's layer out of the sum (its robot left this map)."""
        if self.alignments.pop(robot, None) is not None:
            self._clear(robot)

    def _clear(self, robot: str) -> None:
        g = self.grid
        lo, kn = g[f"lo:{robot}"], g[f"kn:{robot}"]
        d_mi = -g[f"mi:{robot}"].astype(np.int32) if self.model.has_misses else None
        self._apply_difference(np.s_[:, :], -lo.astype(np.int32), -kn.astype(np.int16), d_mi)
        for name in ("lo", "kn", "mi") if self.model.has_misses else ("lo", "kn"):
            g[f"{name}:{robot}"][:] = 0

    def _apply_difference(
        self, sl, d_lo: np.ndarray, d_kn: np.ndarray, d_mi: np.ndarray | None
    ) -> None:
        g = self.grid
        before = self._read(sl)
        g["sum"][sl] += d_lo
        g["nknown"][sl] = (g["nknown"][sl].astype(np.int16) + d_kn).astype(np.uint8)
        if d_mi is not None:
            g["msum"][sl] += d_mi
        after = self._read(sl)
        changed = (before[0] != after[0]) | (before[1] != after[1])
        if d_mi is not None:
            changed |= before[2] != after[2]
        g["changed"][sl] |= changed.astype(np.uint8)

    def _read(self, sl) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        g, m = self.grid, self.model
        misses = m.clamp(g["msum"][sl]) if m.has_misses else None
        return m.clamp(g["sum"][sl]), g["nknown"][sl] > 0, misses

    def values(self, box: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Clamped global log-odds (H, W) int16 and known (H, W) bool of the window, or of its
        array rows r0:r1 and columns c0:c1 when box = (r0, r1, c0, c1) is given."""
        return self._read(self._slice(box))[:2]

    def classes(self, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The cell model's classes of the window (or of box, as in values)."""
        g, sl = self.grid, self._slice(box)  # classify clamps the sums itself
        return self.model.classify(
            g["sum"][sl], g["nknown"][sl], g["msum"][sl] if self.model.has_misses else None
        )

    def display(
        self, box: tuple[int, int, int, int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """int8 log-odds units that classify as the model does (gridmap.cells), and known: what
        the map stream and the exported maps carry. For log-odds the clamped sums."""
        value, known, misses = self._read(self._slice(box))
        return self.model.display(value, known, misses), known

    @staticmethod
    def _slice(box: tuple[int, int, int, int] | None):
        return np.s_[:, :] if box is None else np.s_[box[0] : box[1], box[2] : box[3]]
