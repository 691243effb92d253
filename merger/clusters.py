"""The merge graph: robots whose maps are aligned form a cluster with one frame (its anchor's,
the lowest robot in it); each cluster fuses its own map. Clusters are aligned pairwise as their
maps grow, and a match is committed only through a gate and after consistent estimates. A
merge whose maps come to disagree as they grow (repeated rooms fit one room off while the
maps are small) is undone: its robots leave as the cluster they joined as, and that relative
pose is never accepted again for them. So is one that the robots' sightings of each other refute
(merger.sightings: a map placed some rooms along puts a robot where its teammates, looking
there, saw nothing), and such a match is not accepted in the first place.

With known starts there is one cluster from the start, in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from fleetmap.gridmap.alignment import Alignment, align, overlap_ambiguity, refine
from fleetmap.gridmap.cells import FREE, LOGODDS_MODEL, OCCUPIED, CellModel, classify
from fleetmap.gridmap.grid import Grid, GridSpec
from fleetmap.gridmap.transform import Pose2, compose, invert
from fleetmap.gridmap.warp import warp_box
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.fusion import Fusion
from fleetmap.merger.robot_maps import Box
from fleetmap.merger.sightings import Evidence, SightingLog

# Below this share of source walls on the target's firm free floor, a wall's jitter decides
# between two poses, not the building (_ambiguity).
RIVAL_CONFLICT_FLOOR = 0.005
MAX_DISMISSED_RIVALS = 8  # rivals ruled out in turn (a row of rooms: one, two, ... along)


@dataclass
class Cluster:
    anchor: str
    members: dict[str, Pose2]  # T_anchor_r
    fusion: Fusion
    committed: dict[str, Pose2] = field(default_factory=dict)  # T_anchor_r as merged


@dataclass
class MergeRecord:
    """One accepted merge: cluster `source` joined `target` with T_target_source at time_s."""

    time_s: float
    target: str
    source: str
    T: Pose2
    score: float
    members: tuple[str, ...] = ()  # the source cluster's robots as it joined
    target_members: tuple[str, ...] = ()  # and the target's


@dataclass(frozen=True)
class UndoRecord:
    """A merge undone at time_s, with the conflict shares that undid it (None when the robots'
    sightings did: they were not where the merge put them)."""

    time_s: float
    merge: MergeRecord
    conflicts: tuple[float, float] | None
    sightings: Evidence | None = None


@dataclass
class _PairState:
    estimates: list[Pose2] = field(default_factory=list)
    # Occupied cells the two maps must hold together before the third search runs again (it found
    # nothing last time: see MergerConfig.align_open_floor_growth).
    open_floor_from: int = 0


class MergeGraph:
    """Clusters of aligned robots and their fused maps."""

    def __init__(
        self,
        robots: list[str],
        spec: GridSpec,
        config: MergerConfig,
        known: dict[str, Pose2] | None,
        model: CellModel = LOGODDS_MODEL,
    ):
        self.robots = list(robots)
        self.spec = spec
        self.config = config
        self.model = model
        self.sightings = SightingLog(robots)
        self.clusters: list[Cluster] = []
        if known is not None:
            fusion = Fusion(spec, robots, model)
            self.clusters.append(Cluster(robots[0], dict(known), fusion, dict(known)))
        else:
            for r in robots:
                self.clusters.append(Cluster(r, {r: (0.0, 0.0, 0.0)}, Fusion(spec, robots, model)))
        for c in self.clusters:
            for r, T in c.members.items():
                c.fusion.alignments[r] = T
        self.pairs: dict[tuple[str, str], _PairState] = {}
        self.merges: list[MergeRecord] = []  # every merge accepted, undone ones too
        self.undone: list[UndoRecord] = []
        # Relative poses T_x_y of robot frames that a merge held and was undone at.
        self.vetoed: dict[tuple[str, str], list[Pose2]] = {}
        self.rejected = 0
        self.rejected_by: dict[str, int] = {}
        self.first_merge_s: dict[str, float] = {}
        self.alignment_work = 0
        self.last_conflicts = (0.0, 0.0)  # (occupied, free) conflict shares of the last gate
        self.last_attempt = None  # (target, source, Alignment, T, rejection reason or "")

    def cluster_of(self, robot: str) -> Cluster:
        return next(c for c in self.clusters if robot in c.members)

    @property
    def main(self) -> Cluster:
        """The cluster holding the first robot: its frame is the global frame."""
        return self.cluster_of(self.robots[0])

    def update_layer(self, robot: str, layer: Grid, box: tuple[int, int, int, int]) -> None:
        self.cluster_of(robot).fusion.update(robot, layer, box)

    # --- alignment ---------------------------------------------------------------------
    def try_merges(self, time_s: float, layers: dict[str, Grid]) -> None:
        """One alignment attempt for every pair of clusters; commit gated, consistent ones."""
        order = {r: k for k, r in enumerate(self.robots)}
        clusters = sorted(self.clusters, key=lambda c: order[c.anchor])
        for a_idx, a in enumerate(clusters):
            for b in clusters[a_idx + 1 :]:
                if a in self.clusters and b in self.clusters:
                    self._attempt(time_s, a, b, layers)

    def _attempt(self, time_s: float, a: Cluster, b: Cluster, layers: dict[str, Grid]) -> None:
        c = self.config
        va, ka = a.fusion.values()
        vb, kb = b.fusion.values()
        ga, gb = a.fusion.grid, b.fusion.grid
        state = self.pairs.setdefault((a.anchor, b.anchor), _PairState())
        match = gated_match(
            Grid.of_arrays(self.spec, ga.i0, ga.j0, value=va, known=ka.astype(np.uint8)),
            Grid.of_arrays(self.spec, gb.i0, gb.j0, value=vb, known=kb.astype(np.uint8)),
            c,
            state.open_floor_from,
        )
        if match is None:
            return  # too little mapped yet: no attempt
        self.alignment_work += match.work
        self.last_attempt = (a.anchor, b.anchor, match.found, match.T, match.reason)
        self.last_conflicts = match.conflicts
        if match.open_floor:
            failed = bool(match.reason)
            state.open_floor_from = int(c.align_open_floor_growth * match.occupied) if failed else 0
        if match.reason:
            self.rejected += 1
            self.rejected_by[match.reason] = self.rejected_by.get(match.reason, 0) + 1
            state.estimates.clear()
            return
        T = match.T
        refused = "vetoed" if self._vetoed(a, b, T) else ""
        if not refused and self._sighting_evidence(
            a.members, compose_all(T, b.members), layers
        ).refutes(c.sighting_refutations):
            refused = "sightings"
        if refused:
            self.rejected += 1
            self.rejected_by[refused] = self.rejected_by.get(refused, 0) + 1
            state.estimates.clear()
            return
        if state.estimates and not _close(
            state.estimates[-1], T, c.align_consistent_m, c.align_consistent_rad
        ):
            state.estimates.clear()
        state.estimates.append(T)
        if len(state.estimates) >= c.align_consistent_needed:
            self._merge(time_s, a, b, T, match.found.score, layers)

    def _merge(
        self,
        time_s: float,
        a: Cluster,
        b: Cluster,
        T_a_b: Pose2,
        score: float,
        layers: dict[str, Grid],
    ) -> None:
        for r, T_b_r in b.members.items():
            T = compose(T_a_b, T_b_r)
            a.members[r] = T
            a.committed[r] = compose(T_a_b, b.committed.get(r, T_b_r))
            a.fusion.set_alignment(r, T, layers[r])
            self.first_merge_s.setdefault(r, time_s)
        self.first_merge_s.setdefault(a.anchor, time_s)
        self.clusters.remove(b)
        self.merges.append(
            MergeRecord(
                time_s,
                a.anchor,
                b.anchor,
                T_a_b,
                score,
                tuple(sorted(b.members)),
                tuple(sorted(r for r in a.members if r not in b.members)),
            )
        )
        self.pairs = {k: v for k, v in self.pairs.items() if b.anchor not in k}

    # --- undoing merges ----------------------------------------------------------------
    def live_merges(self) -> list[MergeRecord]:
        """Accepted merges not undone, oldest first."""
        gone = {id(u.merge) for u in self.undone}
        return [m for m in self.merges if id(m) not in gone]

    def check_merges(self, time_s: float, layers: dict[str, Grid]) -> list[UndoRecord]:
        """Undo every live merge whose two sides' maps now conflict (the gate's agreement test
        on today's maps: the robots that joined against those they joined, as far as both
        are still together); returns them. Newest first, and again after each undo: a
        later merge may have matched on a part that an earlier, wrong one placed."""
        undone: list[UndoRecord] = []
        while (undo := self._first_disagreeing(time_s, layers)) is not None:
            cl = self.cluster_of(undo.merge.source)
            self._split(
                cl,
                [r for r in undo.merge.members if r in cl.members],
                undo.merge.source,
                [r for r in undo.merge.target_members if r in cl.members],
                layers,
            )
            self.undone.append(undo)
            undone.append(undo)
        return undone

    def _first_disagreeing(self, time_s: float, layers: dict[str, Grid]) -> UndoRecord | None:
        for rec in reversed(self.live_merges()):
            cl = self.cluster_of(rec.source)
            group = [r for r in rec.members if r in cl.members]
            side = [r for r in rec.target_members if r in cl.members]
            if not group or not side:
                continue
            conflicts = group_conflicts(cl.fusion, group, side, self.config)
            if conflicts is not None and not _agrees(conflicts, self.config):
                return UndoRecord(time_s, rec, conflicts)
            members = cl.members
            seen = self._sighting_evidence(
                {r: members[r] for r in side}, {r: members[r] for r in group}, layers
            )
            if seen.refutes(self.config.sighting_refutations):
                return UndoRecord(time_s, rec, None, seen)
        return None

    def _sighting_evidence(
        self, a: dict[str, Pose2], b: dict[str, Pose2], layers: dict[str, Grid]
    ) -> Evidence:
        """The robots' sightings of each other, each robot of a against each of b and back,
        with their frames at a's and b's poses (T_frame_robot) in one frame."""
        c = self.config
        total = Evidence()
        if not c.sighting_range_m:
            return total
        for x, T_x in a.items():
            for y, T_y in b.items():
                T_x_y = compose(invert(T_x), T_y)
                for viewer, seen, T in ((x, y, T_x_y), (y, x, invert(T_x_y))):
                    total += self.sightings.evidence(
                        viewer, seen, T, layers[viewer], self.model, c.sighting_range_m
                    )
        return total

    def _split(
        self,
        cl: Cluster,
        group: list[str],
        anchor: str,
        against: list[str],
        layers: dict[str, Grid],
    ) -> None:
        """Take group out of cl as a cluster of its own, in anchor's frame; its poses against
        the robots of against are vetoed."""
        T_anchor_cl = invert(cl.members[anchor])
        for x in group:
            for y in against:
                T_x_y = compose(invert(cl.members[x]), cl.members[y])
                self.vetoed.setdefault((x, y), []).append(T_x_y)
                self.vetoed.setdefault((y, x), []).append(invert(T_x_y))
        new = Cluster(anchor, {}, Fusion(self.spec, self.robots, cl.fusion.model))
        for r in group:
            T_cl_r = cl.members.pop(r)
            T = (0.0, 0.0, 0.0) if r == anchor else compose(T_anchor_cl, T_cl_r)
            committed = cl.committed.pop(r, None)
            new.members[r] = T
            if committed is not None:
                new.committed[r] = compose(T_anchor_cl, committed)
            cl.fusion.remove(r)
            new.fusion.set_alignment(r, T, layers[r])
            self.first_merge_s.pop(r, None)
        if len(cl.members) == 1:
            self.first_merge_s.pop(cl.anchor, None)
        self.clusters.append(new)
        self.pairs = {k: v for k, v in self.pairs.items() if cl.anchor not in k and anchor not in k}

    def _vetoed(self, a: Cluster, b: Cluster, T_a_b: Pose2) -> bool:
        """True when T_a_b places a robot of b where an undone merge had it against one of a
        (within 1 m and 10 deg, the margin test's notion of another hypothesis)."""
        for (x, y), poses in self.vetoed.items():
            if x in a.members and y in b.members:
                T_x_y = compose(compose(invert(a.members[x]), T_a_b), b.members[y])
                if any(_close(T_x_y, v, 1.0, math.radians(10.0)) for v in poses):
                    return True
        return False

    def place_member(self, robot: str, T: Pose2, layer: Grid, box: Box | None) -> None:
        """Place a merged robot's frame at T in its cluster (the joint graph's placement);
        box: the part of its layer that changed since it was fused."""
        cl = self.cluster_of(robot)
        cl.members[robot] = T
        if cl.fusion.alignments.get(robot) != T:
            cl.fusion.set_alignment(robot, T, layer)
        elif box is not None:
            cl.fusion.update(robot, layer, box)

    def refine_members(self, layers: dict[str, Grid], skip: set[str] = frozenset()) -> None:
        """Re-estimate every merged robot's alignment against the rest of its cluster's map
        as that grows; a change re-warps that layer only.

        A refinement stays within the consistency tolerances of the merged (gated) estimate:
        estimates within them were one alignment, and a fit further away follows drift in the
        maps grown since (in a noisy held-out run 0.10 m at the merge became 0.44 m at the
        end). Robots in skip are placed by the joint graph instead."""
        c = self.config
        res = self.spec.resolution_m
        for cl in self.clusters:
            for r in sorted(cl.members):
                if r == cl.anchor or r in skip or not layers[r].shape[0]:
                    continue
                g = cl.fusion.grid
                rest = g["sum"] - g[f"lo:{r}"]
                rest_known = (g["nknown"].astype(np.int16) - g[f"kn:{r}"]) > 0
                occ_rest = classify(rest, rest_known) == OCCUPIED
                layer = layers[r]
                occ_r = classify(layer["value"], layer["known"]) == OCCUPIED
                if occ_rest.sum() < c.align_min_occupied or occ_r.sum() < c.align_min_occupied:
                    continue
                T_old = cl.members[r]
                T_new = refine(T_old, occ_r, layer.i0, layer.j0, occ_rest, g.i0, g.j0, res)
                d = compose(invert(T_old), T_new)
                if (
                    math.hypot(d[0], d[1]) > c.refine_max_change_m
                    or abs(d[2]) > c.refine_max_change_rad
                ):
                    continue  # a jump is not a refinement: keep the committed alignment
                if not _close(
                    cl.committed.get(r, T_new), T_new, c.align_consistent_m, c.align_consistent_rad
                ):
                    continue
                if math.hypot(d[0], d[1]) > 0.005 or abs(d[2]) > 0.0005:
                    cl.members[r] = T_new
                    cl.fusion.set_alignment(r, T_new, layer)


@dataclass(frozen=True)
class Match:
    """One gated alignment attempt of source onto target: T_target_source and why it was
    rejected ("" when accepted; "budget", "score", "margin", "agreement" or "ambiguous")."""

    T: Pose2
    reason: str
    found: Alignment
    work: int
    conflicts: tuple[float, float] | None  # occupied / free conflict shares, when measured
    open_floor: bool = False  # whether the third search ran
    occupied: int = 0  # occupied cells of both maps


def gated_match(
    target: Grid, source: Grid, c: MergerConfig, open_floor_from: int = 0
) -> Match | None:
    """Global search of T_target_source (branch and bound, run again on coarser cells when
    nothing scores the gate: MergerConfig.align_coarse_factor; when nothing that finds is clear
    of its rivals, once more with walls on the target's open floor counted against a pose:
    align_free_penalty; then refinement) through the gate: score, margin over the best
    hypothesis outside 1 m and 10 deg, overlap, agreement of occupied and free cells, and the
    margin again with every pose scored over its overlap only
    (gridmap.alignment.overlap_ambiguity: a map one room along in a row of identical rooms).
    None when either map has too few occupied cells to try.

    target, source : grids with "value" (log-odds units) and "known" channels.
    open_floor_from : the third search runs only once the two maps together hold this many
        occupied cells.
    """
    classes_t = classify(target["value"], target["known"])
    occ_t = classes_t == OCCUPIED
    occ_s = classify(source["value"], source["known"]) == OCCUPIED
    n_t, n_s = int(occ_t.sum()), int(occ_s.sum())
    if n_t < c.align_min_occupied or n_s < c.align_min_occupied:
        return None
    occupied = n_t + n_s
    res = target.spec.resolution_m
    maps = (occ_s, source.i0, source.j0, occ_t, target.i0, target.j0, res)
    found = align(
        *maps, min_score=c.align_min_score, min_margin=c.align_min_margin, budget=c.align_budget
    )
    work, floor = found.work, c.align_min_score
    partial = not found.exhausted and found.score < floor and c.align_coarse_factor > 0
    if partial:  # a partial overlap, maybe: see align_coarse_factor
        floor = c.align_coarse_min_score
        found = align(
            *maps,
            coarse_factor=c.align_coarse_factor,
            min_score=floor,
            min_margin=c.align_min_margin,
            budget=c.align_budget,
        )
        work += found.work
    unclear = found.score < floor or found.second_score is not None
    open_floor = (
        partial
        and not found.exhausted
        and unclear
        and c.align_free_penalty > 0
        and occupied >= open_floor_from
    )
    if open_floor:
        # A small overlap, maybe, in a building of look-alike parts: see align_free_penalty.
        floor = c.align_open_floor_min_score
        found = align(
            *maps,
            min_score=floor,
            min_margin=c.align_min_margin,
            budget=c.align_budget,
            target_free=_firmly_free(classes_t, target["value"], c),
            free_penalty=c.align_free_penalty,
        )
        work += found.work
    reason = (
        "budget"
        if found.exhausted
        else "score"
        if found.score < floor
        else "margin"
        if found.second_score is not None
        else ""
    )
    T, conflicts = found.T, None
    if not reason:
        T = refine(found.T, *maps)
        agrees, conflicts = _agreement(target, source, T, c)
        reason = "" if agrees else "agreement"
    if not reason:
        reason = _ambiguity(target, source, T, conflicts, maps, partial, c)
    return Match(T, reason, found, work, conflicts, open_floor, occupied)


def _ambiguity(
    target: Grid,
    source: Grid,
    T: Pose2,
    conflicts: tuple[float, float],
    maps: tuple,
    partial: bool,
    c: MergerConfig,
) -> str:
    """The gate's last verdict on T: "score" when a partial find does not fit its overlap,
    "ambiguous" when a rival fits as well over its own overlap and does not conflict with the
    target clearly more than T (align_rival_conflict_ratio; up to MAX_DISMISSED_RIVALS such
    rivals are set aside in turn), else "". maps: gated_match's (occ_s, i0_s, j0_s, occ_t,
    i0_t, j0_t, resolution_m)."""
    occ_s, i0_s, j0_s, occ_t, i0_t, j0_t, res = maps
    bar = c.align_rival_conflict_ratio * max(conflicts[0], RIVAL_CONFLICT_FLOOR)
    dismissed: list[Pose2] = []
    for _ in range(MAX_DISMISSED_RIVALS + 1):
        amb = overlap_ambiguity(
            T,
            occ_s,
            i0_s,
            j0_s,
            occ_t,
            target["known"],
            i0_t,
            j0_t,
            res,
            dismissed=tuple(dismissed),
        )
        if partial and amb.score < c.align_min_score:  # a partial find must fit its overlap
            return "score"
        if amb.rival_score is None or amb.rival_score < amb.score - c.align_min_margin:
            return ""
        rival = refine(amb.rival_pose, *maps)
        _, rival_conflicts = _agreement(target, source, rival, c)
        if rival_conflicts is None or rival_conflicts[0] < bar:
            return "ambiguous"
        dismissed.append(amb.rival_pose)
    return "ambiguous"


def _agreement(
    target: Grid, source: Grid, T: Pose2, c: MergerConfig
) -> tuple[bool, tuple[float, float] | None]:
    """Gate: enough overlap, and occupied and free cells of source agree with target there.

    Returns (agrees, (occupied conflict share, free conflict share) or None without overlap).
    """
    h, w = target.shape
    lo = np.zeros((h, w), np.int16)
    kn = np.zeros((h, w), np.uint8)
    warp_box(source, T, lo, kn, target.i0, target.j0, (0, h), (0, w))
    conflicts = map_conflicts(target["value"], target["known"], lo, kn, c)
    return conflicts is not None and _agrees(conflicts, c), conflicts


def group_conflicts(
    fusion: Fusion, group: list[str], against: list[str], c: MergerConfig
) -> tuple[float, float] | None:
    """map_conflicts of the group's robots' layers (as source) against the layers of the
    robots against (as target), both as placed in the fusion's frame."""
    g = fusion.grid

    def summed(robots: list[str]) -> tuple[np.ndarray, np.ndarray]:
        value = np.zeros(g.shape, np.int32)
        known = np.zeros(g.shape, bool)
        for r in robots:
            value += g[f"lo:{r}"]
            known |= g[f"kn:{r}"] > 0
        return value, known

    return map_conflicts(*summed(against), *summed(group), c)


def map_conflicts(
    target_value: np.ndarray,
    target_known: np.ndarray,
    source_value: np.ndarray,
    source_known: np.ndarray,
    c: MergerConfig,
) -> tuple[float, float] | None:
    """(occupied conflict share, free conflict share) of source against target on one lattice,
    None when they overlap in fewer than align_min_overlap_cells.

    A conflict is a disagreement more than one cell away from agreement, so the cell-level
    jitter of two maps of the same wall does not count; target free space counts only where it
    was seen free twice (one long ray through a window or an open door marks free a cell the
    other robot saw as a wall)."""
    cls_a = classify(target_value, target_known)
    cls_b = classify(source_value, source_known)
    both = (cls_a != 0) & (cls_b != 0)
    if int(both.sum()) < c.align_min_overlap_cells:
        return None
    b_occ = both & (cls_b == OCCUPIED)
    b_free = both & (cls_b == FREE)
    near = np.ones((3, 3), dtype=bool)
    near_occupied = ndimage.binary_dilation(cls_a == OCCUPIED, near)
    a_free_far = _firmly_free(cls_a, target_value, c) & ~near_occupied
    a_occ_far = (cls_a == OCCUPIED) & ~ndimage.binary_dilation(cls_a == FREE, near)
    return (
        float((b_occ & a_free_far).sum() / max(1, int(b_occ.sum()))),
        float((b_free & a_occ_far).sum() / max(1, int(b_free.sum()))),
    )


def _firmly_free(classes: np.ndarray, value: np.ndarray, c: MergerConfig) -> np.ndarray:
    """Cells classified free and seen free twice (value at most align_conflict_free_at)."""
    return (classes == FREE) & (value <= c.align_conflict_free_at)


def _agrees(conflicts: tuple[float, float], c: MergerConfig) -> bool:
    return (
        conflicts[0] <= c.align_max_occupied_conflict and conflicts[1] <= c.align_max_free_conflict
    )


def compose_all(T: Pose2, members: dict[str, Pose2]) -> dict[str, Pose2]:
    """Each member's frame T_b_r carried into frame a by T = T_a_b."""
    return {r: compose(T, T_b_r) for r, T_b_r in members.items()}


def _close(a: Pose2, b: Pose2, tol_m: float, tol_rad: float) -> bool:
    d = compose(invert(a), b)
    return math.hypot(d[0], d[1]) <= tol_m and abs(d[2]) <= tol_rad
