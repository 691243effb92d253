"""Local SLAM: a robot's pose estimate in its own (start) frame, from odometry, scan matching and
loop closure over submaps, and its map as those submaps placed by the pose graph.

Two frames, as in Cartographer. In the local frame each scan's pose is the odometry prediction
corrected by matching the scan against the own map (agents.scan_matching); a loop closure never
moves it, so the matcher's reference is never rebuilt. With loop closure the scans also go into
a pose graph (agents.loop_closure) and into submaps, each a small grid in the frame of the node
it started at (submap_nodes nodes each). When the graph's trusted loops change it is optimised;
the own frame's pose is then the newest node's corrected pose carried forward by the local
motion since, and the map is the submaps placed at their corrected anchor poses
(gridmap.submaps.render), so no scan is integrated twice.

The map is placed again only when a node moved more than half a cell or REBUILD_SHIFT_RAD from
where its scan went into the map: a smaller correction is below what a cell resolves.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fleetmap.agents.config import AgentConfig
from fleetmap.agents.loop_closure import LoopCloser, LoopConfig
from fleetmap.agents.scan_matching import (
    MatcherConfig,
    RecentScansMatcher,
    ScanMatcher,
)
from fleetmap.gridmap.cells import LOGODDS_MODEL, CellModel
from fleetmap.gridmap.consistency import CycleNoise
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.scan_runs import small_foreground_returns
from fleetmap.gridmap.submaps import finished, render
from fleetmap.gridmap.transform import IDENTITY, Pose2, compose, invert, wrap_angles
from fleetmap.transport.messages import MAX_SIGHTINGS, Scan

REBUILD_SHIFT_RAD = math.radians(0.5)  # with half a cell [m]: a correction worth a rebuild
# Neighbouring returns further apart than this [m] belong to different things (a thing that
# moves stands in front of what is behind it by more than that).
MOVING_JUMP_M = 0.15
# A teammate's body seen as a run of returns: its centre lies about this far behind the
# returns' mean, along the beams (for a 0.2 m disc, 0.2 x pi / 4).
BODY_BEHIND_M = 0.15


class LocalSlam:
    """One robot's pose estimate and submaps; update() it with each tick's odometry and scan.

    Parameters
    ----------
    config : the agent's settings (scan_matching, matcher, loop_closure, submap_nodes, ...).
    model : the cell model of the map it rebuilds.
    sent : whether that map keeps the quantized values last sent (agent.value_step > 1).
    """

    def __init__(
        self,
        config: AgentConfig,
        model: CellModel = LOGODDS_MODEL,
        sent: bool = False,
        published: bool = False,
    ):
        self.config = config
        self.model = model
        self.sent = sent
        self.published = published  # its submaps go on the wire: they keep what is unsent
        self.local_pose: Pose2 = IDENTITY  # in the local frame: odometry and matching
        self.correction: Pose2 = IDENTITY  # the own frame's pose of the local frame
        self.last_odometry: Pose2 = IDENTITY
        self.matcher: ScanMatcher | RecentScansMatcher | None = None
        if config.scan_matching and config.scan_matcher == "recent_scans":
            self.matcher = RecentScansMatcher(resolution_m=config.resolution_m)
        elif config.scan_matching:
            self.matcher = ScanMatcher(
                MatcherConfig(
                    window_m=config.match_window_m,
                    window_rad=math.radians(config.match_window_deg),
                    recovery_window_m=config.match_recovery_window_m,
                    recovery_window_rad=math.radians(config.match_recovery_window_deg),
                    translation_weight=config.match_translation_weight,
                    rotation_weight=config.match_rotation_weight,
                ),
                config.resolution_m,
            )
        self.loop_closer: LoopCloser | None = None  # made at the first scan (its beam angles)
        self.submaps: list[Grid] = []  # finished ones cropped; the last one grows
        self.anchors: list[int] = []  # the node each submap's frame is at
        self._anchor_local: Pose2 = IDENTITY  # local pose of the growing submap's anchor
        self._integrator = ScanIntegrator()
        self._node_local: list[Pose2] = []  # local pose of each node
        self.node_ticks: list[int] = []  # the tick of each node's scan
        self._mapped_at: list[Pose2] = []  # own-frame pose each node's scan went into the map at
        self.scans_matched = 0
        self.loops_closed = 0  # optimisations after the trusted loops changed
        self.loop_ticks: list[int] = []  # the tick of each of them
        self.map_rebuilds = 0  # ... that moved the poses enough to place the submaps again
        # A tick done ahead (update_ahead): (tick, add_to_graph, what update returns), and the
        # pose from before it, which is the pose until that tick's update.
        self._ahead: tuple[int, bool, Grid | None] | None = None
        self._pose_before_ahead: Pose2 = IDENTITY
        # A robot resumed from the merger's copy of its map: that map, fixed in the own frame
        # under the submaps since (no scans of it are left to place again).
        self.base: Grid | None = None
        self._odometry_unknown = False  # resumed without the odometry of its pose
        # The last scans, their ranges for the pose estimate and the estimate they ended at, by
        # tick: what sightings_at places teammates from (asked for at publish ticks only).
        self._seen_from: dict[int, tuple[Scan, np.ndarray, Pose2]] = {}

    def resume(self, pose: Pose2, odometry: Pose2 | None, grid: Grid) -> None:
        """Take the robot up at pose in its own frame over grid, the map it resumes from;
        odometry: the reading at pose (None: unknown, the next one is taken as at pose)."""
        self.local_pose, self.correction = pose, IDENTITY
        self.last_odometry = odometry if odometry is not None else IDENTITY
        self._odometry_unknown = odometry is None
        self.base = grid
        self.loop_closer = None
        self.submaps, self.anchors = [], []
        self._node_local, self._mapped_at, self.node_ticks = [], [], []
        self._ahead = None
        if isinstance(self.matcher, ScanMatcher):
            self.matcher.seed(grid)
        elif self.matcher is not None:
            self.matcher.rebuild([], [], np.zeros(0), 1.0)

    @property
    def scans_recovered(self) -> int:
        """Scans the map matcher placed only by its wider recovery search."""
        return getattr(self.matcher, "scans_recovered", 0)

    @property
    def pose(self) -> Pose2:
        """The estimate in the robot's own (start) frame after the last update."""
        if self._ahead is not None:
            return self._pose_before_ahead
        return self._estimate()

    def _estimate(self) -> Pose2:
        return compose(self.correction, self.local_pose)

    def update_ahead(self, scan: Scan, add_to_graph: bool = True) -> None:
        """Do the update of the scan's tick now (see Agent.match_ahead); that tick's update()
        then returns what this found, and pose stays the last tick's until then."""
        if self._ahead is not None and self._ahead[0] == scan.tick:
            return
        stale = self._drop_stale_ahead(scan.tick)
        before = self.pose
        rebuilt = self._advance(scan, scan.odom, add_to_graph)
        self._ahead = (scan.tick, add_to_graph, rebuilt if rebuilt is not None else stale)
        self._pose_before_ahead = before

    def _drop_stale_ahead(self, tick: int) -> Grid | None:
        """Forget a tick done ahead whose update() never came, as when the agent froze past its
        lease and the run went on without that tick: its scan is in the estimate already, so
        the estimate goes on from there. Returns the map it rebuilt, if any, still to be
        handed over."""
        if self._ahead is None:
            return None
        if self._ahead[0] > tick:
            raise AssertionError(f"tick {tick} comes after tick {self._ahead[0]} was done ahead")
        rebuilt = self._ahead[2]
        self._ahead = None
        return rebuilt

    def update(self, scan: Scan | None, odom: Pose2, add_to_graph: bool = True) -> Grid | None:
        """Take the tick's odometry and scan; when a loop closure moved the poses enough that
        the map must be placed again, the new map (without this tick's scan: it goes in next,
        at the corrected pose, as any scan)."""
        if scan is not None and self._ahead is not None and self._ahead[0] == scan.tick:
            _, added, rebuilt = self._ahead
            if added != add_to_graph:
                raise AssertionError(
                    f"tick {scan.tick} was done ahead with add_to_graph {added}, not {add_to_graph}"
                )
            self._ahead = None
            return rebuilt
        stale = self._drop_stale_ahead(scan.tick) if scan is not None else None
        rebuilt = self._advance(scan, odom, add_to_graph)
        return rebuilt if rebuilt is not None else stale

    def _advance(self, scan: Scan | None, odom: Pose2, add_to_graph: bool) -> Grid | None:
        if self._odometry_unknown:
            self.last_odometry, self._odometry_unknown = odom, False
        ranges = None if scan is None else self._static_ranges(scan)
        if scan is not None and self.matcher is not None:
            predicted = compose(self.local_pose, compose(invert(self.last_odometry), odom))
            self.local_pose, matched = self.matcher.match(
                predicted, ranges, scan.angles_rad(), scan.max_range_m, scan.no_return_m
            )
            self.scans_matched += int(matched)
        elif self.matcher is not None:
            self.local_pose = compose(self.local_pose, compose(invert(self.last_odometry), odom))
        else:
            self.local_pose = odom  # odometry alone: the estimate is the odometry
        self.last_odometry = odom
        if scan is None or not add_to_graph or not self.config.closes_loops:
            rebuilt = None
        else:
            rebuilt = self._rebuild_map() if self._add_to_graph(scan, ranges) else None
            self._add_to_submap(scan)
        if scan is not None:
            self._keep_sightings(scan, ranges)
        return rebuilt

    def sightings_at(self, tick: int) -> tuple[tuple[float, float], ...]:
        """Where the scan of tick saw things the size of a teammate's body, in the own frame
        at the estimate of that tick: the body centres of the runs of returns _static_ranges
        left out (none when it did not filter them: moving_width_m 0, or the recent-scans
        matcher)."""
        if tick not in self._seen_from:
            return ()
        scan, ranges, (x, y, th) = self._seen_from[tick]
        out = np.isnan(ranges) & np.isfinite(scan.ranges_m)
        found: list[tuple[float, float]] = []
        edges = np.flatnonzero(np.diff(np.concatenate([[0], out.astype(np.int8), [0]])))
        angles = scan.angles_rad()
        for first, end in zip(edges[::2], edges[1::2], strict=True):
            r, a = scan.ranges_m[first:end], angles[first:end] + th
            px, py = float(np.mean(r * np.cos(a))), float(np.mean(r * np.sin(a)))
            reach = math.hypot(px, py)
            push = (reach + BODY_BEHIND_M) / reach if reach > 0 else 1.0
            found.append((x + px * push, y + py * push))
        return tuple(found[:MAX_SIGHTINGS])

    def _keep_sightings(self, scan: Scan, ranges: np.ndarray) -> None:
        """Keep what sightings_at needs of the scan, for the last two ticks (one may be done
        ahead)."""
        kept = {k: v for k, v in self._seen_from.items() if k >= scan.tick - 1}
        self._seen_from = kept | {scan.tick: (scan, ranges, self._estimate())}

    def _static_ranges(self, scan: Scan) -> np.ndarray:
        """The scan's ranges for the pose estimate: with the map matcher, the returns on
        things that move (AgentConfig.moving_width_m) made NaN, neither hits nor rays."""
        width = self.config.moving_width_m
        if not (width > 0 and isinstance(self.matcher, ScanMatcher)):
            return scan.ranges_m
        r = scan.ranges_m
        moving = small_foreground_returns(
            r, scan.angles_rad(), scan.max_range_m, width, MOVING_JUMP_M
        )
        return np.where(moving, np.nan, r) if moving.any() else r

    def _add_to_graph(self, scan: Scan, ranges: np.ndarray) -> bool:
        if self.loop_closer is None:
            self.loop_closer = LoopCloser(
                scan.angles_rad(), self.config.resolution_m, self._loop_config()
            )
        lc = self.loop_closer
        nodes = len(lc.poses)
        closed = lc.add(self._estimate(), ranges, self.last_odometry)
        if len(lc.poses) == nodes:
            return False
        self._node_local.append(self.local_pose)
        self.node_ticks.append(scan.tick)
        self._mapped_at.append(self._estimate())
        if not self.anchors or nodes - self.anchors[-1] >= self.config.submap_nodes:
            self._start_submap(nodes)
        if not closed:
            return False
        self.loops_closed += 1
        self.loop_ticks.append(scan.tick)
        self.correction = compose(lc.poses[-1], invert(self.local_pose))
        self._mapped_at[-1] = self._estimate()  # this scan goes in at the corrected pose
        if not _moved(self._mapped_at, lc.poses, self.config.resolution_m / 2, REBUILD_SHIFT_RAD):
            return False
        self.map_rebuilds += 1
        self._mapped_at = list(lc.poses)
        return True

    def _loop_config(self) -> LoopConfig:
        """The pose graph's settings for the matcher in use. The map matcher (a sensor at 10 Hz)
        gets its steps right to a few mm per 0.2 m node, and its heading hardly drifts at all:
        a chain of 300 nodes (22 m) turns less than 0.35 deg in 99 % of the spans measured in
        sim runs, while a loop match that fits the walls well can still be 1-2 deg off. So
        the chain holds headings stiffly and the loops loosely, and two loops agree only when
        their cycle closes in heading as tightly as the chain does. A loop search every 10 nodes
        (2 m of path) is a fifth of an agent's work, but a sparser one leaves too few
        candidates agreeing pairwise to correct a lone robot's long paths. The recent-scans
        matcher of the thinned real logs needs the loose defaults, and odometry edges beside
        its steps: across a corridor's width its scans pin the pose, along it they fit
        anywhere in its 0.4 m window, and odometry holds what they lose (whole logs, one robot:
        the final graph 0.18 m off the corrected poses on Intel with them, 0.37 m without;
        ACES 0.29 m against 0.93 m). Those logs' odometry is itself within a few centimetres
        of the corrected poses once aligned (experiments/results/slam_logs), so the figures
        say less of what the edges do for wheel odometry that drifts."""
        c = self.config
        if c.scan_matcher == "map":
            loop = LoopConfig(
                step_sigma_m=0.01,
                step_sigma_rad=math.radians(0.05),
                loop_sigma_m=0.03,
                loop_sigma_rad=math.radians(1.0),
                window_growth=0.01,
                window_max_m=1.0,
                try_every_scans=10,
                window_rad=math.radians(5.0),
                cycle_noise=CycleNoise(
                    match_m=0.03,
                    match_rad=math.radians(0.25),
                    drift_m_per_m=0.02,
                    drift_rad_per_m=math.radians(0.05),
                ),
            )
        else:
            loop = LoopConfig()
        if c.loop_odometry_edges or c.scan_matcher == "recent_scans":
            loop = replace(loop, odometry_edges=True, step_sigma_m=0.2)
        return loop

    def _start_submap(self, node: int) -> None:
        if self.submaps:
            self.submaps[-1] = finished(self.submaps[-1], self.published)
        spec = GridSpec(self.config.resolution_m)
        self.submaps.append(robot_grid(spec, sent=self.sent and self.published))
        self.anchors.append(node)
        self._anchor_local = self.local_pose

    def _add_to_submap(self, scan: Scan) -> None:
        """Integrate the scan into the growing submap, in its anchor's frame."""
        x, y, yaw = compose(invert(self._anchor_local), self.local_pose)
        self._integrator.integrate(
            self.submaps[-1],
            x,
            y,
            yaw,
            scan.ranges_m,
            scan.angles_rad(),
            scan.max_range_m,
            scan.no_return_m,
        )

    def graph_trajectory(self) -> np.ndarray:
        """The pose graph's nodes as it ends, (n, 4): tick, x [m], y [m], yaw [rad] in the own
        frame (what the map is placed by; empty without loop closure)."""
        if self.loop_closer is None or not self.node_ticks:
            return np.zeros((0, 4))
        return np.column_stack([self.node_ticks, np.asarray(self.loop_closer.poses)])

    def submap_poses(self) -> list[Pose2]:
        """Each submap's frame in the own frame: its anchor node's corrected pose."""
        return [self.loop_closer.poses[a] for a in self.anchors]

    def placed_poses(self) -> np.ndarray:
        """Each submap's pose as the own map placed it, (n, 3) x [m], y [m], yaw [rad]: at the
        last rebuild the corrected poses, and for a submap started since, where its first scan
        went into the map. What the robot sends: the poses move when its map moves."""
        return np.asarray([self._mapped_at[a] for a in self.anchors], np.float64).reshape(-1, 3)

    def published_map(self) -> Grid:
        """The submaps placed at placed_poses over the map resumed from: the map a merger
        holding them holds (the own map differs where scans since the last rebuild were
        integrated into it directly, clamped one by one)."""
        return self._placed([tuple(p) for p in self.placed_poses()], sent=False)

    def _rebuild_map(self) -> Grid:
        """The map of every submap at its corrected pose (over the map it resumed from)."""
        return self._placed(self.submap_poses(), self.sent)

    def _placed(self, poses: list[Pose2], sent: bool) -> Grid:
        """The submaps placed at poses over the map resumed from, if any (at its own frame)."""
        base = [] if self.base is None else [self.base]
        spec = GridSpec(self.config.resolution_m)
        return render(base + self.submaps, [IDENTITY] * len(base) + poses, spec, self.model, sent)


def _moved(before: list[Pose2], after: list[Pose2], shift_m: float, shift_rad: float) -> bool:
    """Whether any pose moved more than shift_m or turned more than shift_rad."""
    if not before:
        return False
    a, b = np.asarray(before), np.asarray(after)
    turned = np.abs(wrap_angles(b[:, 2] - a[:, 2]))
    return bool(np.hypot(*(b[:, :2] - a[:, :2]).T).max() > shift_m or turned.max() > shift_rad)
