"""One robot's map as the merger holds it: the cells it sent, and the layer they make.

A robot that does not close loops sends its map itself (deltas of submap -1): the layer is that
map. A robot that closes loops sends its submaps, each once as it grows, and the poses of all
of them in its own frame whenever they change (transport.messages.Delta). The layer is then
its submaps placed at their poses, summed as the robot sums them (gridmap.submaps), over the
map it resumed from if it did: a loop closure on the robot moves poses, and the layer is placed
again here, with no cell resent.

A merger that optimises its clusters' submaps as one graph (merger.joint_graph) places a
robot's submaps where that graph puts them: each submap's pose then takes a correction on the
left (in the robot's frame) until the graph is optimised again. The layer is then the robot's
map as the other robots' maps bend it; sent_layer is still the map as the robot sent it.
"""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.cells import CellModel
from fleetmap.gridmap.delta import CellPatch, apply_patch, layer_grid
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.submaps import place, place_changes, placed_grid, render, settle
from fleetmap.gridmap.transform import IDENTITY, Pose2, compose
from fleetmap.gridmap.warp import box_in_frame
from fleetmap.transport.messages import MAX_SUBMAPS

Box = tuple[int, int, int, int]  # lattice (i_min, j_min, i_end, j_end), end exclusive


class SubmapError(ValueError):
    """A delta of submaps the merger cannot hold: a counting cell model's, or ids or poses
    beyond what a delta may carry."""


