"""Scan-to-map matching: Gauss-Newton from the odometry prediction on the scan's points against
the walls' lines (point to line, on where in its cell each wall hit fell), held towards the
prediction as Cartographer's scan matcher is, so each robot's own map stays crisp despite
odometry drift. Odometry is off by millimetres per scan, well inside the fit's reach, so a
correlative search on a likelihood field over a small window around the prediction runs only
when that fit keeps less than fit_first_share of the points on walls or ends outside the
window; the fit then starts again from the best place it found.

A point pairs only with walls seen from its side (each cell keeps the sum of its hits' views):
the two faces of a 0.1 m wall lie within the pairing reach, and a robot going through a door,
seeing the far face for the first time, would otherwise fit it to the near face and slide
back by up to the wall's thickness at every door.

Scans are matched against a reference map of their own, into which a scan goes only once the
robot has moved insert_distance_m or turned insert_angle_rad since the last one went in (a
motion filter, as Hector's map update thresholds and Cartographer's). Otherwise a robot standing
still re-inserts the same view at its latest estimate, the next match follows what that shifted,
and the estimate can walk off.

The likelihood field of the search, when it is needed, is rebuilt if it was built refresh_scans
scans ago or refresh_m from where the robot is now (it covers the sensor's reach plus
refresh_m); the walls' lines of the fit are taken fresh for every scan (new walls count at
once)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.matching import (
    NO_VIEWS,
    NormalCache,
    PointsField,
    correlative_search,
    likelihood_field,
    occupied_window,
    point_to_line,
    pose_prior,
)
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.scan_runs import wall_returns
from fleetmap.gridmap.transform import Pose2, apply, moved_apart, wrap_angle


@dataclass(frozen=True)
class MatcherConfig:
    window_m: float = 0.15  # translation search half-width [m]
    window_rad: float = math.radians(4.0)  # rotation search half-width
    step_rad: float = math.radians(0.5)
    smoothing_cells: float = 1.0  # Gaussian sigma of the likelihood field [cells]
    beam_stride: int = 2  # use every n-th beam
    min_points: int = 30
    min_occupied_cells: int = 60  # below this the map is too empty to match against
    min_fit: float = 0.5  # share of the points that must lie on mapped walls to accept
    # A fit from the prediction is taken without a search only when it keeps this share of the
    # points on walls: one that pairs only the walls along one direction may have been held
    # off along the other (in sim runs the fit keeps 92 % or more in 99 % of scans).
    fit_first_share: float = 0.8
    # The refinement minimises sum over the points of (distance to the wall [m] / point_sigma_m)^2
    # + (translation_weight x offset from the prediction [m])^2 + (rotation_weight x [rad])^2.
    refine_iterations: int = 10
    max_gap_cells: float = 2.0  # a scan point further than this from every wall point: unpaired
    point_sigma_m: float = 0.03
    translation_weight: float = 20.0  # 1 / (0.05 m): a loose hold (odometry: ~1 cm per scan)
    rotation_weight: float = 0.0  # odometry headings are poor while turning: not held
    insert_distance_m: float = 0.1  # motion filter of the reference map
    insert_angle_rad: float = math.radians(2.0)
    refresh_scans: int = 10
    refresh_m: float = 1.0
    # Pair a scan point only with walls seen from its side (gridmap.matching's views): the two
    # faces of a 0.1 m wall are within max_gap_cells of each other.
    sided_walls: bool = True
    # When nothing fits within the window, one wider search: wheel odometry can be off by
    # more than the window in one scan (a slip, a rare draw while turning fast), and every
    # later scan is predicted from the estimate that missed it. Taken only if the fit keeps
    # recovery_min_fit of the points on walls; 0: no wider search.
    recovery_window_m: float = 0.3
    recovery_window_rad: float = math.radians(20.0)
    recovery_min_fit: float = 0.8


@dataclass(frozen=True)
class _Surface:
    """What scans are matched against, over a window of the reference map."""

    field: np.ndarray  # likelihood field of the occupied cells
    i0: int  # lattice cell of the window's cell (0, 0)
    j0: int
    centre: tuple[float, float]  # where it was built [m]
    built_at: int  # scans_seen then
    field_max: float  # its largest value (bounds correlative_search's scores)


class ScanMatcher:
    """Estimates scan poses in the robot's own frame from predicted ones, keeping the reference
    map it matches against."""

    def __init__(self, config: MatcherConfig = MatcherConfig(), resolution_m: float = 0.05):
        self.config = config
        self.resolution_m = resolution_m
        self.scans_seen = 0
        self.scans_recovered = 0  # matched only by the wider recovery search
        self._normals = NormalCache()  # point_to_line's room, kept from scan to scan
        self._start_reference()

    def _start_reference(self) -> None:
        self.reference = robot_grid(GridSpec(self.resolution_m))
        # Where in its cell each hit fell, and the unit vectors from it towards the sensor,
        # summed (gridmap.matching: a point pairs only with cells seen from its side).
        for name in ("sum_x", "sum_y", "view_x", "view_y"):
            self.reference.add_channel(name, np.float32, 0)
        self.reference.add_channel("hits", np.int32, 0)
        # Passes right up to each hit, where the maps stop a cell short (PASS_STOP_CELLS): the
        # cells a beam clips just before its hit stay cleared, so the walls the fit and the
        # field match against stay thin. With the maps' rule here, the online estimate on the
        # one-robot office's five paths ended up to 0.02 m further off.
        self._integrator = ScanIntegrator(pass_stop_cells=0.0)
        self._last_inserted: Pose2 | None = None
        self._surface: _Surface | None = None
        # A map taken over without its scans (seed) has its walls at cell centres, seen from
        # no known side, and often two cells thick: a fit from the prediction finds walls near
        # most points even off the true pose. Matching against it searches first, as long as
        # the matcher lives.
        self._search_first = False

    def rebuild(
        self,
        poses: list[Pose2],
        ranges: list[np.ndarray],
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> None:
        """Start the reference map over from the scans at corrected poses (a loop closed),
        through the same motion filter as match()."""
        self._start_reference()
        for pose, r in zip(poses, ranges, strict=True):
            if self._moved_enough(pose):
                self.insert(pose, r, angles_rad, max_range_m, no_return_m)

    def seed(self, grid: Grid) -> None:
        """Start the reference map over from a map without its scans (a robot resuming from
        the merger's copy of its map): its cells, each occupied one a wall hit at its
        centre, seen from an unknown side (it pairs with points from either)."""
        self._start_reference()
        self._search_first = True
        g = self.reference
        h, w = grid.shape
        if not (h and w):
            return
        g.ensure(grid.i0, grid.j0, grid.i0 + w - 1, grid.j0 + h - 1)
        r, c = grid.j0 - g.j0, grid.i0 - g.i0
        window = np.s_[r : r + h, c : c + w]
        g["value"][window] = grid["value"]
        g["known"][window] = grid["known"]
        walls = (grid["known"] > 0) & (grid["value"] > 0)
        g["hits"][window] = walls
        g["sum_x"][window] = np.where(walls, 0.5, 0.0)
        g["sum_y"][window] = np.where(walls, 0.5, 0.0)

    def match(
        self,
        predicted: Pose2,
        ranges_m: np.ndarray,
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> tuple[Pose2, bool]:
        """Estimate the scan's pose, then insert the scan into the reference map at it if the
        robot moved enough since the last insertion. Returns (pose, matched), pose being the
        prediction when the map or the scan is too sparse to match against."""
        pose, matched = self.estimate(predicted, ranges_m, angles_rad, max_range_m)
        if self._moved_enough(pose):
            self.insert(pose, ranges_m, angles_rad, max_range_m, no_return_m)
        return pose, matched

    def _moved_enough(self, pose: Pose2) -> bool:
        """The motion filter: moved insert_distance_m or turned insert_angle_rad since the
        last scan went into the reference map (or none went in yet)."""
        last = self._last_inserted
        return last is None or moved_apart(
            last, pose, self.config.insert_distance_m, self.config.insert_angle_rad
        )

    def insert(
        self,
        pose: Pose2,
        ranges_m: np.ndarray,
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> None:
        """Integrate a scan taken at pose into the reference map, keeping where its hits fell."""
        g = self.reference
        self._integrator.integrate(g, *pose, ranges_m, angles_rad, max_range_m, no_return_m)
        self._last_inserted = pose
        hit = wall_returns(ranges_m, max_range_m)
        a = pose[2] + angles_rad[hit]
        cos_a, sin_a = np.cos(a), np.sin(a)
        fx = (pose[0] + ranges_m[hit] * cos_a) / g.spec.resolution_m
        fy = (pose[1] + ranges_m[hit] * sin_a) / g.spec.resolution_m
        i, j = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        rows, cols = j - g.j0, i - g.i0
        inside = (rows >= 0) & (rows < g.shape[0]) & (cols >= 0) & (cols < g.shape[1])
        at = (rows[inside], cols[inside])
        np.add.at(g["sum_x"], at, (fx - i)[inside].astype(np.float32))
        np.add.at(g["sum_y"], at, (fy - j)[inside].astype(np.float32))
        np.add.at(g["view_x"], at, -cos_a[inside].astype(np.float32))
        np.add.at(g["view_y"], at, -sin_a[inside].astype(np.float32))
        np.add.at(g["hits"], at, 1)

    def estimate(
        self, predicted: Pose2, ranges_m: np.ndarray, angles_rad: np.ndarray, max_range_m: float
    ) -> tuple[Pose2, bool]:
        """(pose, matched): the scan's pose matched against the reference map, or the
        prediction when the map or the scan is too sparse to match against or no fit holds.
        The fit starts at the prediction; only when it fails, or keeps less than
        fit_first_share of the points on walls, is the window searched (correlative_search)
        and the fit started again from the best place found. Against a seeded map the search
        always comes first."""
        c = self.config
        self.scans_seen += 1
        idx = np.flatnonzero(wall_returns(ranges_m, max_range_m))[:: c.beam_stride]
        if idx.size < c.min_points:
            return predicted, False
        walls = self._wall_cells_at(predicted, max_range_m + c.window_m)
        if walls is None:
            return predicted, False
        cells, i0, j0 = walls
        res = self.resolution_m
        px = (ranges_m[idx] * np.cos(angles_rad[idx])) / res
        py = (ranges_m[idx] * np.sin(angles_rad[idx])) / res
        start = (predicted[0] / res - i0, predicted[1] / res - j0, predicted[2])
        window = (self._half_window_cells(c.window_m), c.window_rad)
        fitted = None
        if not self._search_first:
            fitted = self._fit(cells, px, py, start, start, c.fit_first_share, window)
        if fitted is None:
            fitted = self._searched_fit(
                cells, px, py, predicted, start, max_range_m, (i0, j0), window, c.min_fit
            )
        if fitted is None and c.recovery_window_rad > c.window_rad:
            wide = (self._half_window_cells(c.recovery_window_m), c.recovery_window_rad)
            fitted = self._searched_fit(
                cells, px, py, predicted, start, max_range_m, (i0, j0), wide, c.recovery_min_fit
            )
            self.scans_recovered += int(fitted is not None)
        if fitted is None:
            return predicted, False
        x, y, th = fitted
        return ((x + i0) * res, (y + j0) * res, wrap_angle(th)), True

    def _searched_fit(
        self,
        cells: tuple[np.ndarray, ...],
        px: np.ndarray,
        py: np.ndarray,
        predicted: Pose2,
        start: Pose2,
        max_range_m: float,
        origin: tuple[int, int],
        window: tuple[int, float],
        min_share: float,
    ) -> Pose2 | None:
        """The fit started from the best place of the search over window (half-width
        [cells], [rad]) around predicted; start: predicted in the walls' window's cell units,
        whose lattice cell (0, 0) is origin."""
        searched = self._search(predicted, px, py, max_range_m, *origin, window)
        if searched is None:
            return None
        return self._fit(cells, px, py, searched, start, min_share, window)

    def _fit(
        self,
        cells: tuple[np.ndarray, ...],
        px: np.ndarray,
        py: np.ndarray,
        start: Pose2,
        predicted: Pose2,
        min_share: float,
        window: tuple[int, float],
    ) -> Pose2 | None:
        """point_to_line from start (cell units of the walls' window) held towards predicted;
        None when it ends more than twice the search window (half-width [cells], [rad]) from
        the prediction or keeps less than min_share of the points on walls."""
        c = self.config
        res = self.resolution_m
        prior = pose_prior(*predicted, (c.translation_weight * res) ** 2, c.rotation_weight**2)
        x, y, th, paired = point_to_line(
            *cells,
            px,
            py,
            *start,
            c.refine_iterations,
            c.max_gap_cells,
            (res / c.point_sigma_m) ** 2,
            prior,
            self._normals.take(cells[0].shape),
        )
        half, half_rad = window
        if (
            abs(x - predicted[0]) > 2 * half
            or abs(y - predicted[1]) > 2 * half
            or abs(wrap_angle(th - predicted[2])) > 2 * half_rad
            or paired < min_share * px.size
        ):
            return None
        return x, y, th

    def _half_window_cells(self, window_m: float) -> int:
        return max(1, int(round(window_m / self.resolution_m)))

    def _search(
        self,
        predicted: Pose2,
        px: np.ndarray,
        py: np.ndarray,
        max_range_m: float,
        i0: int,
        j0: int,
        window: tuple[int, float],
    ) -> Pose2 | None:
        """The best pose of the scan's points on the likelihood field within window
        (half-width [cells], [rad]) around predicted, in cell units of the walls' window at
        lattice cell (i0, j0)."""
        c = self.config
        surface = self._surface_at(predicted, max_range_m)
        if surface is None:
            return None
        res = self.resolution_m
        half, half_rad = window
        n_th = max(0, int(round(half_rad / c.step_rad)))
        x, y, th, _ = correlative_search(
            surface.field,
            px,
            py,
            predicted[0] / res - surface.i0,
            predicted[1] / res - surface.j0,
            predicted[2],
            half,
            n_th,
            c.step_rad,
            surface.field_max,
        )
        return x + surface.i0 - i0, y + surface.j0 - j0, th

    def _surface_at(self, pose: Pose2, max_range_m: float) -> _Surface | None:
        """The cached surface if it is fresh and covers the scan at pose, else a new one
        (None while the map is too empty to match against)."""
        c = self.config
        s = self._surface
        if (
            s is not None
            and self.scans_seen - s.built_at < c.refresh_scans
            and math.hypot(pose[0] - s.centre[0], pose[1] - s.centre[1]) < c.refresh_m
        ):
            return s
        g = self.reference
        found = occupied_window(g, pose[0], pose[1], max_range_m + c.window_m + c.refresh_m)
        if found is None:
            return None
        occupied, i0, j0, _ = found
        if int(occupied.sum()) < c.min_occupied_cells:
            return None
        field = likelihood_field(occupied, c.smoothing_cells)
        self._surface = _Surface(
            field, i0, j0, (pose[0], pose[1]), self.scans_seen, float(field.max())
        )
        return self._surface

    def _wall_cells_at(
        self, pose: Pose2, reach_m: float
    ) -> tuple[tuple[np.ndarray, ...], int, int] | None:
        """What point_to_line fits to within reach_m of pose: the window's occupied cells, its
        sums of hit positions, counts and sums of views, with the lattice cell of its cell
        (0, 0); None while it holds fewer than min_occupied_cells walls to match against."""
        g = self.reference
        found = occupied_window(g, pose[0], pose[1], reach_m)
        if found is None:
            return None
        occupied, i0, j0, window = found
        if np.count_nonzero(occupied) < self.config.min_occupied_cells:
            return None
        cells = (occupied, *(g[name][window] for name in ("sum_x", "sum_y", "hits")))
        if self.config.sided_walls:
            return (*cells, g["view_x"][window], g["view_y"][window]), i0, j0
        return (*cells, NO_VIEWS, NO_VIEWS), i0, j0


def wall_hits(
    ranges_m: np.ndarray, angles_rad: np.ndarray, max_range_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Where the beams that hit something (short of max_range_m) hit, in the scan's frame
    (x, y [m])."""
    ok = wall_returns(ranges_m, max_range_m)
    return ranges_m[ok] * np.cos(angles_rad[ok]), ranges_m[ok] * np.sin(angles_rad[ok])


@dataclass(frozen=True)
class RecentScansConfig:
    recent_scans: int = 10  # the submap: this many latest scans at their estimated poses
    window_m: float = 0.4  # search half-width around the odometry prediction
    window_rad: float = math.radians(12.0)
    step_rad: float = math.radians(0.5)
    sigma_cells: float = 2.5  # likelihood field of the submap's hits
    min_score: float = 0.4  # mean field value at the scan's points to accept a match
    range_cap_m: float = 12.0  # longer returns are too sparse to match on
    beam_stride: int = 2
    min_points: int = 30
    # A scan taken this near the newest recent one is not kept (a robot at rest would fill
    # the submap with one view).
    keep_distance_m: float = 0.05
    keep_angle_rad: float = math.radians(2.0)

    def __post_init__(self) -> None:
        for name in ("window_m", "window_rad", "step_rad", "sigma_cells", "range_cap_m"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"recent-scans matcher {name} must be positive, got {getattr(self, name)!r}"
                )
        if min(self.recent_scans, self.beam_stride, self.min_points) < 1:
            raise ValueError("recent-scans matcher counts must be >= 1")


class RecentScansMatcher:
    """Scan-to-submap matching for sparse scans: each scan is matched against the hits of the
    last recent_scans scans by the best of every pose's score over a wide window (0.4 m, 12 deg)
    around the odometry prediction (found by branch and bound), then Gauss-Newton, as
    Cartographer's online correlative matcher for poor odometry. Most real logs hold only the
    scans their filter kept (0.2-1 m apart at the median, raw odometry off by up to 13 deg per
    step), past the reach of ScanMatcher's small window, whose fit then fails for most scans
    (AgentConfig.matcher "auto" picks this one for them). Whole logs, one robot, with loop
    closure: the online estimate on Intel is 0.24 m off the corrected poses (RMSE; the map
    matcher 2.33 m, raw odometry 1.33 m), on ACES 0.95 m (4.67 m, raw odometry 0.88 m)."""

    def __init__(self, config: RecentScansConfig = RecentScansConfig(), resolution_m: float = 0.05):
        self.config = config
        self.resolution_m = resolution_m
        self._recent: list[tuple[Pose2, np.ndarray, np.ndarray]] = []  # pose, hits x, y [m]
        self._field: PointsField | None = None  # of the recent scans, until they change

    def match(
        self,
        predicted: Pose2,
        ranges_m: np.ndarray,
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> tuple[Pose2, bool]:
        """(pose, matched): the scan matched against the recent scans, or the prediction when
        there are none yet, the scan is too sparse or the best match scores below min_score.
        The scan then joins the recent ones at that pose."""
        c = self.config
        px, py = wall_hits(ranges_m, angles_rad, min(max_range_m, c.range_cap_m))
        pose, matched = predicted, False
        field = self._submap_field()
        if field is not None and px.size >= c.min_points:
            found, score, _ = field.match(
                px[:: c.beam_stride],
                py[:: c.beam_stride],
                predicted,
                c.window_m,
                c.window_rad,
                c.step_rad,
            )
            if score >= c.min_score:
                pose, matched = found, True
        self._remember(pose, px, py)
        return pose, matched

    def rebuild(
        self,
        poses: list[Pose2],
        ranges: list[np.ndarray],
        angles_rad: np.ndarray,
        max_range_m: float,
        no_return_m: float | None = None,
    ) -> None:
        """Take the latest scans at corrected poses (a loop closed)."""
        c = self.config
        self._recent, self._field = [], None
        for pose, r in zip(poses[-c.recent_scans :], ranges[-c.recent_scans :], strict=True):
            self._remember(pose, *wall_hits(r, angles_rad, min(max_range_m, c.range_cap_m)))

    def _remember(self, pose: Pose2, px: np.ndarray, py: np.ndarray) -> None:
        """Keep the scan among the recent ones, unless it was taken within keep_distance_m
        and keep_angle_rad of the newest one."""
        c = self.config
        if self._recent and not moved_apart(
            self._recent[-1][0], pose, c.keep_distance_m, c.keep_angle_rad
        ):
            return
        self._recent.append((pose, px, py))
        del self._recent[: -c.recent_scans]
        self._field = None

    def _submap_field(self) -> PointsField | None:
        """The likelihood field of the recent scans' hits (robot frame), built once per change
        of them; None while they hold fewer than min_points hits."""
        if self._field is None:
            parts = [apply(pose, px, py) for pose, px, py in self._recent]
            xs = np.concatenate([np.zeros(0)] + [x for x, _ in parts])
            ys = np.concatenate([np.zeros(0)] + [y for _, y in parts])
            if xs.size >= self.config.min_points:
                self._field = PointsField(
                    xs, ys, self.resolution_m, self.config.sigma_cells, self.config.window_m
                )
        return self._field
