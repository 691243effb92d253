"""Loop closure for a robot's own map: a pose graph over its scans, optimised by sparse least
squares when a scan matches an old part of the map, as Karto and Cartographer close loops.

The scan matcher (agents.scan_matching) corrects odometry scan by scan, but its errors add up:
on the thinned real logs (scans 0.5-0.9 m apart, raw odometry off by 13 cm / 5.8 deg at the 95th
percentile per step) a robot's map has drifted metres apart by the time it comes back to where
it started. Here every scan taken node_distance_m or node_angle_rad from the last node is a
node; consecutive nodes are tied by the step the matcher estimated; every submap_scans nodes
form a submap (their hits in the frame of the first one, frozen). Every try_every_scans nodes
the newest scan is matched against the old submaps near its estimate, in a window that grows
with the path travelled since the submap (drift grows with it); the best match scoring at least
min_score, and min_margin more than anywhere apart from it, fitted point to line to the
submap's walls (PointsField.refine: the field alone is off by up to half a cell), is a loop
candidate, pinned in x and y as firmly as those walls pin each direction.

A candidate is trusted only when others agree with it: every pair of candidates is tested for
pairwise consistency (gridmap.consistency: the cycle of the two loops and the chains of matched
steps between their ends must close within the chains' drift), and the loop edges of the graph
are the largest set of candidates that all agree with each other, once it holds min_agreeing of
them. A wrong loop (a corridor's twin, a repeated room) agrees with few and is dropped, however
well it scored; a set that a new candidate outgrows is dropped too. The graph is then optimised
(gtsam's Levenberg-Marquardt, Huber loss). Node 0 stays fixed: the robot's own frame does not move.

Measured offline on the thirds of the Intel log (raw odometry, the recent-scans matcher):
position RMSE against the corrected poses 1.30 / 1.07 / 0.95 m without loop closure, 0.20 /
1.06 / 0.37 m with it, from 45 / 5 / 23 loop edges of which 0 / 2 / 3 are more than 0.3 m or
3 deg off: those agree with the others within what the chain may drift (see the README's Real
logs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from fleetmap.agents.scan_matching import wall_hits
from fleetmap.gridmap.consistency import CycleNoise, cycle_agrees, cycle_misclosure, maximum_clique
from fleetmap.gridmap.matching import PointsField
from fleetmap.gridmap.pose_graph import optimise_pose_graph
from fleetmap.gridmap.transform import Pose2, apply, compose, invert, moved_apart, wrap_angle


@dataclass(frozen=True)
class LoopConfig:
    submap_scans: int = 10  # nodes (scans kept, see node_distance_m) per frozen submap
    try_every_scans: int = 3  # look for a loop every n nodes
    min_gap_scans: int = 30  # submaps younger than this many nodes: the scan matcher's business
    window_m: float = 0.3  # search half-width right after the submap ...
    window_growth: float = 0.02  # ... plus this share of the path travelled since [m/m]
    window_max_m: float = 2.0
    window_rad: float = math.radians(15.0)
    step_rad: float = math.radians(0.5)
    reach_m: float = 3.0  # submaps whose centre is further than window + reach: not tried
    max_candidates: int = 3  # nearest submaps tried per attempt
    min_score: float = 0.6  # mean likelihood field (0..1) at the scan's points
    # ... and by this much more than anywhere apart_m or apart_rad from the match (a corridor
    # fits its scans anywhere along it: wrong loops are worse than missed ones)
    min_margin: float = 0.05
    apart_m: float = 0.3
    apart_rad: float = math.radians(3.0)
    sigma_cells: float = 1.5  # likelihood field of a submap
    range_cap_m: float = 12.0  # longer returns are too sparse to match on
    beam_stride: int = 2
    min_points: int = 30
    step_sigma_m: float = 0.05  # uncertainty of a matched step
    step_sigma_rad: float = math.radians(1.0)
    loop_sigma_m: float = 0.05
    loop_sigma_rad: float = math.radians(1.0)
    huber_sigmas: float = 10.0  # residuals beyond this many sigmas count linearly
    max_iterations: int = 100  # of Levenberg-Marquardt
    # A scan becomes a node only once the robot moved or turned this much since the last one (a
    # robot at rest, as a replayed one after its segment, adds nothing but work).
    node_distance_m: float = 0.2
    node_angle_rad: float = math.radians(2.0)
    # Raw odometry between nodes as edges of their own beside the matched steps (odometry
    # drifts in heading, a matcher slides along corridors: each holds what the other loses).
    odometry_edges: bool = False
    odometry_sigma_m: float = 0.05
    odometry_sigma_rad: float = math.radians(5.0)
    # Loop candidates become edges once this many agree pairwise (one alone may be a twin).
    min_agreeing: int = 2
    pcm_window: int = 200  # latest candidates tested against each other (older ones settled)
    cycle_noise: CycleNoise = CycleNoise()
    # Fit each match to the submap's walls (PointsField.refine), held towards the match with
    # refine_hold_m, unless fewer than refine_min_near of the points lie near its hits.
    refine: bool = True
    refine_hold_m: float = 0.05
    refine_sigma_m: float = 0.03
    refine_min_near: float = 0.5
    # A refined loop pins the pose in x and y as its fit does: loop_sigma_m in the direction
    # the walls pin best, up to max_sigma_ratio times that where they pin less.
    shaped_loops: bool = True
    max_sigma_ratio: float = 30.0

    def __post_init__(self) -> None:
        for name in (
            "window_m",
            "window_max_m",
            "window_rad",
            "step_rad",
            "sigma_cells",
            "range_cap_m",
            "step_sigma_m",
            "step_sigma_rad",
            "loop_sigma_m",
            "loop_sigma_rad",
            "huber_sigmas",
            "odometry_sigma_m",
            "odometry_sigma_rad",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"loop closure {name} must be positive, got {getattr(self, name)!r}"
                )
        if (
            min(
                self.submap_scans,
                self.try_every_scans,
                self.max_candidates,
                self.beam_stride,
                self.min_points,
                self.max_iterations,
                self.min_agreeing,
                self.pcm_window,
            )
            < 1
            or self.min_gap_scans < 0
        ):
            raise ValueError("loop closure counts must be >= 1 (min_gap_scans >= 0)")


# Submaps whose points fields a robot holds at once, the most recently tried: a field is about
# 10 MB (the likelihood field and its maxima over the submap), and a loop search tries the
# max_candidates nearest, so holding them all grew an agent by some 2 MB per second of
# exploring (16 robots on 60 x 40 m ran out of 24 GiB at 750 s). One let go is built again
# from its points when a search tries it again.
FIELDS_HELD = 12


class _Submap:
    """A frozen run of nodes' hits, with the views they were seen from (unit vectors to the
    sensor), in the frame of its first node (the anchor). Its points
    field is built when a loop search tries it (most submaps of an exploring robot are tried
    late or never), and let go (release) when others were tried since."""

    def __init__(
        self,
        anchor: int,
        last: int,
        xs_m: np.ndarray,
        ys_m: np.ndarray,
        views: tuple[np.ndarray, np.ndarray],
        resolution_m: float,
        sigma_cells: float,
        margin_m: float,
    ):
        self.anchor = anchor  # node whose frame the submap is in
        self.last = last  # its newest node
        self.centre = (float(xs_m.mean()), float(ys_m.mean()))
        self._points = (xs_m, ys_m)
        self._field_args = (resolution_m, sigma_cells, margin_m, views)
        self._hits: PointsField | None = None

    @property
    def hits(self) -> PointsField:
        """The likelihood field of its hits (and where in its cell each fell)."""
        if self._hits is None:
            self._hits = PointsField(*self._points, *self._field_args)
        return self._hits

    def release(self) -> None:
        """Let the field go (its points stay, to build it again)."""
        self._hits = None


@dataclass(frozen=True)
class LoopEdge:
    anchor: int
    node: int
    score: float
    rival: float  # best score apart from the match
    # The (3, 3) information of the edge's error when its fit shapes it (shaped_loops): x-y as
    # the fit's walls pin them, much weaker along a corridor; None: the loop sigmas.
    information: np.ndarray | None = field(default=None, compare=False, repr=False)


class LoopCloser:
    """The pose graph of one robot's scans; add() each scan with its matched pose."""

    def __init__(
        self, angles_rad: np.ndarray, resolution_m: float, config: LoopConfig = LoopConfig()
    ):
        self.config = config
        self.angles = np.asarray(angles_rad, dtype=np.float64)
        self.res = resolution_m
        self.poses: list[Pose2] = []  # of each node
        self.node_scans: list[int] = []  # which scan (counting every add) each node is
        self.scans_added = 0
        self.ranges: list[np.ndarray] = []
        self.travelled_m: list[float] = []  # path length at each node
        self._steps: list[Pose2] = []  # matched step from node k to k + 1
        self.odometry: list[Pose2 | None] = []  # raw odometry at each node, when given
        self.candidates: list[tuple[LoopEdge, Pose2]] = []  # the latest loops found
        self.settled: list[tuple[LoopEdge, Pose2]] = []  # trusted ones older than those
        self.candidates_found = 0
        self._agree = np.zeros((0, 0), dtype=bool)  # which candidates agree pairwise
        self._clique: list[int] = []  # the largest set of them agreeing pairwise
        self.loops: list[tuple[LoopEdge, Pose2]] = []  # the agreeing candidates: graph edges
        self._chain: list[Pose2] = []  # node poses by matched steps alone, never optimised
        self.submaps: list[_Submap] = []
        self._fields: list[_Submap] = []  # submaps whose fields are held, least recent first

    @property
    def steps(self) -> list[Pose2]:
        """The matched step from each node to the next (node k's pose of node k + 1)."""
        return list(self._steps)

    def add(self, pose: Pose2, ranges_m: np.ndarray, odometry: Pose2 | None = None) -> bool:
        """Add the scan taken at pose (the matcher's estimate; odometry: the raw odometry
        pose then, for odometry_edges) unless the robot barely moved since the last node; True
        when the trusted loops changed and the graph was optimised (self.poses then holds the
        corrected poses of every node)."""
        c = self.config
        self.scans_added += 1
        if self.poses:
            prev = self.poses[-1]
            if not moved_apart(prev, pose, c.node_distance_m, c.node_angle_rad):
                return False
            self._steps.append(compose(invert(prev), pose))
            self._chain.append(compose(self._chain[-1], self._steps[-1]))
            self.travelled_m.append(self.travelled_m[-1] + math.dist(prev[:2], pose[:2]))
        else:
            self.travelled_m.append(0.0)
            self._chain.append(pose)
        self.poses.append(pose)
        self.odometry.append(odometry)
        self.node_scans.append(self.scans_added - 1)
        self.ranges.append(np.asarray(ranges_m, dtype=np.float64))
        k = len(self.poses) - 1
        if (k + 1) % c.submap_scans == 0:
            self._freeze_submap(k + 1 - c.submap_scans, k)
        if k % c.try_every_scans or not self.submaps:
            return False
        found = self._find_loop(k)
        if found is None or not self._trust(found):
            return False
        self._optimise()
        return True

    # --- pairwise consistency ------------------------------------------------------------
    def _trust(self, found: tuple[LoopEdge, Pose2]) -> bool:
        """Add a candidate; True when the trusted loops changed so that the graph must be
        optimised again: one was dropped, or a new one is more than its sigmas off the current
        poses (one the poses already fit moves nothing: the scan matcher had found the place
        again).

        The trusted loops are those settled for good plus the largest pairwise agreeing set
        of the latest pcm_window candidates (once it holds min_agreeing). A candidate leaving
        the window settles if it is in that set and is dropped if not, which bounds the work
        per candidate however long the robot drives."""
        if len(self.candidates) == self.config.pcm_window:
            oldest = self.candidates.pop(0)
            if 0 in self._clique and len(self._clique) >= self.config.min_agreeing:
                self.settled.append(oldest)
            self._agree = self._agree[1:, 1:]
            self._clique = [m - 1 for m in self._clique if m > 0]
        self.candidates_found += 1
        n = len(self.candidates)
        agree = np.zeros((n + 1, n + 1), dtype=bool)
        agree[:n, :n] = self._agree
        for m, other in enumerate(self.candidates):
            agree[m, n] = agree[n, m] = self._agreeing(found, other)
        self.candidates.append(found)
        self._agree = agree
        if self._clique and agree[n, self._clique].all():
            # Agrees with the whole largest set: the set plus it is the largest now.
            self._clique = self._clique + [n]
        else:
            self._clique = maximum_clique(agree)
        window = (
            [self.candidates[m] for m in self._clique]
            if len(self._clique) >= self.config.min_agreeing
            else []
        )
        loops = self.settled + window
        before = {(e.anchor, e.node) for e, _ in self.loops}
        added = [loop for loop in loops if (loop[0].anchor, loop[0].node) not in before]
        dropped = len(before) + len(added) > len(loops)
        self.loops = loops
        return dropped or not all(self._fits(loop) for loop in added)

    def _fits(self, loop: tuple[LoopEdge, Pose2]) -> bool:
        """Whether the current poses already hold the loop within its sigmas."""
        edge, z = loop
        now = compose(invert(self.poses[edge.anchor]), self.poses[edge.node])
        return (
            math.dist(now[:2], z[:2]) <= self.config.loop_sigma_m
            and abs(wrap_angle(now[2] - z[2])) <= self.config.loop_sigma_rad
        )

    def _agreeing(self, one: tuple[LoopEdge, Pose2], other: tuple[LoopEdge, Pose2]) -> bool:
        """Whether two loop candidates' cycle closes through the chains of matched steps."""
        (e1, z1), (e2, z2) = one, other
        chain, walked = self._chain, self.travelled_m
        miss = cycle_misclosure(
            z1,
            z2,
            compose(invert(chain[e1.node]), chain[e2.node]),
            compose(invert(chain[e2.anchor]), chain[e1.anchor]),
        )
        length = abs(walked[e2.node] - walked[e1.node]) + abs(walked[e1.anchor] - walked[e2.anchor])
        return cycle_agrees(miss, length, self.config.cycle_noise)

    # --- submaps and loop search ---------------------------------------------------------
    def _points(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Scan k's returns within range_cap_m, in its own frame [m]."""
        return wall_hits(self.ranges[k], self.angles, self.config.range_cap_m)

    def _freeze_submap(self, first: int, last: int) -> None:
        anchor = invert(self.poses[first])
        xs, ys, view_xs, view_ys = [], [], [], []
        for k in range(first, last + 1):
            sensor = compose(anchor, self.poses[k])
            x, y = apply(sensor, *self._points(k))
            dx, dy = sensor[0] - x, sensor[1] - y
            reach = np.maximum(np.hypot(dx, dy), 1e-9)
            xs.append(x)
            ys.append(y)
            view_xs.append(dx / reach)
            view_ys.append(dy / reach)
        x, y = np.concatenate(xs), np.concatenate(ys)
        if x.size >= self.config.min_points:
            views = (np.concatenate(view_xs), np.concatenate(view_ys))
            self.submaps.append(
                _Submap(
                    first,
                    last,
                    x,
                    y,
                    views,
                    self.res,
                    self.config.sigma_cells,
                    self.config.window_max_m,
                )
            )

    def _hold(self, s: _Submap) -> None:
        """s is tried now: its field is held, and the least recent beyond FIELDS_HELD go."""
        if s in self._fields:
            self._fields.remove(s)
        self._fields.append(s)
        while len(self._fields) > FIELDS_HELD:
            self._fields.pop(0).release()

    def _find_loop(self, k: int) -> tuple[LoopEdge, Pose2] | None:
        """The best match of scan k against old submaps near it: (edge, pose of k in the
        anchor's frame), or None when none scores min_score."""
        c = self.config
        px, py = self._points(k)
        px, py = px[:: c.beam_stride], py[:: c.beam_stride]
        if px.size < c.min_points:
            return None
        tried = []
        for s in self.submaps:
            if s.last > k - c.min_gap_scans:
                continue
            since_m = self.travelled_m[k] - self.travelled_m[s.anchor]
            window = min(c.window_max_m, c.window_m + c.window_growth * since_m)
            guess = compose(invert(self.poses[s.anchor]), self.poses[k])
            off = math.dist(guess[:2], s.centre)
            if off <= window + c.reach_m:
                tried.append((off, s, guess, window))
        best = None
        for _, s, guess, window in sorted(tried, key=lambda t: t[0])[: c.max_candidates]:
            self._hold(s)
            # The rival's search is needed only for a match that would be kept.
            floor = c.min_score if best is None else max(c.min_score, best[0].score)
            pose, score, rival = s.hits.match(
                px, py, guess, window, c.window_rad, c.step_rad, c.apart_m, c.apart_rad, floor
            )
            if (
                score >= c.min_score
                and score - rival >= c.min_margin
                and (best is None or score > best[0].score)
            ):
                best = (LoopEdge(s.anchor, k, score, rival), pose, s)
        if best is None:
            return None
        edge, pose, s = best
        if not c.refine:
            return edge, pose
        fitted, near = s.hits.refine(px, py, pose, c.refine_hold_m, c.refine_sigma_m)
        if near < c.refine_min_near or math.dist(fitted[:2], pose[:2]) > c.apart_m:
            return edge, pose
        if not c.shaped_loops:
            return edge, fitted
        xy = _scaled_information(
            s.hits.information(px, py, fitted)[:2, :2], c.loop_sigma_m, c.max_sigma_ratio
        )
        return replace(edge, information=_edge_information(xy, fitted[2], c.loop_sigma_rad)), fitted

    # --- optimisation --------------------------------------------------------------------
    def _optimise(self) -> None:
        c = self.config
        n = len(self.poses)
        ei = list(range(n - 1)) + [e.anchor for e, _ in self.loops]
        ej = list(range(1, n)) + [e.node for e, _ in self.loops]
        z = self._steps + [p for _, p in self.loops]
        w_xy = [1 / c.step_sigma_m] * (n - 1) + [1 / c.loop_sigma_m] * len(self.loops)
        w_th = [1 / c.step_sigma_rad] * (n - 1) + [1 / c.loop_sigma_rad] * len(self.loops)
        information = {
            n - 1 + m: edge.information
            for m, (edge, _) in enumerate(self.loops)
            if edge.information is not None
        }
        if c.odometry_edges:
            odo = self.odometry
            for k in range(n - 1):
                if odo[k] is not None and odo[k + 1] is not None:
                    ei.append(k)
                    ej.append(k + 1)
                    z.append(compose(invert(odo[k]), odo[k + 1]))
                    w_xy.append(1 / c.odometry_sigma_m)
                    w_th.append(1 / c.odometry_sigma_rad)
        self.poses = optimise_pose_graph(
            self.poses,
            np.array(ei),
            np.array(ej),
            np.array(z, dtype=np.float64),
            np.array(w_xy),
            np.array(w_th),
            c.huber_sigmas,
            c.max_iterations,
            information,
        )


def _scaled_information(H: np.ndarray, sigma_m: float, max_ratio: float) -> np.ndarray:
    """H's shape at the scale of sigma_m in its best pinned direction; no direction weaker than
    max_ratio x sigma_m (a fit's points are not independent: their count says little)."""
    values, vectors = np.linalg.eigh(H)
    top = max(float(values[-1]), 1e-12)
    values = np.clip(values, top / max_ratio**2, top) / (top * sigma_m**2)
    return (vectors * values) @ vectors.T


def _edge_information(
    xy_information: np.ndarray, heading_rad: float, sigma_rad: float
) -> np.ndarray:
    """The (3, 3) information of a loop edge in the frame its error is measured in (the
    measured pose's own: R^T of the anchor-frame offset), theta held by sigma_rad."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    R = np.array([[c, -s], [s, c]])
    out = np.zeros((3, 3))
    out[:2, :2] = R.T @ xy_information @ R
    out[2, 2] = 1 / sigma_rad**2
    return out