class RobotMap:
    """The cells of one robot and its layer in its own frame.

    Parameters
    ----------
    spec : the lattice of the robot's grid.
    model : the run's cell model (submaps hold log-odds cells only).
    scans : the run forwards scans: the layer is a robot grid the merger integrates into.
    """

    def __init__(self, spec: GridSpec, model: CellModel, scans: bool = False):
        self.spec = spec
        self.model = model
        misses = model.has_misses
        self.base = robot_grid(spec, misses) if scans else layer_grid(spec, misses)
        self.submaps: dict[int, Grid] = {}
        self.poses = np.zeros((0, 3))  # row k: submap k's pose in the robot's frame
        # Submap k is placed at corrections[k] o poses[k] (merger.joint_graph); none: as sent.
        self.corrections: dict[int, Pose2] = {}
        self._poses_seq = -1  # the seq of the delta the poses came with
        # Submap deltas with an older seq are from before the robot resumed: their ids are
        # those of submaps the robot no longer has (resume_from).
        self._from_seq = 0
        self._placed: Grid | None = None  # the layer, once there are submaps
        # The map resumed from as the joint graph had placed it, where that differs from base
        # (the map as the robot holds it): its old submaps stay where the graph put them.
        self._base_placed: Grid | None = None
        # Where the joint graph put the start when the robot resumed over its submaps (the
        # start is in the map resumed from since); None: not resumed so.
        self._resumed_start: Pose2 | None = None

    @property
    def layer(self) -> Grid:
        """The robot's map in its own frame: value and known channels."""
        if self._placed is not None:
            return self._placed
        return self.base if self._base_placed is None else self._base_placed

    @property
    def sends_submaps(self) -> bool:
        """Whether the layer is placed from submaps (the robot sent one or their poses)."""
        return self._placed is not None

    def apply(
        self, patch: CellPatch, seq: int, submap: int, poses: np.ndarray | None
    ) -> tuple[int, Box | None]:
        """Apply a delta's poses, then its cells, each only where newer (seq); returns the
        number of cells applied and the lattice box of the layer that changed (None: none)."""
        if not -1 <= submap < MAX_SUBMAPS:
            raise SubmapError(f"submap {submap} not in [-1, {MAX_SUBMAPS})")
        if poses is not None and not (poses.ndim == 2 and poses.shape[1] == 3):
            raise SubmapError(f"submap poses of shape {poses.shape}, not (n, 3)")
        if poses is not None and len(poses) > MAX_SUBMAPS:
            raise SubmapError(f"{len(poses)} submap poses, more than {MAX_SUBMAPS}")
        if (submap >= 0 or poses is not None) and self.model.has_misses:
            raise SubmapError(f"submaps hold log-odds cells, not {self.model.name} cells")
        if (submap >= 0 or poses is not None) and seq < self._from_seq:
            return 0, None
        moved = None
        if poses is not None and seq > self._poses_seq:
            self._poses_seq = seq
            moved = self._move(poses)
        if submap >= 0 and submap not in self.submaps:
            self.submaps[submap] = layer_grid(self.spec)
            self._ensure_placed()
        grid = self.base if submap < 0 else self.submaps[submap]
        pose = self._pose_of(submap)
        if self._placed is None or pose is None:
            box = patch.cells_box() if submap < 0 else None  # of the cells it holds
            return apply_patch(grid, patch, seq), _union(moved, box)
        i, j = patch.lattice_cells()
        before = _contribution(grid, i, j)
        n = apply_patch(grid, patch, seq)
        after = _contribution(grid, i, j)
        d_value, d_known = after[0] - before[0], after[1] - before[1]
        news = (d_value != 0) | (d_known != 0)
        changed = place_changes(
            self._placed, pose, i[news], j[news], d_value[news], d_known[news], self.model
        )
        return n, _union(moved, changed)

    def resume_from(self, seq: int) -> None:
        """The robot resumes from the layer as it is (its copy of it becomes the map it resumed
        from): the layer is now the map itself, and its submaps, which the robot no longer
        has, are gone with their poses; submap deltas before seq are from before. Submaps the
        joint graph placed stay placed as it did (the robot's frame in its cluster follows its
        newest submap: the map as sent, placed by that frame, would bend back)."""
        if self._placed is not None:
            bent = self.corrections or self._base_placed is not None
            self._resumed_start = self.start_correction()
            self._base_placed = _as_layer(self._placed, self.spec) if bent else None
            self.base = _as_layer(self.sent_layer(), self.spec)
        self.submaps, self.poses, self._placed = {}, np.zeros((0, 3)), None
        self.corrections = {}
        self._poses_seq = seq - 1
        self._from_seq = seq

    def correct(self, corrections: dict[int, Pose2]) -> Box | None:
        """Place submaps at corrections[k] o their sent pose from now on (the others as sent);
        each submap whose placement changes is taken out and put in again. Returns the box
        of the layer that changed."""
        before = {k: self._placement(self.poses, k) for k in self.submaps}
        self.corrections = dict(corrections)
        return None if self._placed is None else self._replace(before)

    def sent_layer(self) -> Grid:
        """The robot's map as it sent it: the layer, or with corrections its submaps placed
        at the poses it sent, over the map it resumed from (what it holds itself)."""
        if self._placed is None:
            return self.base
        if not self.corrections and self._base_placed is None:
            return self.layer
        ids = sorted(k for k in self.submaps if k < len(self.poses))
        grids = [self.base] + [self.submaps[k] for k in ids]
        poses = [IDENTITY] + [tuple(self.poses[k]) for k in ids]
        return render(grids, poses, self.spec, self.model)

    def start_correction(self) -> Pose2:
        """The correction of the robot's first submap: where, within the robot's frame, the
        joint graph puts the place it started from (after a resume: where it put it then, the
        start being in the map resumed from)."""
        if self._resumed_start is not None:
            return self._resumed_start
        if not self.submaps:
            return IDENTITY
        return self.corrections.get(min(self.submaps), IDENTITY)

    def _placement(self, poses: np.ndarray, submap: int) -> Pose2 | None:
        """Where submap lies in the robot frame by poses and its correction (None: no pose)."""
        if submap >= len(poses):
            return None
        return compose(self.corrections.get(submap, IDENTITY), tuple(poses[submap]))

    def _pose_of(self, submap: int) -> Pose2 | None:
        """Where a grid lies in the robot frame (None: a submap whose pose has not come)."""
        if submap < 0:
            return IDENTITY
        return self._placement(self.poses, submap)

    def _ensure_placed(self) -> None:
        """The first submap: the layer becomes a sum of placed grids, the map's first."""
        if self._placed is None:
            self._placed = placed_grid(self.spec)
            base = self.base if self._base_placed is None else self._base_placed
            box = self._put(base, IDENTITY, 1)
            if box is not None:
                settle(self._placed, box, self.model)

    def _move(self, poses: np.ndarray) -> Box | None:
        """New poses: each submap whose pose changed is taken out where it was and put in
        where it now is (a new submap's row alone changes nothing placed yet)."""
        self._ensure_placed()
        before = {k: self._placement(self.poses, k) for k in self.submaps}
        self.poses = np.array(poses, np.float64).reshape(-1, 3)
        return self._replace(before)

    def _replace(self, before: dict[int, Pose2 | None]) -> Box | None:
        """Each submap placed at before[k] that now lies elsewhere is moved there; the box."""
        box = None
        for k, g in self.submaps.items():
            was, now = before.get(k), self._placement(self.poses, k)
            if was != now:
                box = _union(box, self._put(g, was, -1))
                box = _union(box, self._put(g, now, 1))
        if box is not None:
            settle(self._placed, box, self.model)
        return box

    def _put(self, g: Grid, pose: Pose2 | None, sign: int) -> Box | None:
        """Add (or with sign -1 take away) a whole grid at pose; the box it covers."""
        if pose is None or not g.shape[0]:
            return None
        box = box_in_frame(pose, self.spec.resolution_m, *g.bounds)
        place(self._placed, g, pose, box, sign)
        return box


def _contribution(grid: Grid, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What lattice cells (i, j) of a grid add to a placed sum: value where known (int32), and
    known (0 or 1); nothing outside its window."""
    r, c = grid.to_index(i, j)
    h, w = grid.shape
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    value, known = np.zeros(i.size, np.int32), np.zeros(i.size, np.int32)
    rr, cc = r[inside], c[inside]
    known[inside] = grid["known"][rr, cc] != 0
    value[inside] = grid["value"][rr, cc].astype(np.int32) * known[inside]
    return value, known


def _as_layer(grid: Grid, spec: GridSpec) -> Grid:
    """A copy of a placed layer as a mirror layer (whose cells take deltas of the map)."""
    out = layer_grid(spec)
    i0, j0, i1, j1 = grid.bounds
    if i1 > i0 and j1 > j0:
        out.ensure(i0, j0, i1 - 1, j1 - 1)
        out["value"][:] = grid["value"]
        out["known"][:] = grid["known"]
    return out


def _union(a: Box | None, b: Box | None) -> Box | None:
    if a is None or b is None:
        return a if b is None else b
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
