"""What a robot sends of its map: deltas of the changed cells in the run's encoding, sized to
the link's budget, resent when unacknowledged, and whole-map snapshots for a restarted merger.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.cells import CellModel
from fleetmap.gridmap.delta import (
    CellPatch,
    box_patch,
    count_dirty,
    extract_dirty,
    mark_dirty,
    whole_grid_patches,
)
from fleetmap.gridmap.grid import NEVER_SENT, Grid, nonzero_box
from fleetmap.gridmap.transform import Pose2
from fleetmap.transport.encodings import Encoding
from fleetmap.transport.link import Budget
from fleetmap.transport.messages import Ack, Delta

SNAPSHOT_CHUNK_CELLS = 100_000  # cells per snapshot reply (a few hundred kB at most)


@dataclass
class _InFlight:
    tick: int
    i: np.ndarray
    j: np.ndarray


class DeltaPublisher:
    """The sequence numbers and unacknowledged deltas of one robot's map.

    Parameters
    ----------
    robot_id : the robot's id on the wire.
    model : the cell model of its grid.
    encoding : how its deltas go on the wire (transport.encodings).
    max_delta_cells : cap per delta; the rest goes in the next one.
    value_step : quantization of sent values (1: exact).
    ack_timeout_ticks : unacknowledged cells are sent again after this many ticks.
    """

    def __init__(
        self,
        robot_id: str,
        model: CellModel,
        encoding: Encoding,
        max_delta_cells: int,
        value_step: int,
        ack_timeout_ticks: int,
    ):
        self.robot_id = robot_id
        self.model = model
        self.encoding = encoding
        self.max_delta_cells = max_delta_cells
        self.value_step = value_step
        self.ack_timeout = ack_timeout_ticks
        self.next_seq = 0
        self.in_flight: dict[int, _InFlight] = {}
        self._bytes_per_cell = 2.0  # of the last delta, to size the next one to its budget

    def on_ack(self, ack: Ack) -> None:
        for seq in ack.seqs.tolist():
            self.in_flight.pop(int(seq), None)

    def pending_cells(self, grid: Grid) -> int:
        """Cells the merger may not hold yet: changed and unsent, or sent and unacknowledged."""
        return count_dirty(grid) + sum(f.i.size for f in self.in_flight.values())

    def make_delta(
        self, grid: Grid, tick: int, pose: Pose2, budget: Budget | None = None
    ) -> Delta | None:
        """The changed cells (up to max_delta_cells), as the run's encoding sends them: those
        cells, the box around them, or every known cell's box (full: every period).

        With a budget the newest changed cells that fit it (the rest stay dirty)."""
        e = self.encoding
        cap = self.max_delta_cells if e.cells != "known_box" else grid["value"].size
        if budget is None or math.isinf(budget.bytes):  # no cap (a link that is down has 0)
            return self._build_delta(grid, tick, pose, cap, newest_first=False)
        room = budget.payload_room()
        if room <= 0:
            return None
        while True:
            cap = min(cap, max(1, int(room / self._bytes_per_cell)))
            delta = self._build_delta(grid, tick, pose, cap, newest_first=True)
            if delta is None:
                return None
            size = len(delta.encode())
            self._bytes_per_cell = max(0.05, size / max(1, delta.index.size))
            if budget.take(size):
                return delta
            self._take_back(grid, delta)  # too big: its cells stay dirty, try fewer
            if cap == 1:
                return None
            cap = max(1, int(cap * room / size * 0.9))

    def _build_delta(
        self, grid: Grid, tick: int, pose: Pose2, cap: int, newest_first: bool
    ) -> Delta | None:
        e = self.encoding
        changed = extract_dirty(grid, cap, newest_first)
        patch = changed
        if e.cells == "changed_box" and changed is not None:
            r0, c0 = changed.j_min - grid.j0, changed.i_min - grid.i0
            patch = box_patch(grid, r0, r0 + changed.height, c0, c0 + changed.width)
        elif e.cells == "known_box":
            bounds = nonzero_box(grid["known"])
            patch = box_patch(grid, *bounds) if bounds is not None else None
        step = self.value_step
        if step > 1 and patch is not None:
            patch = changed = self._quantized(grid, patch)
        if patch is None:
            return None
        seq = self.next_seq
        self.next_seq += 1
        if changed is not None:  # resends repair what changed; the rest was never news
            i, j = changed.lattice_cells()
            self.in_flight[seq] = _InFlight(tick, i, j)
        return Delta.of_cells(
            self.robot_id, seq, tick, pose, patch, self.model.wire_value_type, e.name, step
        )

    def snapshot(
        self, grid: Grid, tick: int, pose: Pose2, chunk_cells: int = SNAPSHOT_CHUNK_CELLS
    ) -> list[Delta]:
        """The whole grid for a restarted merger: every cell ever set, exact (no value_step),
        in chunks of whole rows of the grid's window, each at most chunk_cells cells (or one
        row, if a row holds more), all with one new seq, so every later delta overrides them.
        An empty grid gives one empty chunk. What is dirty or in flight stays so: the next
        deltas and resends carry it as before."""
        seq = self.next_seq
        self.next_seq += 1
        return [
            Delta.of_cells(self.robot_id, seq, tick, pose, p, self.model.wire_value_type)
            for p in whole_grid_patches(grid, chunk_cells)
        ]

    def _quantized(self, grid: Grid, patch: CellPatch) -> CellPatch | None:
        """The patch's values in steps of value_step, without cells whose quantized value
        already went out (their change was below what the wire resolves)."""
        q = np.round(patch.value / self.value_step).astype(np.int16)
        r, c = grid.to_index(*patch.lattice_cells())
        sent = grid["sent"]
        news = q != sent[r, c]
        if not news.any():
            return None
        sent[r[news], c[news]] = q[news]
        return CellPatch(
            patch.i_min,
            patch.j_min,
            patch.width,
            patch.height,
            patch.index[news],
            q[news],
            patch.known[news],
        )

    def _redirty(self, grid: Grid, i: np.ndarray, j: np.ndarray) -> None:
        """Cells to send again (unacknowledged, or built into a delta that was not sent)."""
        mark_dirty(grid, i, j)
        if "sent" in grid.arrays:  # whatever went out may not have arrived
            r, c = grid.to_index(i, j)
            grid["sent"][r, c] = NEVER_SENT

    def _take_back(self, grid: Grid, delta: Delta) -> None:
        """Undo a delta that was built but not sent: its cells dirty again, its seq unused."""
        f = self.in_flight.pop(delta.seq, None)
        if f is not None:
            self._redirty(grid, f.i, f.j)
        self.next_seq = delta.seq

    def resend_all(self, grid: Grid) -> None:
        """Every unacknowledged cell goes out again in the next delta."""
        for f in self.in_flight.values():
            self._redirty(grid, f.i, f.j)
        self.in_flight.clear()

    def resend_expired(self, grid: Grid, tick: int) -> None:
        """Cells of deltas not acknowledged in time go out again in the next delta."""
        for seq in [s for s, f in self.in_flight.items() if tick - f.tick >= self.ack_timeout]:
            f = self.in_flight.pop(seq)
            self._redirty(grid, f.i, f.j)
