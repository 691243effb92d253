"""The robot core: messages in, messages out, no I/O.

Each tick: read odometry and the scan -> integrate into the local grid -> every publish period
emit the delta of changed cells -> follow the current goal (plan, drive, replan when blocked).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fleetmap.agents.config import AgentConfig
from fleetmap.agents.local_slam import LocalSlam
from fleetmap.agents.navigation import (
    TURN_IN_PLACE_RAD,
    GoalApproach,
    path_length_m,
    plan_path,
    pure_pursuit,
)
from fleetmap.agents.publishing import SNAPSHOT_CHUNK_CELLS, DeltaPublisher
from fleetmap.gridmap.cells import LOGODDS_MODEL, OCCUPIED, CellModel
from fleetmap.gridmap.delta import CellPatch, copy_cells, patch_from_cells, restore_cells
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.paths import obstacle_distance_m
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle
from fleetmap.transport.encodings import ENCODINGS, Encoding
from fleetmap.transport.link import PERFECT_LINK, Budget, LinkConfig
from fleetmap.transport.messages import (
    Ack,
    Command,
    Delta,
    ForwardedScan,
    Goal,
    LinkState,
    PoseEstimate,
    Scan,
    Status,
)

ESCAPE_HEADINGS = 16  # directions a robot without a path considers for backing away
# Blocked: back off BACK_OFF_M, then, within CLEAR_OF_BLOCK_M of where it was blocked, turn in
# place for heading errors above ALIGNED_RAD and look half as far ahead on the path.
BACK_OFF_M, BACK_OFF_MPS = 0.4, 0.15
ALIGNED_RAD = 0.15
CLEAR_OF_BLOCK_M = 0.6


@dataclass
class _GoalState:
    goal_id: int = -1
    xy: tuple[float, float] | None = None
    path: list[tuple[float, float]] = field(default_factory=list)
    last_plan_tick: int = -(10**9)
    replans_blocked: int = 0
    progress_pose: Pose2 | None = None
    progress_tick: int = 0
    recover_until_tick: int = -1  # backing off after being blocked
    blocked_at: Pose2 | None = None  # where it was last blocked: it aligns closely till clear
    yields: int = 0  # times it backed away for want of a path
    retreating: bool = False  # backing away (path holds the escape point)
    resume_tick: int = -1  # after backing away: waits until this tick, then plans again
    approach: GoalApproach = field(default_factory=GoalApproach)


class Agent:
    """One robot's mapping and navigation.

    Parameters
    ----------
    robot_id : the robot's id on the wire.
    config : agent settings.
    tick_s : sim tick [s].
    model : the cell model of its grid (log-odds unless a study compares models).
    encoding : how its deltas go on the wire (transport.encodings).
    link : its link to the merger (when to drive back into reach).
    rank : its index among the run's robots (how long it waits after backing away).
    return_home : when exploration ends it drives back to its start (run.return_home).
    """

    def __init__(
        self,
        robot_id: str,
        config: AgentConfig,
        tick_s: float,
        model: CellModel = LOGODDS_MODEL,
        encoding: Encoding = ENCODINGS["sparse-z"],
        link: LinkConfig = PERFECT_LINK,
        rank: int = 0,
        return_home: bool = False,
    ):
        if config.scan_matching and model is not LOGODDS_MODEL:
            raise ValueError(f"agent.scan_matching needs the logodds cell model, not {model.name}")
        config.check_sent_as(encoding.cells)
        if config.value_step > 1 and (model is not LOGODDS_MODEL or encoding.cells != "changed"):
            raise ValueError(
                "agent.value_step > 1 quantizes log-odds cells of the sparse "
                f"encodings, not {model.name} cells sent as {encoding.name}"
            )
        self.robot_id = robot_id
        self.config = config
        self.tick_s = tick_s
        self.model = model
        self.encoding = encoding
        self.grid = robot_grid(
            GridSpec(config.resolution_m), misses=model.has_misses, sent=config.value_step > 1
        )
        self.integrator = ScanIntegrator(model)
        self.sends_submaps = config.sends_submaps(encoding.cells)
        self.slam = LocalSlam(
            config, model, sent=config.value_step > 1, published=self.sends_submaps
        )
        # Each loop closure that moved the map: the cells it changed in the map and the bytes
        # they take on the wire in the run's encoding (what sending the map costs), and the
        # bytes of the submap poses that went in their stead.
        self.rebuild_cells: list[int] = []
        self.rebuild_bytes: list[int] = []
        self._last_odometry: Pose2 = (0.0, 0.0, 0.0)
        self._graph_closed = False  # draining began a tick ago: no more nodes
        self.publisher = DeltaPublisher(
            robot_id,
            model,
            encoding,
            config.max_delta_cells,
            config.value_step,
            max(1, round(config.ack_timeout_s / tick_s)),
        )
        self.trajectory: list[tuple[int, float, float, float]] = []
        self.rank = rank
        self.state = "idle"
        self.goal = _GoalState()
        self.publish_every = max(1, round(config.publish_period_s / tick_s))
        self.replan_every = max(1, round(config.replan_period_s / tick_s))
        self.stall_after = max(1, round(config.stall_after_s / tick_s))
        self.cells_updated = 0
        self.resumed_cells: list[int] = []  # known cells of each map it resumed from
        self.distance_m = 0.0
        self._last_status: tuple[str, int] | None = None
        # Link awareness: where the link last held, and since when it is down.
        self.return_after = round(link.return_after_s / tick_s) if link.return_after_s else 0
        self.repeat_status = link.loss > 0  # a lost status is repaired by sending it again
        self.return_home = return_home
        self.drive_home_to_drain = link.constrained or return_home
        self.hold_pending_cells = link.hold_pending_cells
        self.hold_ticks = round(link.hold_max_s / tick_s)
        self._hold_since = 0
        self.link_up = True
        self._down_since = 0
        # (tick, pose) every second while the link held, newest last: the way back into reach.
        self._link_trail: deque[tuple[int, Pose2]] = deque([(0, self.pose)], maxlen=600)
        self._home: Pose2 = self.pose  # the start: where the link held at the outset
        self._return_from_tick = 0  # the trail point being driven to is older than this
        self.returning = False  # driving back to where the link last held
        self.holding = False  # returned into reach: waiting there until the cells are out
        self.draining = False  # exploration is over: deliver what is pending, then stop
        self._nav_view: Grid | None = None  # draining: the map plus the latest scan, not kept

    # --- messages in ---------------------------------------------------------------------
    def on_goal(self, goal: Goal) -> None:
        """A new target in the robot's own frame (goal_id -1: stop)."""
        if goal.goal_id == self.goal.goal_id or self.returning or self.draining:
            return
        if goal.goal_id < 0:
            self.goal = _GoalState()
            self.state = "idle"
            return
        self.goal = _GoalState(goal_id=goal.goal_id, xy=(goal.x_m, goal.y_m))
        self.state = "driving"

    def on_ack(self, ack: Ack) -> None:
        self.publisher.on_ack(ack)

    def on_link(self, state: LinkState) -> None:
        """The sim's word on whether this robot reaches the base station now."""
        if state.reachable:
            if state.tick - self._link_trail[-1][0] >= self.publish_every:
                self._link_trail.append((state.tick, self.pose))
            if self.returning and not self.holding:  # back in reach: stay till delivered
                self.holding = True
                self._hold_since = state.tick
                self.goal = _GoalState()
                self.state = "reached"
        elif self.link_up:
            self._down_since = state.tick
        self.link_up = state.reachable

    def start_drain(self) -> None:
        """Exploration is over: stop mapping, and deliver what is pending. On a constrained
        link drive home (the start, where the link held at the outset), which also clears
        corridors for teammates still driving back into reach; on a perfect one stand (the
        flush takes a publish period)."""
        self.draining = True
        self.returning = self.holding = False
        if self.drive_home_to_drain:
            self.goal = _GoalState(goal_id=-1, xy=self._home[:2])
            self.state = "driving"
        else:
            self.goal = _GoalState()
            self.state = "idle"

    @property
    def going_home(self) -> bool:
        """Exploration is over and it is still driving home (run.return_home): not there, nor
        given up on the way."""
        return self.draining and self.return_home and self.state not in ("reached", "unreachable")

    @property
    def pending_cells(self) -> int:
        """Cells the merger may not hold yet: changed and unsent, or sent and unacknowledged."""
        return self.publisher.pending_cells(self._published())

    @property
    def next_seq(self) -> int:
        return self.publisher.next_seq

    def resume(
        self, patches: list[CellPatch], pose: Pose2, odometry: Pose2 | None, next_seq: int
    ) -> None:
        """Take the robot up after its agent crashed: its map is the merger's copy (patches,
        exact), its pose the last the merger had, at odometry reading odometry (None:
        unknown); its deltas go on from next_seq. Nothing is pending: the merger holds it all.
        It is idle, with no goal, until the merger assigns one."""
        grid = robot_grid(
            GridSpec(self.config.resolution_m),
            misses=self.model.has_misses,
            sent=self.config.value_step > 1,
        )
        restore_cells(grid, patches, self.config.value_step)
        self.grid = grid
        self.resumed_cells.append(int((grid["known"] > 0).sum()) if grid.shape[0] else 0)
        self.publisher.restart(next_seq)
        self.slam.resume(pose, odometry, copy_cells(grid))
        if odometry is not None:
            self._last_odometry = odometry
        self._link_trail.clear()
        self._link_trail.append((0, pose))
        self.reenter()

    def reenter(self) -> None:
        """The robot is in the run again (after a crash, or a freeze that outlasted its
        lease): whatever it was sent may be lost, so it is idle, with no goal, and says so;
        what it sent and was not acknowledged goes again."""
        self.goal = _GoalState()
        self.state = "idle"
        self._last_status = None
        self.returning = self.holding = False
        self.publisher.resend_all(self._published())

    def snapshot(self, tick: int, chunk_cells: int = SNAPSHOT_CHUNK_CELLS) -> list[Delta]:
        """Whatever it sends, whole, for a restarted merger (DeltaPublisher.snapshot): its map,
        or its submaps with their poses and the map it resumed from."""
        grids, poses = self._published(), None
        if self.sends_submaps:
            poses = self.slam.placed_poses()
            if self.slam.base is not None:
                grids = {-1: self.slam.base, **grids}
        return self.publisher.snapshot(grids, tick, self.pose, poses, chunk_cells)

    def published_map(self) -> Grid:
        """The map as what the robot sends makes it: the merger's copy, once all arrived."""
        return self.slam.published_map() if self.sends_submaps else self.grid

    def _published(self) -> dict[int, Grid]:
        """The grids whose cells go on the wire, by submap id (-1: the map)."""
        if self.sends_submaps:
            return dict(enumerate(self.slam.submaps))
        return {-1: self.grid}

    # --- one tick ------------------------------------------------------------------------
    @property
    def pose(self) -> Pose2:
        """The pose estimate in the robot's own (start) frame."""
        return self.slam.pose

    @property
    def scans_matched(self) -> int:
        return self.slam.scans_matched

    @property
    def loops_closed(self) -> int:
        return self.slam.loops_closed

    def match_ahead(self, scan: Scan) -> None:
        """Estimate the pose of the next tick now, before its clock: the sim sends the scans
        while the merger handles the last tick, and the estimate (the match, the pose graph and
        its loop search) needs only the state after the last tick and the scan with its
        odometry (the merger's goals and acks do not change it), so doing it here gives step
        the same pose and map and frees the tick's own time."""
        self.slam.update_ahead(scan, add_to_graph=not self._graph_closed)

    def step(
        self, tick: int, scan: Scan | None, odom: Pose2, budget: Budget | None = None
    ) -> tuple[list, Command]:
        """Advance one tick; returns ([(channel, message), ...] for the merger, command).

        budget: what the link can carry this tick (None: unlimited); what does not fit waits
        (cells stay dirty, the status is retried, the pose waits for the next period)."""
        step = compose(invert(self._last_odometry), odom)
        self._last_odometry = odom
        self.distance_m += math.hypot(step[0], step[1])
        rebuilt = self.slam.update(scan, odom, add_to_graph=not self._graph_closed)
        # The scans after the tick draining starts on stay out of the pose graph (the map must
        # stop changing to be delivered whole); that tick's own may have gone in ahead.
        self._graph_closed = self.draining
        if rebuilt is not None:  # a loop closure moved the submaps: the map is placed again
            changed = changed_cells(self.grid, rebuilt)
            self._count_rebuild(rebuilt, changed)
            self.grid = adopt_rebuilt(self.grid, rebuilt, changed)
            # The goal's path stays: the robot's frame did not move, and it is replanned on the
            # rebuilt map within replan_period_s (a retreat's path is its escape point).
        self.trajectory.append((tick, *self.pose))
        out: list = []
        if scan is not None and self.draining:
            self._nav_view = self._scan_view(scan)
        elif scan is not None:
            out += self._integrate(tick, scan)
        self._maybe_return(tick)
        v, w = self._drive(tick)
        status = (self.state, self.goal.goal_id)
        again = self.repeat_status and tick % self.publish_every == 0
        message = Status(self.robot_id, tick, *status)
        if (status != self._last_status or again) and _fits(budget, message):
            out.append(("status", message))
            self._last_status = status
        if tick % self.publish_every == 0:
            pose = PoseEstimate(self.robot_id, tick, self.pose, self.slam.sightings_at(tick))
            if _fits(budget, pose):
                out.append(("pose", pose))
            if self.encoding.cells == "scans":
                self.grid["dirty"][:] = 0  # the scans went out already
            else:
                out += [("delta", d) for d in self._deltas(tick, budget)]
        return out, Command(self.robot_id, tick, v, w)

    def _deltas(self, tick: int, budget: Budget | None) -> list[Delta]:
        grids = self._published()
        self.publisher.resend_expired(grids, tick)
        if self.sends_submaps:
            poses = self.slam.placed_poses()
            return self.publisher.make_deltas(grids, tick, self.pose, budget, poses)
        delta = self.publisher.make_delta(self.grid, tick, self.pose, budget)
        return [] if delta is None else [delta]

    def _count_rebuild(self, rebuilt: Grid, changed_mask: np.ndarray) -> None:
        """What the cells a rebuild changes in the map (changed_mask over rebuilt's window)
        take on the wire, as a delta of the map carries them (sending submaps, they do not go:
        the poses do)."""
        rows, cols = np.nonzero(changed_mask)
        changed = None
        if rows.size:
            changed = patch_from_cells(
                rebuilt, rows, cols, rebuilt["value"], rebuilt["known"], None
            )
        self.rebuild_cells.append(int(rows.size))
        self.rebuild_bytes.append(
            0
            if changed is None
            else len(
                Delta.of_cells(
                    self.robot_id,
                    0,
                    0,
                    self.pose,
                    changed,
                    self.model.wire_value_type,
                    self.encoding.name,
                ).encode()
            )
        )

    def _maybe_return(self, tick: int) -> None:
        """Out of reach with cells to deliver and its goal done (reached, unreachable or none)
        or out of reach for return_after ticks: drive back along the trail of where the link
        held, to a point 5 s before it broke (and further back each time a point is reached
        and the link is still down). Back in reach it holds there until its backlog is out
        (link.hold_pending_cells, at most link.hold_max_s)."""
        if self.holding and (
            self.pending_cells <= self.hold_pending_cells
            or tick - self._hold_since >= self.hold_ticks
        ):
            self.holding = self.returning = False  # delivered: the merger assigns anew
            self.state = "idle"
        if self.link_up or not self.return_after or self.draining:
            return
        if self.returning:
            if self.state not in ("reached", "unreachable"):
                return
            before = self._return_from_tick  # that point did not bring the link back
        elif self.pending_cells > 0 and (
            self.state in ("idle", "reached", "unreachable")
            or tick - self._down_since >= self.return_after
        ):
            before = self._down_since - round(5.0 / self.tick_s)
        else:
            return
        older = [(k, p) for k, p in self._link_trail if k <= before]
        k, pose = older[-1] if older else self._link_trail[0]
        self._return_from_tick = k - 1
        self.returning = True
        self.goal = _GoalState(goal_id=-1, xy=pose[:2])
        self.state = "driving"

    def _integrate(self, tick: int, scan: Scan) -> list:
        """Integrate the scan; with the "scan" encoding the scan quantised as it goes on the
        wire (whole mm, float32 pose), so the merger integrating the same numbers holds this
        grid exactly. Returns what goes to the merger now."""
        pose, ranges, angles = self.pose, scan.ranges_m, scan.angles_rad()
        out = []
        if self.encoding.cells == "scans":
            mm, pose = ForwardedScan.quantize(scan.ranges_m, self.pose)
            fs = ForwardedScan(
                self.robot_id,
                tick,
                pose,
                mm,
                scan.angle_min_rad,
                scan.angle_increment_rad,
                scan.max_range_m,
                scan.no_return_m,
            )
            ranges, angles = fs.ranges_m(), fs.angles_rad()
            out.append(("fscan", fs))
        self.cells_updated += self.integrator.integrate(
            self.grid, *pose, ranges, angles, scan.max_range_m, scan.no_return_m
        )
        return out

    def _scan_view(self, scan: Scan) -> Grid:
        """A throwaway copy of the map with the scan in it: while draining the map must stop
        changing (so it can be delivered whole), yet the robot must still see its teammates."""
        g = self.grid
        view = Grid.of_arrays(g.spec, g.i0, g.j0, **{k: a.copy() for k, a in g.arrays.items()})
        self.integrator.integrate(
            view, *self.pose, scan.ranges_m, scan.angles_rad(), scan.max_range_m, scan.no_return_m
        )
        return view

    # --- navigation ----------------------------------------------------------------------
    def _drive(self, tick: int) -> tuple[float, float]:
        g = self.goal
        if g.xy is None or self.state in ("idle", "reached", "unreachable"):
            return 0.0, 0.0
        c = self.config
        x, y, _ = self.pose
        if tick < g.recover_until_tick:
            return -BACK_OFF_MPS, 0.0  # back off from what blocked us, then replan
        if g.retreating:
            return self._retreat(tick)
        if tick < g.resume_tick:
            return 0.0, 0.0  # retreated: waiting for the way to clear
        if math.hypot(g.xy[0] - x, g.xy[1] - y) <= c.goal_tolerance_m:
            self.state = "reached"
            return 0.0, 0.0
        since_plan = tick - g.last_plan_tick
        if (
            not g.path
            or since_plan >= self.replan_every
            or (since_plan >= 3 and self._path_blocked())
        ):
            path = plan_path(
                self._nav_grid,
                self.pose,
                g.xy,
                c.planning_factor,
                c.robot_radius_m,
                c.inflation_m,
                c.unknown_cost,
                model=self.model,
            )
            g.last_plan_tick = tick
            if path is None:
                return self._retreat_or_give_up(tick)
            g.path = path
            g.approach.planned(tick, path_length_m(self.pose, path))
        if g.approach.stalled(tick, self.stall_after):
            self.state = "unreachable"  # driving, but no nearer: back and forth between routes
            return 0.0, 0.0
        if self._no_progress(tick):
            g.replans_blocked += 1
            g.path = []
            g.progress_pose, g.progress_tick = self.pose, tick
            if g.replans_blocked > c.max_replans_blocked:
                self.state = "unreachable"
                return 0.0, 0.0
            self.state = "blocked"
            g.blocked_at = self.pose
            g.recover_until_tick = tick + max(1, round(BACK_OFF_M / BACK_OFF_MPS / self.tick_s))
            return -BACK_OFF_MPS, 0.0
        if not g.path:
            return 0.0, 0.0
        if math.hypot(g.path[-1][0] - x, g.path[-1][1] - y) <= c.goal_tolerance_m:
            self.state = "reached"  # the nearest reachable point of the goal
            return 0.0, 0.0
        self.state = "driving"
        near_block = (
            g.blocked_at is not None
            and math.dist(self.pose[:2], g.blocked_at[:2]) < CLEAR_OF_BLOCK_M
        )
        v, w, nearest = pure_pursuit(
            self.pose,
            g.path,
            c.lookahead_m / 2 if near_block else c.lookahead_m,
            c.v_max_mps,
            c.w_max_radps,
            ALIGNED_RAD if near_block else TURN_IN_PLACE_RAD,
        )
        del g.path[:nearest]
        return v, w

    def _retreat_or_give_up(self, tick: int) -> tuple[float, float]:
        """No path to the goal. The way may be held by a teammate that has no path either (two
        robots abreast in a door, each mapped as an obstacle by the other): back away yield_m in
        the direction that keeps most clear of what the own map shows, and try again later,
        max_yields times per goal; then report the goal unreachable."""
        g, c = self.goal, self.config
        away = self._escape_point(c.yield_m) if g.yields < c.max_yields else None
        if away is None:
            self.state = "unreachable"
            return 0.0, 0.0
        g.yields += 1
        g.retreating = True
        g.path = [away]
        g.progress_pose, g.progress_tick = self.pose, tick
        self.state = "blocked"
        return self._retreat(tick)

    def _escape_point(self, distance_m: float) -> tuple[float, float] | None:
        """The end of the straight line of distance_m from the robot, among ESCAPE_HEADINGS,
        whose least clearance from occupied cells of the own map is largest (None when every
        line comes within the robot's radius of one)."""
        g, res = self.grid, self.grid.spec.resolution_m
        x, y, _ = self.pose
        g.ensure_disc(x, y, distance_m + 1.0)
        r0, c0 = math.floor(y / res) - g.j0, math.floor(x / res) - g.i0
        n = int(math.ceil((distance_m + 1.0) / res))
        box = np.s_[max(r0 - n, 0) : r0 + n + 1, max(c0 - n, 0) : c0 + n + 1]
        clearance_m = obstacle_distance_m(self.model.classify_grid(g, box) == OCCUPIED, res)
        top, left = box[0].start, box[1].start
        radius = self.config.robot_radius_m
        # From one radius out: nearer points are where the robot already stands.
        steps = np.arange(math.ceil(radius / res), int(distance_m / res) + 1) * res
        best, best_clear = None, radius
        for k in range(ESCAPE_HEADINGS):
            a = 2 * math.pi * k / ESCAPE_HEADINGS
            rows = np.floor((y + steps * math.sin(a)) / res).astype(int) - g.j0 - top
            cols = np.floor((x + steps * math.cos(a)) / res).astype(int) - g.i0 - left
            least = float(clearance_m[rows, cols].min())
            if least > best_clear:
                best_clear = least
                best = (x + distance_m * math.cos(a), y + distance_m * math.sin(a))
        return best

    def _retreat(self, tick: int) -> tuple[float, float]:
        """Drive to the escape point; there (or stuck) wait by rank, then plan again."""
        g, c = self.goal, self.config
        x, y, _ = self.pose
        if math.hypot(
            g.path[-1][0] - x, g.path[-1][1] - y
        ) <= c.goal_tolerance_m or self._no_progress(tick):
            g.retreating = False
            g.path = []
            g.resume_tick = tick + round(c.yield_wait_s * (1 + self.rank) / self.tick_s)
            g.last_plan_tick = -(10**9)  # plan as soon as the wait is over
            g.progress_pose, g.progress_tick = None, tick
            return 0.0, 0.0
        v, w, nearest = pure_pursuit(self.pose, g.path, c.lookahead_m, c.v_max_mps, c.w_max_radps)
        del g.path[:nearest]
        return v, w

    @property
    def _nav_grid(self) -> Grid:
        return self._nav_view if self._nav_view is not None else self.grid

    def _no_progress(self, tick: int) -> bool:
        """Neither moved 0.15 m nor turned 0.5 rad for blocked_after_s."""
        g = self.goal
        x, y, yaw = self.pose
        p = g.progress_pose
        if p is None or math.hypot(x - p[0], y - p[1]) > 0.15 or abs(wrap_angle(yaw - p[2])) > 0.5:
            g.progress_pose, g.progress_tick = self.pose, tick
            return False
        return (tick - g.progress_tick) * self.tick_s > self.config.blocked_after_s

    def _path_blocked(self) -> bool:
        """An obstacle seen within the inflation radius of the next metre of path."""
        g = self._nav_grid
        res = g.spec.resolution_m
        r_cells = int(math.ceil((self.config.robot_radius_m + 0.05) / res))
        h, w = g.shape
        x, y, _ = self.pose
        squares = []  # (r0, r1, c0, c1) around each waypoint of the next metre
        for px, py in self.goal.path:
            if math.hypot(px - x, py - y) > 1.0:
                break
            r = int(math.floor(py / res)) - g.j0
            c = int(math.floor(px / res)) - g.i0
            sq = (
                max(r - r_cells, 0),
                min(r + r_cells + 1, h),
                max(c - r_cells, 0),
                min(c + r_cells + 1, w),
            )
            if sq[0] < sq[1] and sq[2] < sq[3]:
                squares.append(sq)
        if not squares:
            return False
        # One classification of the box around them all, then a look into each square.
        R0, R1 = min(q[0] for q in squares), max(q[1] for q in squares)
        C0, C1 = min(q[2] for q in squares), max(q[3] for q in squares)
        occupied = self.model.classify_grid(g, np.s_[R0:R1, C0:C1]) == OCCUPIED
        return any(
            occupied[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0].any() for r0, r1, c0, c1 in squares
        )


