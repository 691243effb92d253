"""Merging as a multi-robot pose graph (as Swarm-SLAM and Kimera-Multi merge): once robots
share a cluster, their finished submaps are matched to each other's, the matches kept are
those that agree pair by pair (pairwise consistency maximisation, gridmap.consistency), and
every submap's pose in the cluster frame comes from optimising one graph over all of them.

A whole-map merge places a robot's map by one rigid pose, so the drift inside each robot's map
stays: a wall seen by two robots is drawn twice where their maps bend apart. Here each submap
is a node; consecutive submaps of a robot are tied by the relative pose its own estimate gives
them (trusted less the longer the path between them: drift; the anchor's are held as sent, its
map being the frame the others were merged onto), each robot's first submap to the anchor's by
the merge's alignment (loosely: it was fitted to whole maps), and submaps of two robots by
their matches. The optimum moves each submap by what the other robots' maps say,
and the merger places each robot's submaps there (merger.robot_maps: placement corrections).

Matches are searched near where the cluster's alignment already puts the two submaps (a window
of window_m and window_rad): tens of milliseconds per pair, not the seconds of a global search.
A match is a candidate when it scores min_score and beats anything apart from it by
min_margin; between two robots the candidates kept are the largest set agreeing pairwise (each
pair's cycle through the two robots' chains of submaps closes within their drift), once it holds
min_agreeing. As in the robots' own loop closure (agents.loop_closure), only the latest
pcm_window candidates of a pair are tested against each other: an older one stays trusted if it
was when it left, so the test's cost stays bounded however long a run.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from fleetmap.gridmap.cells import OCCUPIED, classify
from fleetmap.gridmap.consistency import CycleNoise, cycle_agrees, cycle_misclosure, maximum_clique
from fleetmap.gridmap.grid import Grid
from fleetmap.gridmap.matching import PointsField
from fleetmap.gridmap.pose_graph import optimise_pose_graph
from fleetmap.gridmap.transform import IDENTITY, Pose2, apply, compose, invert


@dataclass(frozen=True)
class JointGraphConfig:
    """Settings of the joint graph (the merger's are these defaults)."""

    reach_m: float = 4.0  # submaps whose centres lie this near in the cluster frame are tried
    window_m: float = 1.0  # search half-width around the cluster's placement [m]
    window_rad: float = math.radians(8.0)
    step_rad: float = math.radians(0.5)
    min_score: float = 0.55  # mean likelihood field (0..1) at the source submap's points
    min_margin: float = 0.05  # over the best pose apart_m or apart_rad from the match
    apart_m: float = 0.3
    apart_rad: float = math.radians(3.0)
    refine: bool = True
    refine_hold_m: float = 0.05
    refine_sigma_m: float = 0.03
    min_overlap: float = 0.4  # share of the source's points on the target's known cells
    min_agreeing: int = 2  # matches of a robot pair that must agree before any is trusted
    # The latest candidates of a robot pair tested against each other; an older one leaves
    # trusted for good if it was, else dropped (the test costs the window's square).
    pcm_window: int = 100
    fields_held: int = 64  # submaps' likelihood fields kept for matching onto (least recent go)
    max_points: int = 600  # a source submap's occupied cells, evenly thinned
    min_points: int = 150  # submaps with fewer occupied cells are not matched
    max_tries: int = 24  # submap pairs matched per round (the rest wait for the next)
    sigma_cells: float = 1.5
    match_sigma_m: float = 0.05
    match_sigma_rad: float = math.radians(1.0)
    # A robot's own chain of submaps: sigma of the relative pose of two consecutive ones,
    # base plus drift per metre of path between their origins.
    chain_sigma_m: float = 0.05
    chain_sigma_rad: float = math.radians(1.0)
    chain_drift_m_per_m: float = 0.02
    chain_drift_rad_per_m: float = math.radians(0.25)
    # The first robot's (the anchor's) submaps are held as it sent them: its map is the
    # cluster's frame and what the others were merged onto; bending it would move the
    # reference that later merges are measured against.
    anchor_sigma_m: float = 0.001
    anchor_sigma_rad: float = math.radians(0.01)
    merge_sigma_m: float = 0.3  # a robot's first submap against the anchor's, by the merge
    merge_sigma_rad: float = math.radians(3.0)
    cycle_noise: CycleNoise = CycleNoise()
    # A robot's submaps are placed again only when the graph moves one of them this far: each
    # placement moves the frontiers the assignment sees, and a few millimetres say nothing.
    min_move_m: float = 0.03
    min_move_rad: float = math.radians(0.3)
    huber_sigmas: float = 3.0
    max_iterations: int = 50


@dataclass(frozen=True)
class RobotSubmaps:
    """What the joint graph needs of one robot: its submaps (id -> grid in the submap's frame),
    their poses in its own frame as it sent them (row k: submap k), where its cluster now
    places its frame, the corrections its submaps are placed with in that frame (submap k
    at corrections[k] o poses[k]; none: as sent), and where the merge put its frame (the
    whole-map alignment the graph's merge edge measures; None: where it is now)."""

    submaps: dict[int, Grid]
    poses: np.ndarray
    T_cluster_robot: Pose2
    corrections: dict[int, Pose2] = field(default_factory=dict)
    T_merged: Pose2 | None = None

    def merged_pose(self, submap: int) -> Pose2:
        """Where the merge placed a submap: the merged frame and the pose as sent."""
        frame = self.T_cluster_robot if self.T_merged is None else self.T_merged
        return compose(frame, tuple(self.poses[submap]))

    def finished(self) -> list[int]:
        """Submaps the robot no longer adds to (all but its newest) that have a pose."""
        if not self.submaps:
            return []
        newest = max(self.submaps)
        return [s for s in sorted(self.submaps) if s < newest and s < len(self.poses)]


@dataclass(frozen=True)
class SubmapMatch:
    """Robot b's submap sb found at z in the frame of robot a's submap sa (a before b)."""

    a: str
    sa: int
    b: str
    sb: int
    z: Pose2
    score: float
    rival: float


@dataclass
class _Points:
    """A submap's occupied cell centres in its frame [m]: all of them (the field it is matched
    onto, built when first needed) and evenly thinned (what is matched onto others)."""

    xs: np.ndarray
    ys: np.ndarray
    source_xs: np.ndarray
    source_ys: np.ndarray
    centre: tuple[float, float]
    resolution_m: float
    grid: Grid  # the submap itself (its known cells score the overlap)
    field: PointsField | None = None


@dataclass
class _PairMatches:
    """One robot pair's candidates: the latest (window) with which of them agree pairwise,
    and those trusted before they left it (settled)."""

    window: list[SubmapMatch] = field(default_factory=list)
    agree: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    settled: list[SubmapMatch] = field(default_factory=list)
    clique: list[int] = field(default_factory=list)

    def add(self, match: SubmapMatch, agrees_with: np.ndarray, min_agreeing: int) -> None:
        """A new candidate, agreeing with the window's members where agrees_with is True."""
        n = len(self.window)
        agree = np.zeros((n + 1, n + 1), dtype=bool)
        agree[:n, :n] = self.agree
        agree[n, :n] = agree[:n, n] = agrees_with
        self.window.append(match)
        self.agree = agree
        self.clique = maximum_clique(agree)
        if len(self.clique) < min_agreeing:
            self.clique = []

    def drop_oldest(self) -> None:
        """The oldest candidate leaves the window: settled if it is trusted now."""
        if 0 in self.clique:
            self.settled.append(self.window[0])
        self.window.pop(0)
        self.agree = self.agree[1:, 1:]
        self.clique = [i - 1 for i in self.clique if i > 0]

    def trusted(self) -> list[SubmapMatch]:
        return self.settled + [self.window[i] for i in sorted(self.clique)]


@dataclass
class JointGraph:
    """The submap matches between robots, and the optimised submap poses of a cluster."""

    config: JointGraphConfig = field(default_factory=JointGraphConfig)
    pairs: dict[tuple[str, str], _PairMatches] = field(default_factory=dict)
    tried: set[tuple[str, int, str, int]] = field(default_factory=set)
    matches_tried: int = 0
    candidates_found: int = 0
    optimisations: int = 0
    trusted_at_last: int = 0  # trusted matches in the last optimisation
    match_cpu_s: list[float] = field(default_factory=list)
    _points: dict[tuple[str, int], _Points | None] = field(default_factory=dict)
    _fields: list[tuple[str, int]] = field(default_factory=list)  # held, least recent first

    # --- matches -------------------------------------------------------------------------
    def search(self, robots: dict[str, RobotSubmaps], order: list[str]) -> int:
        """Match untried pairs of finished submaps of two robots of one cluster whose centres
        the cluster places within reach_m, nearest first, at most max_tries; returns the
        number of candidates found."""
        c = self.config
        pairs = []
        names = [r for r in order if r in robots]
        for ia, a in enumerate(names):
            for b in names[ia + 1 :]:
                for sa in robots[a].finished():
                    pa = self._submap_points(a, sa, robots[a].submaps[sa])
                    if pa is None:
                        continue
                    Ga = _placed_pose(robots[a], sa)
                    ca = apply(Ga, *pa.centre)
                    for sb in robots[b].finished():
                        if (a, sa, b, sb) in self.tried:
                            continue
                        pb = self._submap_points(b, sb, robots[b].submaps[sb])
                        if pb is None:
                            continue
                        Gb = _placed_pose(robots[b], sb)
                        d = math.dist(ca, apply(Gb, *pb.centre))
                        if d <= c.reach_m:
                            pairs.append((d, a, sa, b, sb, compose(invert(Ga), Gb)))
        found = 0
        for _, a, sa, b, sb, guess in sorted(pairs, key=lambda p: p[0])[: c.max_tries]:
            self.tried.add((a, sa, b, sb))
            match = self._match(a, sa, b, sb, guess)
            if match is not None:
                self.add_candidate(match, robots)
                found += 1
        return found

    def add_candidate(self, match: SubmapMatch, robots: dict[str, RobotSubmaps]) -> None:
        """A match found (or given): tested against its pair's window, with the robots'
        chains of submaps as they are now."""
        c = self.config
        pair = self.pairs.setdefault((match.a, match.b), _PairMatches())
        if len(pair.window) == c.pcm_window:
            pair.drop_oldest()
        row = np.array([self._agreeing(match, m, robots) for m in pair.window], dtype=bool)
        pair.add(match, row, c.min_agreeing)
        self.candidates_found += 1

    def _submap_points(self, robot: str, submap: int, grid: Grid) -> _Points | None:
        key = (robot, submap)
        if key not in self._points:
            self._points[key] = _occupied_points(grid, self.config)
        return self._points[key]

    def _match(self, a: str, sa: int, b: str, sb: int, guess: Pose2) -> SubmapMatch | None:
        c = self.config
        target, source = self._points[(a, sa)], self._points[(b, sb)]
        t0 = time.process_time()
        self._hold((a, sa))
        pose, score, rival = target.field.match(
            source.source_xs,
            source.source_ys,
            guess,
            c.window_m,
            c.window_rad,
            c.step_rad,
            c.apart_m,
            c.apart_rad,
            c.min_score,
        )
        self.matches_tried += 1
        self.match_cpu_s.append(time.process_time() - t0)
        # Scored over the overlap: the source's points off the target's known cells have no
        # wall to land on, however right the pose.
        inside = _share_inside(source, pose, target.grid)
        if inside < c.min_overlap:
            return None
        score, rival = score / inside, rival / inside
        if score < c.min_score or score - rival < c.min_margin:
            return None
        if c.refine:  # the field peaks on cell centres: fit point to line for the last cm
            fitted, near = target.field.refine(
                source.source_xs, source.source_ys, pose, c.refine_hold_m, c.refine_sigma_m
            )
            if near >= c.min_overlap and math.dist(fitted[:2], pose[:2]) <= c.apart_m:
                pose = fitted
        return SubmapMatch(a, sa, b, sb, pose, score, rival)

    def _hold(self, key: tuple[str, int]) -> None:
        """Build (or keep) a submap's field to match onto; the least recent beyond
        fields_held are let go (their points stay, to build them again)."""
        c, target = self.config, self._points[key]
        if target.field is None:
            target.field = PointsField(
                target.xs, target.ys, target.resolution_m, c.sigma_cells, c.window_m + c.reach_m
            )
        if key in self._fields:
            self._fields.remove(key)
        self._fields.append(key)
        while len(self._fields) > c.fields_held:
            self._points[self._fields.pop(0)].field = None

    def facts(self) -> dict:
        """Counts for nodes/merger.json."""
        cpu = self.match_cpu_s
        return {
            "matches_tried": self.matches_tried,
            "candidates": self.candidates_found,
            "optimisations": self.optimisations,
            "trusted_at_last": self.trusted_at_last,
            "match_cpu_ms_median": round(1000 * float(np.median(cpu)), 3) if cpu else None,
            "match_cpu_ms_max": round(1000 * max(cpu), 3) if cpu else None,
        }

    def forget(self, group: set[str], others: set[str]) -> None:
        """Drop the matches (and tries) between robots of group and others: their merge was
        undone, so what placed them side by side was wrong."""

        def across(x: str, y: str) -> bool:
            return (x in group and y in others) or (x in others and y in group)

        self.pairs = {k: v for k, v in self.pairs.items() if not across(*k)}
        self.tried = {t for t in self.tried if not across(t[0], t[2])}

    # --- pairwise consistency ------------------------------------------------------------
    def trusted(self, robots: dict[str, RobotSubmaps]) -> list[SubmapMatch]:
        """Per pair of the robots, the largest set of its latest candidates agreeing pairwise
        (when it holds min_agreeing; each pair tested with the robots' chains as they were
        when the newer came), and those trusted before they left the window."""
        out: list[SubmapMatch] = []
        for (a, b), pair in sorted(self.pairs.items()):
            if a in robots and b in robots:
                out += pair.trusted()
        return out

    def _agreeing(self, m1: SubmapMatch, m2: SubmapMatch, robots: dict[str, RobotSubmaps]) -> bool:
        """Whether m1, b's chain from m1.sb to m2.sb, m2 back and a's chain from m2.sa to
        m1.sa close a cycle within the chains' drift."""
        pa, pb = robots[m1.a].poses, robots[m1.b].poses
        miss = cycle_misclosure(
            m1.z,
            m2.z,
            _between(pb, m1.sb, m2.sb),
            _between(pa, m2.sa, m1.sa),
        )
        length = _path_m(pa, m1.sa, m2.sa) + _path_m(pb, m1.sb, m2.sb)
        return cycle_agrees(miss, length, self.config.cycle_noise)

    # --- optimisation --------------------------------------------------------------------
    def optimise(
        self, robots: dict[str, RobotSubmaps], order: list[str]
    ) -> dict[str, dict[int, Pose2]] | None:
        """Every finished submap's pose in the cluster frame from the joint graph (the first
        robot of order that has submaps holds its first one fixed), or None without a trusted
        match; robots no trusted match reaches keep their placement."""
        trusted = self.trusted(robots)
        if not trusted:
            return None
        self.trusted_at_last = len(trusted)
        c = self.config
        linked = {m.a for m in trusted} | {m.b for m in trusted}
        names = [r for r in order if r in linked and robots[r].finished()]
        index: dict[tuple[str, int], int] = {}
        guess: list[Pose2] = []
        for r in names:
            for s in robots[r].finished():
                index[(r, s)] = len(guess)
                guess.append(_placed_pose(robots[r], s))
        ei, ej, z, w_xy, w_th = [], [], [], [], []

        def edge(i: int, j: int, zz: Pose2, sigma_m: float, sigma_rad: float) -> None:
            ei.append(i)
            ej.append(j)
            z.append(zz)
            w_xy.append(1.0 / sigma_m)
            w_th.append(1.0 / sigma_rad)

        first = names[0]
        for r in names:
            done = robots[r].finished()
            poses = robots[r].poses
            for s, t in itertools.pairwise(done):
                d = _path_m(poses, s, t)
                sigmas = (
                    (c.anchor_sigma_m, c.anchor_sigma_rad)
                    if r == first
                    else (
                        c.chain_sigma_m + c.chain_drift_m_per_m * d,
                        c.chain_sigma_rad + c.chain_drift_rad_per_m * d,
                    )
                )
                edge(index[(r, s)], index[(r, t)], _between(poses, s, t), *sigmas)
            if r != first:  # the merge: r's first submap against first's, as the merge put them
                s0 = robots[first].finished()[0]
                edge(
                    index[(first, s0)],
                    index[(r, done[0])],
                    compose(invert(robots[first].merged_pose(s0)), robots[r].merged_pose(done[0])),
                    c.merge_sigma_m,
                    c.merge_sigma_rad,
                )
        for m in trusted:
            if (m.a, m.sa) in index and (m.b, m.sb) in index:
                edge(
                    index[(m.a, m.sa)], index[(m.b, m.sb)], m.z, c.match_sigma_m, c.match_sigma_rad
                )
        fitted = optimise_pose_graph(
            guess,
            np.array(ei),
            np.array(ej),
            np.array(z, dtype=np.float64),
            np.array(w_xy),
            np.array(w_th),
            c.huber_sigmas,
            c.max_iterations,
        )
        self.optimisations += 1
        out: dict[str, dict[int, Pose2]] = {r: {} for r in names}
        for (r, s), k in index.items():
            out[r][s] = fitted[k]
        return out


def moves(robot: RobotSubmaps, fitted: dict[int, Pose2], c: JointGraphConfig) -> bool:
    """Whether the graph moves any of the robot's submaps min_move_m or min_move_rad from
    where they are placed now."""
    for s, G in fitted.items():
        d = compose(invert(_placed_pose(robot, s)), G)
        if math.hypot(d[0], d[1]) >= c.min_move_m or abs(d[2]) >= c.min_move_rad:
            return True
    return False


def placement(robot: RobotSubmaps, fitted: dict[int, Pose2]) -> tuple[Pose2, dict[int, Pose2]]:
    """The robot's frame in the cluster and its submaps' corrections that place each fitted
    submap where the graph put it: the frame is where the graph put its newest finished
    submap (so that submap, the one growing and the robot itself need no correction), and
    every other fitted submap is corrected within that frame."""
    newest = max(fitted)
    frame = compose(fitted[newest], invert(tuple(robot.poses[newest])))
    T_frame = invert(frame)
    corrections = {
        s: compose(compose(T_frame, G), invert(tuple(robot.poses[s])))
        for s, G in fitted.items()
        if s != newest
    }
    return frame, corrections


def _occupied_points(grid: Grid, c: JointGraphConfig) -> _Points | None:
    """Occupied cell centres of a submap in its frame [m], evenly thinned to max_points."""
    if not grid.shape[0]:
        return None
    rr, cc = np.nonzero(classify(grid["value"], grid["known"]) == OCCUPIED)
    if rr.size < c.min_points:
        return None
    res = grid.spec.resolution_m
    xs = (cc + grid.i0 + 0.5) * res
    ys = (rr + grid.j0 + 0.5) * res
    keep = np.linspace(0, rr.size - 1, min(c.max_points, rr.size)).astype(np.int64)
    centre = (float(xs.mean()), float(ys.mean()))
    return _Points(xs, ys, xs[keep], ys[keep], centre, res, grid)


def _share_inside(source: _Points, pose: Pose2, target: Grid) -> float:
    """The share of the source's thinned points that land on a known cell of the target
    grid when placed at pose (in the target's frame)."""
    x, y = apply(pose, source.source_xs, source.source_ys)
    res = target.spec.resolution_m
    r, col = target.to_index(np.floor(x / res).astype(np.int64), np.floor(y / res).astype(np.int64))
    h, w = target.shape
    ok = (r >= 0) & (r < h) & (col >= 0) & (col < w)
    known = np.zeros(x.size, bool)
    known[ok] = target["known"][r[ok], col[ok]] != 0
    return float(known.mean()) if x.size else 0.0


def _placed_pose(robot: RobotSubmaps, submap: int) -> Pose2:
    """Where the cluster now places a submap: its robot's frame, its correction, its pose."""
    corrected = compose(robot.corrections.get(submap, IDENTITY), tuple(robot.poses[submap]))
    return compose(robot.T_cluster_robot, corrected)


def _between(poses: np.ndarray, s: int, t: int) -> Pose2:
    """Submap t's pose in submap s's frame, by the robot's own poses."""
    return compose(invert(tuple(poses[s])), tuple(poses[t]))


def _path_m(poses: np.ndarray, s: int, t: int) -> float:
    """Path length [m] along the robot's submap origins from s to t (either order)."""
    lo, hi = min(s, t), max(s, t)
    steps = np.diff(poses[lo : hi + 1, :2], axis=0)
    return float(np.hypot(steps[:, 0], steps[:, 1]).sum())
