"""What a robot sends of its map: deltas of the changed cells in the run's encoding, sized to
the link's budget, resent when unacknowledged, and whole-map snapshots for a restarted merger.

The cells are of the robot's map (grid -1), or of its submaps (grid k, in submap k's frame) for
a robot that closes loops; then the submaps' poses go along whenever they changed, and again
when the delta that carried them went unacknowledged.
"""

from __future__ import annotations

import dataclasses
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
# Under a cap, a further delta in a publish period goes only while at least this share of the
# period's room is left: smaller ones are mostly overhead and compress poorly (the rest waits).
MIN_ROOM_SHARE = 0.5


Grids = dict[int, Grid]  # what a robot sends, by submap id (-1: the map itself)


@dataclass
class _InFlight:
    tick: int
    i: np.ndarray
    j: np.ndarray
    submap: int = -1
    poses: bool = False  # it carried the submaps' poses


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
        self._poses_sent: np.ndarray | None = None  # the submap poses last put on the wire
        self._poses_due = False  # ... lost on the way: they go again
        self.pose_bytes: list[int] = []  # the poses' bytes in each delta that carried them

    def restart(self, next_seq: int) -> None:
        """Go on from next_seq with nothing in flight and no poses sent (a resumed robot)."""
        self.next_seq = next_seq
        self.in_flight.clear()
        self._poses_sent, self._poses_due = None, False

    def on_ack(self, ack: Ack) -> None:
        for seq in ack.seqs.tolist():
            self.in_flight.pop(int(seq), None)

    def pending_cells(self, grids: Grids) -> int:
        """Cells the merger may not hold yet: changed and unsent, or sent and unacknowledged
        (submap poses not yet acknowledged count as one)."""
        in_flight = sum(f.i.size + f.poses for f in self.in_flight.values())
        return sum(count_dirty(g) for g in grids.values()) + in_flight + self._poses_due

    def make_deltas(
        self,
        grids: Grids,
        tick: int,
        pose: Pose2,
        budget: Budget | None = None,
        poses: np.ndarray | None = None,
    ) -> list[Delta]:
        """The changed cells of each grid (make_delta), newest submap first, the submaps'
        poses with the first delta when they changed since they last went (alone if no cell
        did). Under a budget, what does not fit waits."""
        due = poses is not None and (
            self._poses_due
            or self._poses_sent is None
            or not np.array_equal(poses, self._poses_sent)
        )
        out: list[Delta] = []
        capped = budget is not None and not math.isinf(budget.bytes)
        room = budget.payload_room() if capped else math.inf
        for k in sorted(grids, reverse=True):
            if not count_dirty(grids[k]):
                continue
            if out and capped and budget.payload_room() < MIN_ROOM_SHARE * room:
                break
            delta = self.make_delta(grids[k], tick, pose, budget, k, poses if due else None)
            if delta is None:  # nothing new at the wire's resolution, or no room left
                continue
            out.append(delta)
            due = due and delta.submap_poses is None
        if due:
            delta = self._poses_alone(tick, pose, poses, budget)
            if delta is not None:
                out.append(delta)
        self.pose_bytes += [d.submap_poses.nbytes for d in out if d.submap_poses is not None]
        return out

    def make_delta(
        self,
        grid: Grid,
        tick: int,
        pose: Pose2,
        budget: Budget | None = None,
        submap: int = -1,
        poses: np.ndarray | None = None,
    ) -> Delta | None:
        """The changed cells (up to max_delta_cells), as the run's encoding sends them: those
        cells, the box around them, or every known cell's box (full: every period); of the
        map (submap -1) or of a submap, with the submaps' poses if given.

        With a budget the newest changed cells that fit it (the rest stay dirty)."""
        e = self.encoding
        cap = self.max_delta_cells if e.cells != "known_box" else grid["value"].size
        where = (submap, poses)
        if budget is None or math.isinf(budget.bytes):  # no cap (a link that is down has 0)
            return self._build_delta(grid, tick, pose, cap, False, *where)
        room = budget.payload_room()
        if room <= 0:
            return None
        while True:
            cap = min(cap, max(1, int(room / self._bytes_per_cell)))
            delta = self._build_delta(grid, tick, pose, cap, True, *where)
            if delta is None:
                return None
            size = len(delta.encode())
            self._bytes_per_cell = max(0.05, size / max(1, delta.index.size))
            if budget.take(size):
                return delta
            self._take_back({submap: grid}, delta)  # too big: its cells stay dirty, try fewer
            if cap == 1:
                return None
            cap = max(1, int(cap * room / size * 0.9))

    def _poses_alone(
        self, tick: int, pose: Pose2, poses: np.ndarray, budget: Budget | None
    ) -> Delta | None:
        """A delta of no cells that carries the submaps' poses (None: it does not fit)."""
        delta = Delta.of_cells(
            self.robot_id,
            self.next_seq,
            tick,
            pose,
            _no_cells(),
            self.model.wire_value_type,
            self.encoding.name,
            self.value_step,
            -1,
            poses,
        )
        if budget is not None and not budget.take(len(delta.encode())):
            return None
        self.next_seq += 1
        self._sent_poses(delta.seq, tick, poses)
        return delta

    def _sent_poses(self, seq: int, tick: int, poses: np.ndarray) -> None:
        self._poses_sent, self._poses_due = poses.copy(), False
        f = self.in_flight.setdefault(seq, _InFlight(tick, *(np.zeros(0, np.int64),) * 2))
        f.poses = True

    def _build_delta(
        self,
        grid: Grid,
        tick: int,
        pose: Pose2,
        cap: int,
        newest_first: bool,
        submap: int = -1,
        poses: np.ndarray | None = None,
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
            self.in_flight[seq] = _InFlight(tick, i, j, submap)
        if poses is not None:
            self._sent_poses(seq, tick, poses)
        return Delta.of_cells(
            self.robot_id,
            seq,
            tick,
            pose,
            patch,
            self.model.wire_value_type,
            e.name,
            step,
            submap,
            poses,
        )

    def snapshot(
        self,
        grids: Grids,
        tick: int,
        pose: Pose2,
        poses: np.ndarray | None = None,
        chunk_cells: int = SNAPSHOT_CHUNK_CELLS,
    ) -> list[Delta]:
        """Every grid whole, for a restarted merger: every cell ever set, exact (no
        value_step), in chunks of whole rows of each grid's window, each at most chunk_cells
        cells (or one row, if a row holds more), all with one new seq, so every later delta
        overrides them; the submaps' poses with the first. An empty grid gives one empty
        chunk. What is dirty or in flight stays so: the next deltas and resends carry it as
        before."""
        seq = self.next_seq
        self.next_seq += 1
        chunks = [
            Delta.of_cells(self.robot_id, seq, tick, pose, p, self.model.wire_value_type, submap=k)
            for k in sorted(grids)
            for p in whole_grid_patches(grids[k], chunk_cells)
        ] or [
            Delta.of_cells(self.robot_id, seq, tick, pose, _no_cells(), self.model.wire_value_type)
        ]
        if poses is not None:
            chunks[0] = dataclasses.replace(chunks[0], submap_poses=poses.copy())
        return chunks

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

    def _take_back(self, grids: Grids, delta: Delta) -> None:
        """Undo a delta that was built but not sent: its cells dirty again, its seq unused."""
        self._lost(grids, delta.seq)
        self.next_seq = delta.seq

    def resend_all(self, grids: Grids) -> None:
        """Every unacknowledged cell (and pose) goes out again in the next delta."""
        for seq in list(self.in_flight):
            self._lost(grids, seq)

    def resend_expired(self, grids: Grids, tick: int) -> None:
        """Cells (and poses) of deltas not acknowledged in time go out again in the next."""
        for seq in [s for s, f in self.in_flight.items() if tick - f.tick >= self.ack_timeout]:
            self._lost(grids, seq)

    def _lost(self, grids: Grids, seq: int) -> None:
        f = self.in_flight.pop(seq, None)
        if f is None:
            return
        if f.i.size:
            self._redirty(grids[f.submap], f.i, f.j)
        self._poses_due |= f.poses


def _no_cells() -> CellPatch:
    empty = np.zeros(0, np.int64)
    return CellPatch(0, 0, 1, 1, empty, empty.astype(np.int16), empty.astype(bool))