def adopt_rebuilt(old: Grid, fresh: Grid, changed: np.ndarray | None = None) -> Grid:
    """fresh, a map rebuilt from scratch, over the union of both windows, with every cell
    whose value or known flag differs from old marked dirty (and old's dirty cells kept so),
    and old's record of what was last sent, so deltas bring the merger's mirror to it.
    changed: changed_cells(old, fresh), when the caller has it already."""
    if changed is None:
        changed = changed_cells(old, fresh)  # grows both windows first
    fresh["dirty"][:] = old["dirty"] | changed
    if "sent" in old.arrays:
        fresh["sent"][:] = old["sent"]
    return fresh


def changed_cells(old: Grid, fresh: Grid) -> np.ndarray:
    """(H, W) mask of the cells whose value or known flag differ between old and fresh, both
    grown to the union of their windows first."""
    for a, b in ((old, fresh), (fresh, old)):
        i0, j0, i1, j1 = b.bounds
        if i1 > i0 and j1 > j0:
            a.ensure(i0, j0, i1 - 1, j1 - 1)
    if fresh.bounds != old.bounds:
        raise AssertionError(f"windows differ after growing: {fresh.bounds} {old.bounds}")
    changed = (fresh["value"] != old["value"]) | (fresh["known"] != old["known"])
    if "misses" in old.arrays:
        changed |= fresh["misses"] != old["misses"]
    return changed


def _fits(budget: Budget | None, msg) -> bool:
    """Whether msg fits the budget (reserving its room if so); always with no budget."""
    return budget is None or budget.take(len(msg.encode()))
