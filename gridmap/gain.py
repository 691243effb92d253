"""Information gain of a view point on a class map: the unknown cells a sensor there could see.

Rays leave the point in every direction and stop at the first occupied cell or at the radius;
unknown cells they cross count (walls hide what is behind them, so the unknown outside a
building does not count). Cells already claimed by another robot's target do not count twice.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from gridmap.cells import OCCUPIED, UNKNOWN


@njit(cache=True)
def _visible_unknown(classes, claimed, stamp, stamp_id, r0, c0, radius_cells, n_rays, claim):
    h, w = classes.shape
    count = 0
    for k in range(n_rays):
        a = 2.0 * math.pi * k / n_rays
        dr = math.sin(a)
        dc = math.cos(a)
        for s in range(1, radius_cells + 1):
            r = int(math.floor(r0 + 0.5 + s * dr))
            c = int(math.floor(c0 + 0.5 + s * dc))
            if r < 0 or r >= h or c < 0 or c >= w:
                break
            v = classes[r, c]
            if v == OCCUPIED:
                break
            if v == UNKNOWN and claimed[r, c] == 0 and stamp[r, c] != stamp_id:
                stamp[r, c] = stamp_id
                count += 1
                if claim:
                    claimed[r, c] = 1
    return count


class GainMap:
    """Visible unknown cells around view points of one class map, with claims between queries.

    classes : (H, W) uint8 class map; radius_cells : sensor radius in cells; n_rays : rays
    per query (enough that neighbouring rays leave no cell unvisited near the radius).
    """

    def __init__(self, classes: np.ndarray, radius_cells: int, n_rays: int | None = None):
        if radius_cells < 1:
            raise ValueError(f"radius_cells must be >= 1, got {radius_cells}")
        self.classes = np.ascontiguousarray(classes, dtype=np.uint8)
        self.claimed = np.zeros(self.classes.shape, dtype=np.uint8)
        self.stamp = np.zeros(self.classes.shape, dtype=np.int64)
        self.radius_cells = int(radius_cells)
        self.n_rays = n_rays or max(16, int(math.ceil(2 * math.pi * radius_cells)))
        self._stamp_id = 0
        self.disc_cells = math.pi * radius_cells**2

    def _query(self, rc: tuple[int, int], claim: bool) -> int:
        self._stamp_id += 1
        return int(_visible_unknown(self.classes, self.claimed, self.stamp, self._stamp_id,
                                    rc[0], rc[1], self.radius_cells, self.n_rays, claim))

    def gain(self, rc: tuple[int, int]) -> float:
        """Unclaimed unknown cells visible from array cell rc, as a share of the sensor disc."""
        return self._query(rc, False) / self.disc_cells

    def claim(self, rc: tuple[int, int]) -> None:
        """Mark what rc sees as claimed: later queries do not count it."""
        self._query(rc, True)
