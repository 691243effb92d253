"""Rooms: the known free space cut at narrow passages (doors), for coordination by room.

A cell is room core when it is free and farther than half the passage width from every
occupied cell; a passage narrower than that (a door) leaves no core, so the connected parts of
the core are the rooms and corridors seen so far. Unknown cells do not narrow anything: a room
seen only in part is still one room.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from fleetmap.gridmap.cells import FREE, OCCUPIED

_EIGHT = np.ones((3, 3), dtype=bool)


class RoomMap:
    """The rooms of one class map, and which room a frontier leads into.

    classes : (H, W) uint8 class map (gridmap.cells); res_m its cell [m].
    passage_width_m : openings up to this wide separate rooms (a door: about 1 m).
    """

    def __init__(self, classes: np.ndarray, res_m: float, passage_width_m: float):
        if not (res_m > 0 and passage_width_m > 0):
            raise ValueError(
                f"res_m and passage_width_m must be positive, got {res_m!r}, {passage_width_m!r}"
            )
        self.classes = classes
        self.half_width_cells = passage_width_m / 2 / res_m
        occupied = classes == OCCUPIED
        if occupied.any():
            clearance, self._nearest_wall = ndimage.distance_transform_edt(
                ~occupied, return_indices=True
            )
        else:
            clearance, self._nearest_wall = np.full(classes.shape, np.inf), None
        core = (classes == FREE) & (clearance > self.half_width_cells)
        labels, self.n_rooms = ndimage.label(core, structure=_EIGHT)
        self.labels = labels.astype(np.int32)
        self._core_gap, self._nearest_core = ndimage.distance_transform_edt(
            ~core, return_indices=True
        )

    def in_passage(self, r: int, c: int) -> bool:
        """True when cell (r, c) lies between two obstacles less than a passage width apart:
        the nearest occupied cell on one side and, straight across, another one."""
        if self._nearest_wall is None:
            return False
        wr, wc = int(self._nearest_wall[0, r, c]), int(self._nearest_wall[1, r, c])
        d = math.hypot(wr - r, wc - c)
        if d == 0 or d > self.half_width_cells:
            return False
        ur, uc = (r - wr) / d, (c - wc) / d  # away from the wall
        h, w = self.classes.shape
        for step in range(1, math.ceil(2 * self.half_width_cells - d) + 1):
            rr, cc = round(r + ur * step), round(c + uc * step)
            if not (0 <= rr < h and 0 <= cc < w):
                return False
            if self.classes[rr, cc] == OCCUPIED:
                return True
        return False

    def room_of(self, rows: np.ndarray, cols: np.ndarray) -> int:
        """The room a frontier (its cells) leads into: 0 when it sits in a passage (a door
        whose room is not seen yet) or is not within a passage width of any room core; else
        the room core nearest its middle cell."""
        k = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
        r, c = int(rows[k]), int(cols[k])
        if self.n_rooms == 0 or self.in_passage(r, c):
            return 0
        if self._core_gap[r, c] > 2 * self.half_width_cells:
            return 0
        return int(self.labels[self._nearest_core[0, r, c], self._nearest_core[1, r, c]])


def frontier_rooms(rooms: RoomMap, frontier_rc: list[tuple[np.ndarray, np.ndarray]]) -> list[int]:
    """The room of each frontier; frontiers in no room (0) get a room of their own each,
    numbered from rooms.n_rooms + 1 in frontier order."""
    out = []
    alone = rooms.n_rooms
    for rows, cols in frontier_rc:
        room = rooms.room_of(rows, cols)
        if room == 0:
            alone += 1
            room = alone
        out.append(room)
    return out
