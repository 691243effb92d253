"""The merger core: messages in, messages out, no I/O.

Per robot a layer mirrors its map (rebuilt from deltas by sequence number: of the map itself, or
of its submaps placed at the poses it sends, merger.robot_maps); the global map is
the clamped sum of the warped layers; every assignment period frontiers are found and assigned;
goals go back in each robot's own frame.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from fleetmap.gridmap.cells import FREE, LOGODDS_MODEL, OCCUPIED, CellModel
from fleetmap.gridmap.delta import CellPatch, patch_from_cells
from fleetmap.gridmap.frontiers import cell_centres_m
from fleetmap.gridmap.grid import Grid, GridSpec, nonzero_box
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.transform import IDENTITY, Pose2, apply, compose, invert
from fleetmap.merger.assignment import AssignmentProblem, Candidate, frontier_candidates
from fleetmap.merger.clusters import Cluster, MergeGraph
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.fusion import Fusion
from fleetmap.merger.joint_graph import JointGraph, RobotSubmaps, moves, placement
from fleetmap.merger.robot_maps import RobotMap
from fleetmap.merger.strategies import make_strategy
from fleetmap.transport.messages import (
    Ack,
    Delta,
    ForwardedScan,
    Goal,
    MapUpdate,
    PoseEstimate,
    Status,
)

# Robots that failed to reach a target before it is set aside for all: one robot's failure may
# be its own (a teammate in the way, its own map), a second one's says the target is the trouble.
UNREACHABLE_FOR_ALL = 2
LIFT_AFTER_GROWTH = 1.1  # set-asides lifted again once the map has 10 % more known cells


def known_box(nknown: np.ndarray, margin: int, align: int) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the cells known to any robot plus margin cells, with r0 and c0
    multiples of align (so coarse planning cells stay where they were); None if none known."""
    box = nonzero_box(nknown)
    if box is None:
        return None
    h, w = nknown.shape
    r0 = max(0, (box[0] - margin) // align * align)
    c0 = max(0, (box[2] - margin) // align * align)
    return r0, min(h, box[1] + margin), c0, min(w, box[3] + margin)


# A delta's seq wins over every older one cell by cell, so one far ahead would hold its cells
# against everything the robot sends after it. A robot sends one delta (or a few, split to fit
# its link) per publish period; even a robot out of reach for hours stays far below this.
MAX_SEQ_AHEAD = 10_000


class SeqAheadError(ValueError):
    """A delta whose seq jumps implausibly far ahead of its robot's newest: refused."""


class Merger:
    """Fuses the robots' maps and coordinates their exploration.

    Parameters
    ----------
    robots : robot ids.
    config : merger settings.
    tick_s : sim tick [s].
    T_global_r : known start poses (T_global_r per robot), or None for unknown starts: then
        the robots' maps are aligned as they grow (merger.clusters) and the global frame is the
        first robot's start frame.
    model : the robots' cell model (log-odds unless a study compares models).
    scans : the robots forward their scans (encoding "scan") instead of map deltas: each layer
        is then a grid the merger integrates them into.
    """

    def __init__(
        self,
        robots: list[str],
        config: MergerConfig,
        tick_s: float,
        T_global_r: dict[str, Pose2] | None,
        model: CellModel = LOGODDS_MODEL,
        scans: bool = False,
    ):
        if T_global_r is None and model is not LOGODDS_MODEL:
            raise ValueError(
                f"unknown starts (map alignment) need the logodds cell model, not {model.name}"
            )
        self.robots = list(robots)
        self.config = config
        self.tick_s = tick_s
        self.model = model
        spec = GridSpec(config.resolution_m)
        self.maps = {r: RobotMap(spec, model, scans) for r in robots}
        self.integrators = {r: ScanIntegrator(model) for r in robots} if scans else {}
        self.graph = MergeGraph(self.robots, spec, config, T_global_r, model)
        self.joint = JointGraph() if config.joint_graph else None
        self.known_starts = T_global_r is not None  # known alignments are never re-estimated
        self.align_every = max(1, round(config.align_period_s / tick_s))
        self.refine_every = max(1, round(config.refine_period_s / tick_s))
        self.pending_acks: dict[str, list[int]] = {r: [] for r in robots}
        self.newest_seq: dict[str, int] = {r: -1 for r in robots}
        self.dirty_box: dict[str, list[int] | None] = {r: None for r in robots}
        self.poses: dict[str, Pose2 | None] = {r: None for r in robots}
        self.newest_data_tick: dict[str, int] = {r: -1 for r in robots}  # staleness of layers
        self.states: dict[str, str] = {r: "idle" for r in robots}
        self.goal_ids: dict[str, int] = {r: -1 for r in robots}  # current goal, -1 none
        self.status_goal: dict[str, int] = {r: -1 for r in robots}  # goal its status names
        self.finished = False  # exploration declared over: no more assignment
        self.paused = False  # an operator paused exploration: the robots stand, no goals
        self.paused_ticks = 0
        self._goals_issued: dict[str, int] = {r: 0 for r in robots}
        self.targets: dict[str, tuple[float, float] | None] = {r: None for r in robots}
        # Frontiers near these targets are not offered to the robot. A target is set aside for
        # the robot that reached it or gave it up (gave_up), and for every robot of its cluster
        # once UNREACHABLE_FOR_ALL of them gave it up, or once one reached it after driving
        # there from farther than set_aside_radius_m (sent_from_m): a sensor came and stood
        # there, and what is left is what no sensor resolves from there. A target sent within
        # that radius of the robot is a frontier at its feet, which standing there had not
        # resolved; banning those for all set aside every frontier around the start of a
        # 4-robot run (see _lift_set_asides).
        self.set_aside: dict[str, list[tuple[float, float]]] = {r: [] for r in robots}
        self.gave_up: dict[str, list[tuple[float, float]]] = {r: [] for r in robots}
        self.sent_from_m: dict[str, float] = {r: math.inf for r in robots}
        # The frontier a robot's goal looks at, when the goal is a place to see it from.
        self.looking_at: dict[str, tuple[float, float] | None] = {r: None for r in robots}
        # Frontiers no path reaches that a robot went to look at: never offered again (a look
        # reveals what it can; each further one a little more, at the cost of a drive).
        self.looked_at: list[tuple[float, float]] = []
        # Known cells of a cluster's map (by anchor) when its set-asides were last lifted; see
        # _lift_set_asides.
        self.lifted_at_known: dict[str, int] = {}
        self.set_aside_lifts = 0
        # Targets a robot was moved off for one elsewhere, with how often, and those deferred
        # for it until its current goal ends (see _flip_flop).
        self.taken_off: dict[str, list[list]] = {r: [] for r in robots}
        self.deferred: dict[str, list[tuple[float, float]]] = {r: [] for r in robots}
        self.flips_deferred = 0
        # Every goal sent and every goal's end: (t_s, robot, goal_id, event, x_m, y_m), the
        # target in the robot's cluster frame; event "sent", "stop", "reached", "unreachable",
        # "lost" (the robot went with it) or "paused" (exploration was paused).
        self.goal_log: list[tuple[float, str, int, str, float, float]] = []
        self.assign_every = max(1, round(config.assign_period_s / tick_s))
        self.map_every = config.map_every_ticks(tick_s)
        self.strategy = make_strategy(config.strategy, config)
        self.assign_compute_s = 0.0  # wall time in assignment (a compute-time figure)
        self.rounds_without_frontier = 0
        self.lost: dict[str, int] = {}  # robots that went, with the tick they first went at
        self.entered: dict[str, list[int]] = {}  # robots that entered after tick 0: their ticks
        # Robots out of the run now: gone (dropped), or yet to join (run.joins).
        self.away: set[str] = set()
        self.pose_ticks: dict[str, int] = {r: -1 for r in robots}  # tick of poses[r]
        self.cells_applied = 0
        self.n_frontiers = 0
        # The main cluster's frontier cells at the last assignment, (N, 2) centres [m] in the
        # global frame (the live views show them).
        self.frontier_xy_m = np.zeros((0, 2))
        # An invariant of exploration, checked every round: seconds each robot held no goal
        # while a frontier was reachable for it on its cluster's map (set-asides aside).
        self.idle_with_frontier_s: dict[str, float] = {r: 0.0 for r in robots}

    # --- messages in ---------------------------------------------------------------------
    def on_delta(self, d: Delta, ack: bool = True) -> None:
        """Apply a delta; ValueError (nothing applied) when it does not fit the cell model.
        ack False: a snapshot's chunk, which no robot waits to have acknowledged."""
        if self.integrators:
            raise ValueError(f"a map delta of {d.robot}, but the run forwards scans")
        if (d.misses is not None) != self.model.has_misses:
            raise ValueError(
                f"delta of {d.robot} {'has' if d.misses is not None else 'lacks'} "
                f"misses; the {self.model.name} cell model "
                f"{'needs' if self.model.has_misses else 'has'} none"
            )
        if ack and d.seq > self.newest_seq[d.robot] + MAX_SEQ_AHEAD:
            raise SeqAheadError(
                f"delta seq {d.seq} of {d.robot} is more than {MAX_SEQ_AHEAD} "
                f"ahead of its newest, {self.newest_seq[d.robot]}"
            )
        value = d.value if d.value_step == 1 else d.value.astype(np.int16) * d.value_step
        patch = CellPatch(d.i_min, d.j_min, d.width, d.height, d.index, value, d.known, d.misses)
        applied, box = self.maps[d.robot].apply(patch, d.seq, d.submap, d.submap_poses)
        self.newest_seq[d.robot] = max(self.newest_seq[d.robot], d.seq)
        self.cells_applied += applied
        if ack:
            self.pending_acks[d.robot].append(d.seq)
        self._touched(d.robot, None if box is None else list(box), d.tick, d.pose)

    def on_fscan(self, s: ForwardedScan) -> None:
        """Integrate a robot's forwarded scan into its layer, as the robot did."""
        if s.robot not in self.integrators:
            raise ValueError(f"a forwarded scan of {s.robot}, but the run sends map deltas")
        layer = self.maps[s.robot].base
        x, y, _ = s.pose
        self.cells_applied += self.integrators[s.robot].integrate(
            layer, *s.pose, s.ranges_m(), s.angles_rad(), s.max_range_m, s.no_return_m
        )
        res = layer.spec.resolution_m
        r = s.max_range_m
        self._touched(
            s.robot,
            [
                math.floor((x - r) / res) - 1,
                math.floor((y - r) / res) - 1,
                math.floor((x + r) / res) + 2,
                math.floor((y + r) / res) + 2,
            ],
            s.tick,
            s.pose,
        )

    def _touched(self, robot: str, box: list[int] | None, tick: int, pose: Pose2) -> None:
        """A layer changed in lattice box (i_min, j_min, i_end, j_end; None: no cell) with
        data of tick."""
        old = self.dirty_box[robot]
        if box is not None:
            self.dirty_box[robot] = (
                box
                if old is None
                else [
                    min(old[0], box[0]),
                    min(old[1], box[1]),
                    max(old[2], box[2]),
                    max(old[3], box[3]),
                ]
            )
        self._newest_pose(robot, tick, pose)
        self.newest_data_tick[robot] = max(self.newest_data_tick[robot], tick)

    @property
    def layers(self) -> dict[str, Grid]:
        """Each robot's map in its own frame, as its deltas made it (merger.robot_maps)."""
        return {r: m.layer for r, m in self.maps.items()}

    def on_pose(self, p: PoseEstimate) -> None:
        self._newest_pose(p.robot, p.tick, p.pose)
        self.graph.sightings.observe(p.robot, p.tick, p.pose, p.seen)

    def _newest_pose(self, robot: str, tick: int, pose: Pose2) -> None:
        """Keep the pose of the newest tick (a resent delta may arrive after a newer pose)."""
        if tick >= self.pose_ticks[robot]:
            self.poses[robot] = pose
            self.pose_ticks[robot] = tick

    def on_status(self, s: Status) -> None:
        self.states[s.robot] = s.state
        self.status_goal[s.robot] = s.goal_id
        if s.goal_id != self.goal_ids[s.robot] or s.goal_id < 0:
            return
        target = self.targets[s.robot]
        if s.state in ("unreachable", "reached") and target is not None:
            self._log_goal(s.tick, s.robot, s.goal_id, s.state, target)
            self.set_aside[s.robot].append(target)
            # A frontier looked at from a place is not offered again from the next place that
            # sees it: once, by any robot, is enough.
            if self.looking_at[s.robot] is not None:
                self.looked_at.append(self.looking_at[s.robot])
            if s.state == "unreachable":
                self.gave_up[s.robot].append(target)
            team = self.graph.cluster_of(s.robot).members  # the robots of the target's frame
            failed = [r for r in team if not self._clear_of(target, self.gave_up[r])]
            came = self.sent_from_m[s.robot] > self.config.set_aside_radius_m
            if (s.state == "reached" and came) or len(failed) >= UNREACHABLE_FOR_ALL:
                for r in team:
                    if r != s.robot:
                        self.set_aside[r].append(target)
            self.targets[s.robot] = None
            self.looking_at[s.robot] = None
            self.deferred[s.robot] = []

    def resume_robot(self, status: Status) -> None:
        """After a restart: the robot's state and goal as its snapshot gave them. Its goal's
        target is not known here, so it counts as none; new goal ids go on from its own, so
        the robot takes the next goal as new."""
        self.states[status.robot] = status.state
        self.status_goal[status.robot] = status.goal_id
        self._goals_issued[status.robot] = max(self._goals_issued[status.robot], status.goal_id)

    def drop_robot(self, robot: str, k: int) -> None:
        """The robot is gone (its liveliness token went at tick k): it gets no more goals or
        acks and its goal is free for the others; its layer stays in the map, so nothing it
        mapped is lost, and its body stays where it stopped, an obstacle in everyone's map."""
        if robot in self.away:
            return
        self.away.add(robot)
        self.lost.setdefault(robot, k)
        self.states[robot] = "lost"
        if self.goal_ids[robot] >= 0 and self.targets[robot] is not None:
            self._log_goal(k, robot, self.goal_ids[robot], "lost", self.targets[robot])
        self.targets[robot] = None
        self.looking_at[robot] = None
        self.goal_ids[robot] = -1
        self.pending_acks[robot] = []

    def set_paused(self, paused: bool) -> None:
        """Pause exploration (at the next tick every robot is stopped and gets no goal until
        it resumes) or resume it (the next assignment round assigns them all)."""
        self.paused = paused

    def _stop_all(self, k: int) -> list:
        """Stop every robot that holds a goal (exploration paused)."""
        out = []
        for r in self.robots:
            if self.goal_ids[r] >= 0 and r not in self.away:
                if self.targets[r] is not None:
                    self._log_goal(k, r, self.goal_ids[r], "paused", self.targets[r])
                self.targets[r] = None
                self.looking_at[r] = None
                self.goal_ids[r] = -1
                out.append((r, "goal", Goal(r, k, -1, 0.0, 0.0)))
        return out

    def await_robot(self, robot: str) -> None:
        """The robot joins later (run.joins): out of the run, and of assignment, till then."""
        self.away.add(robot)
        self.states[robot] = "absent"

    def enter_robot(self, robot: str, k: int) -> None:
        """The robot is in the run again from tick k (it joined late, or its agent is back
        after a crash or a freeze): idle, with no goal, so the next round assigns it."""
        if robot not in self.away:
            return
        self.away.discard(robot)
        self.entered.setdefault(robot, []).append(k)
        self.states[robot] = "idle"
        self.status_goal[robot] = -1

    # --- one tick ------------------------------------------------------------------------
    def tick(self, k: int) -> tuple[list[tuple[str, str, object]], bool, MapUpdate | None]:
        """Handle tick k: acks, and on their periods fusion, assignment and the map stream.

        Returns ([(robot, channel, message), ...], exploration over, map update or None).
        """
        out: list[tuple[str, str, object]] = []
        for r in self.robots:
            if self.pending_acks[r]:
                out.append((r, "ack", Ack(r, k, np.array(self.pending_acks[r], dtype=np.int64))))
                self.pending_acks[r] = []
        explored = False
        if len(self.graph.clusters) > 1 and k % self.align_every == 0:
            self._fuse()
            before = self._anchors()
            self.graph.try_merges(k * self.tick_s, self.layers)
            self._forget_old_frames(before)
        if (
            (not self.known_starts or self.joint is not None)
            and k % self.refine_every == 0
            and k > 0
            and any(len(c.members) > 1 for c in self.graph.clusters)
        ):
            self._fuse()
            if not self.known_starts:  # known alignments are never re-estimated
                self._check_merges(k)
            if self.joint is not None:
                self._optimise_jointly()
        if self.finished:
            explored = True
        elif self.paused:
            out += self._stop_all(k)
            self.paused_ticks += 1
        elif k % self.assign_every == 0:
            self._fuse()
            t0 = time.perf_counter()
            goals, explored = self._assign(k)
            self.assign_compute_s += time.perf_counter() - t0
            out += goals
            self.finished = explored
        update = None
        if k % self.map_every == 0:
            self._fuse()
            update = self._map_update(k)
        return out, explored, update

    def _check_merges(self, k: int) -> None:
        """Undo merges whose maps came to disagree, then refine the merged robots' frames."""
        before = self._anchors()
        for undo in self.graph.check_merges(k * self.tick_s, self.layers):
            if self.joint is not None:
                self.joint.forget(set(undo.merge.members), set(undo.merge.target_members))
        self._forget_old_frames(before)
        self.graph.refine_members(self.layers, skip=self._jointly_placed())

    def _jointly_placed(self) -> set[str]:
        """Robots whose submaps the joint graph places."""
        return {r for r, m in self.maps.items() if m.corrections}

    def _optimise_jointly(self) -> None:
        """Match submaps across each cluster's robots, optimise its joint graph, and place
        every submap where it puts it (merger.joint_graph)."""
        for cl in list(self.graph.clusters):
            merged = {cl.anchor: IDENTITY, **cl.committed}  # the frames as merged
            robots = {
                r: RobotSubmaps(m.submaps, m.poses, T, m.corrections, merged.get(r))
                for r, T in cl.members.items()
                if (m := self.maps[r]).sends_submaps
            }
            if len(robots) < 2:
                continue
            order = [cl.anchor] + [r for r in self.robots if r in robots and r != cl.anchor]
            self.joint.search(robots, order)
            for r, fitted in (self.joint.optimise(robots, order) or {}).items():
                if not moves(robots[r], fitted, self.joint.config):
                    continue
                T, corrections = placement(robots[r], fitted)
                box = self.maps[r].correct(corrections)
                self.graph.place_member(r, T, self.layers[r], box)

    def start_alignments(self) -> dict[str, Pose2]:
        """T_global_r at each merged robot's start: its frame in the main cluster, with the
        joint graph's correction of its first submap (its frame alone, without one)."""
        return self.cluster_start_alignments()[self.graph.main.anchor]

    def cluster_start_alignments(self) -> dict[str, dict[str, Pose2]]:
        """For each cluster, by its anchor: T_anchor_r at each member's start (as
        start_alignments, in the anchor's frame). Robots merged with each other but not into
        the main cluster are here too."""
        return {
            cl.anchor: {
                r: compose(T, self.maps[r].start_correction()) for r, T in cl.members.items()
            }
            for cl in self.graph.clusters
        }

    def sent_layers(self) -> dict[str, Grid]:
        """Each robot's map as it sent it (the layers, but for the joint graph's corrections)."""
        return {r: m.sent_layer() for r, m in self.maps.items()}

    def _anchors(self) -> dict[str, str]:
        return {r: self.graph.cluster_of(r).anchor for r in self.robots}

    def _forget_old_frames(self, anchors_before: dict[str, str]) -> None:
        """A robot whose frame changed (a merge, or one undone) keeps no target in the old."""
        for r in self.robots:
            if self.graph.cluster_of(r).anchor != anchors_before[r]:
                self.targets[r] = None
                self.looking_at[r] = None
                self.set_aside[r] = []
                self.gave_up[r] = []
                self.taken_off[r] = []
                self.deferred[r] = []

    @property
    def fusion(self) -> Fusion:
        """The global map: the fused map of the cluster holding the first robot."""
        return self.graph.main.fusion

    def _fuse(self) -> None:
        for r in self.robots:
            box = self.dirty_box[r]
            if box is not None:
                self.graph.update_layer(r, self.layers[r], tuple(box))
                self.dirty_box[r] = None

    def global_pose(self, robot: str) -> Pose2 | None:
        """The robot's pose in the global frame, once its map is merged into the main
        cluster's (None before, or with no pose yet)."""
        pose = self.poses[robot]
        members = self.graph.main.members
        if pose is None or robot not in members:
            return None
        return compose(members[robot], pose)

    def global_xy(self, robot: str) -> tuple[float, float] | None:
        """The robot's position in its cluster's frame (the global frame for the main one)."""
        pose = self.poses[robot]
        if pose is None:
            return None
        g = compose(self.graph.cluster_of(robot).members[robot], pose)
        return g[0], g[1]

    def _assign(self, k: int) -> tuple[list, bool]:
        """Assign frontiers in every cluster on its own map; explored when none is left."""
        out: list = []
        anything = False
        self.n_frontiers = 0
        for cluster in list(self.graph.clusters):
            goals, found = self._assign_cluster(k, cluster)
            out += goals
            anything |= found
        self.rounds_without_frontier = 0 if anything else self.rounds_without_frontier + 1
        explored = (
            k * self.tick_s >= self.config.min_explore_time_s
            and self.rounds_without_frontier >= self.config.end_after_rounds
        )
        return out, explored

    def _assign_cluster(self, k: int, cluster: Cluster) -> tuple[list, bool]:
        c = self.config
        fusion = cluster.fusion
        robots_xy = {
            r: xy
            for r in self.robots
            if r in cluster.members and r not in self.away and (xy := self.global_xy(r)) is not None
        }
        box = known_box(
            fusion.grid["nknown"], margin=2 * c.planning_factor, align=c.planning_factor
        )
        if not robots_xy or box is None:
            return [], False
        # Plan inside the known cells' box: the grids' windows reach a sensor range beyond
        # what was ever seen, and no frontier or useful path lies out there.
        i0, j0 = fusion.grid.i0 + box[2], fusion.grid.j0 + box[0]
        classes = fusion.classes(box)
        frontiers, cands = self._candidates(classes, i0, j0, robots_xy)
        self.n_frontiers += len(frontiers)
        if cluster is self.graph.main:
            self.frontier_xy_m = cell_centres_m(frontiers, i0, j0, c.resolution_m)
        # Frontiers a path reaches come first; a place to look at a frontier no path reaches
        # from is offered only to a robot that has nothing else left (or only frontiers
        # deferred for it), so it finishes the faces and pockets of furniture rather than
        # walking between them while rooms wait.
        views = {r: [x for x in found if x.seen_xy is not None] for r, found in cands.items()}
        cands = {r: [x for x in found if x.seen_xy is None] for r, found in cands.items()}
        reachable = {r: list(x) for r, x in cands.items()}
        self._drop_set_aside(cands)
        if any(reachable.values()) and not any(cands.values()) and self._lift_set_asides(cluster):
            cands = {r: list(x) for r, x in reachable.items()}
            self._drop_set_aside(cands)
        self._drop_set_aside(views)
        for r in views:  # a pocket is looked at once, by one robot
            others = [xy for o, xy in self.looking_at.items() if o != r and xy is not None]
            views[r] = [
                x
                for x in views[r]
                if self._clear_of(x.seen_xy, self.looked_at) and self._clear_of(x.seen_xy, others)
            ]
        cands = {r: self._undeferred(r, cands[r]) or views[r] or cands[r] for r in cands}
        res = c.resolution_m
        frontier_xy = [
            ((i0 + f.centroid_rc[1] + 0.5) * res, (j0 + f.centroid_rc[0] + 0.5) * res)
            for f in frontiers
        ]
        chosen = self.strategy.assign(
            AssignmentProblem(
                cands,
                frontier_xy,
                [f.size for f in frontiers],
                self.targets,
                classes,
                i0,
                j0,
                res,
                [(f.rows, f.cols) for f in frontiers],
            )
        )
        out = []
        for r in self.robots:
            if r not in robots_xy:
                continue
            cand = chosen.get(r)
            if cand is None:
                if self.goal_ids[r] >= 0:  # nothing left for it: stop
                    self._log_goal(k, r, self.goal_ids[r], "stop", self.targets[r])
                    self.targets[r] = None
                    self.looking_at[r] = None
                    self.goal_ids[r] = -1
                    out.append((r, "goal", Goal(r, k, -1, 0.0, 0.0)))
                continue
            cur = self.targets[r]
            looking = self.looking_at[r]
            if (
                cur is not None
                and looking is not None
                and cand.seen_xy is not None
                and math.dist(looking, cand.seen_xy) < c.set_aside_radius_m
            ):
                cand = dataclasses.replace(cand, target_xy=cur)  # the place it goes to sees it
            if cur is not None and math.dist(cur, cand.target_xy) < 0.3:
                if self.status_goal[r] != self.goal_ids[r]:  # lost on the link: send it again
                    local = apply(invert(cluster.members[r]), *cur)
                    out.append((r, "goal", Goal(r, k, self.goal_ids[r], local[0], local[1])))
                continue
            if self._flip_flop(r, cur, cand.target_xy):
                continue  # it keeps its current goal, the other one deferred
            self.targets[r] = cand.target_xy
            self.looking_at[r] = cand.seen_xy
            self.sent_from_m[r] = math.dist(robots_xy[r], cand.target_xy)
            self._goals_issued[r] += 1
            self.goal_ids[r] = self._goals_issued[r]
            self._log_goal(k, r, self.goal_ids[r], "sent", cand.target_xy)
            local = apply(invert(cluster.members[r]), *cand.target_xy)
            out.append((r, "goal", Goal(r, k, self.goal_ids[r], local[0], local[1])))
        for r in robots_xy:
            if reachable[r] and self.goal_ids[r] < 0:
                self.idle_with_frontier_s[r] += self.assign_every * self.tick_s
        return out, any(cands.values())

    def _candidates(
        self, classes: np.ndarray, i0: int, j0: int, robots_xy: dict[str, tuple[float, float]]
    ) -> tuple[list, dict[str, list[Candidate]]]:
        """Frontiers of a class map (robot bodies cleared) and each robot's candidates."""
        c = self.config
        self._clear_robot_bodies(classes, robots_xy, i0, j0)
        return frontier_candidates(
            classes,
            i0,
            j0,
            c.resolution_m,
            robots_xy,
            c.frontier_min_cells,
            c.planning_factor,
            c.robot_radius_m,
            c.inflation_m,
            c.unknown_cost,
            c.view_radius_m,
        )

    def _drop_set_aside(self, cands: dict[str, list[Candidate]]) -> None:
        for r in cands:
            kept = [x for x in cands[r] if self._clear_of(x.target_xy, self.set_aside[r])]
            # A deferral only defers: alone, they count again.
            cands[r] = self._undeferred(r, kept) or kept

    def _undeferred(self, robot: str, found: list[Candidate]) -> list[Candidate]:
        """found less the targets deferred for robot. A robot moved off a frontier that comes
        and goes goal_flip_limit times looks at a pocket rather than go back to it: offered
        alone, it would send the robot back and forth between the two for good."""
        return [x for x in found if self._clear_of(x.target_xy, self.deferred[robot])]

    def _lift_set_asides(self, cluster: Cluster) -> bool:
        """Every reachable frontier of the cluster is set aside: lift its robots' set-asides
        (True) if its map has grown by LIFT_AFTER_GROWTH since they were last lifted, else
        False and exploration may end. Set-asides were decided on a smaller map: robots that
        started together set aside every frontier around the start in seconds, and Stage's
        hospital_section (seed 4, 4 robots) ended "explored" at 0.07 coverage."""
        known = int(np.count_nonzero(cluster.fusion.grid["nknown"]))
        if known < LIFT_AFTER_GROWTH * self.lifted_at_known.get(cluster.anchor, 0):
            return False
        self.lifted_at_known[cluster.anchor] = known
        self.set_aside_lifts += 1
        for r in cluster.members:
            self.set_aside[r], self.gave_up[r], self.deferred[r] = [], [], []
        return True

    def _log_goal(
        self, k: int, robot: str, goal_id: int, event: str, xy: tuple[float, float] | None
    ) -> None:
        x, y = xy if xy is not None else (math.nan, math.nan)
        self.goal_log.append((round(k * self.tick_s, 3), robot, goal_id, event, x, y))

    def _flip_flop(
        self, robot: str, current: tuple[float, float] | None, new: tuple[float, float]
    ) -> bool:
        """Record that robot is moved off its current target for new; True, with new deferred
        for the robot until its current goal ends (reached or unreachable), when it has one and
        was moved off new goal_flip_limit times already. A frontier that comes and goes as the
        robot nears it (a wall its rays graze from afar, seen closed from near) would otherwise
        send it back and forth between two targets for good."""
        radius = self.config.set_aside_radius_m
        if any(math.dist(new, d) < radius for d in self.deferred[robot]):
            return False  # offered while deferred: nothing else is left for the robot
        history = self.taken_off[robot]
        back = next((h for h in history if math.dist(h[0], new) < radius), None)
        if current is not None and back is not None and back[1] >= self.config.goal_flip_limit:
            self.deferred[robot].append(new)
            self.flips_deferred += 1
            return True
        if current is not None and math.dist(current, new) >= radius:  # not one that moved
            left = next((h for h in history if math.dist(h[0], current) < radius), None)
            if left is None:
                history.append([current, 1])
            else:
                left[1] += 1
        return False

    def _clear_of(self, xy: tuple[float, float], points: list[tuple[float, float]]) -> bool:
        return all(math.dist(xy, p) > self.config.set_aside_radius_m for p in points)

    def _clear_robot_bodies(self, classes: np.ndarray, robots_xy: dict, i0: int, j0: int) -> None:
        """Robots see each other as obstacles; for planning, the discs where robots stand now
        are not obstacles (they move), so no robot is boxed in by a teammate's view of it."""
        res = self.config.resolution_m
        radius = self.config.robot_radius_m + 0.1
        n = int(math.ceil(radius / res))
        h, w = classes.shape
        for x, y in robots_xy.values():
            r, c = int(math.floor(y / res)) - j0, int(math.floor(x / res)) - i0
            r0, r1, c0, c1 = max(r - n, 0), min(r + n + 1, h), max(c - n, 0), min(c + n + 1, w)
            if r0 >= r1 or c0 >= c1:
                continue
            rr, cc = np.mgrid[r0:r1, c0:c1]
            disc = np.hypot(rr - r, cc - c) * res <= radius
            block = classes[r0:r1, c0:c1]
            block[disc & (block == OCCUPIED)] = FREE

    def frontier_cells(self) -> dict[str, int]:
        """Cells of the frontiers (clusters of at least frontier_min_cells) on the global map:
        "reachable", those a robot of its cluster has a path to (0 when it is truly explored),
        and "unreachable", those none has (a desk face within a robot's radius of the desk's
        corners, a pocket past a gap narrower than a robot), looked at from a view place or
        not. With no robot position known, every frontier counts as reachable."""
        self._fuse()
        c = self.config
        fusion = self.fusion
        box = known_box(
            fusion.grid["nknown"], margin=2 * c.planning_factor, align=c.planning_factor
        )
        if box is None:
            return {"reachable": 0, "unreachable": 0}
        i0, j0 = fusion.grid.i0 + box[2], fusion.grid.j0 + box[0]
        classes = fusion.classes(box)
        main = self.graph.main.members
        robots_xy = {
            r: xy
            for r in self.robots
            if r in main and r not in self.away and (xy := self.global_xy(r)) is not None
        }
        frontiers, cands = self._candidates(classes, i0, j0, robots_xy)
        reached = {x.frontier for found in cands.values() for x in found if x.seen_xy is None}
        reachable = sum(f.size for k, f in enumerate(frontiers) if k in reached or not robots_xy)
        return {"reachable": reachable, "unreachable": sum(f.size for f in frontiers) - reachable}

    def _map_update(self, k: int) -> MapUpdate:
        """Changed cells of the global map since the last update (possibly none)."""
        g = self.fusion.grid
        h, w = g.shape
        rows, cols = np.nonzero(g["changed"]) if h and w else (np.zeros(0, int),) * 2
        if rows.size == 0:
            empty = np.zeros(0, dtype=np.int64)
            return MapUpdate(k, 0, 0, 1, 1, empty, empty.astype(np.int8), empty.astype(bool))
        g["changed"][rows, cols] = 0
        values, known = self.fusion.display()
        p = patch_from_cells(g, rows, cols, values, known)
        return MapUpdate(k, p.i_min, p.j_min, p.width, p.height, p.index, p.value, p.known)
