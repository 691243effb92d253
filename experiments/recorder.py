"""A rerun recording of a run (`fleetmap run --rerun save|spawn|serve|connect`): the merged map,
its frontiers, coverage and bytes every sim second as the monitor scores them, then, read from
the run's outputs once it ends, each robot's true and estimated pose every tick, its path, its
scans, its goals and the assignment, its own map, and the merges, undone merges and loop
closures. A replayed log (`fleetmap replay --rerun ...`) is recorded the same way in the log's
frame, over its reference map instead of a truth, with no coverage (nothing to score against).

Everything lies on one timeline, `sim_time`, in one 2-D space, `world`, whose units are the truth
raster's pixels (sim.resolution_m, 5 cm by default) with +y up on the screen, so the map images
and the robots line up in the viewer:

    world              class colours (unknown, free, occupied)
    world/truth        the world's truth raster, or a replay's reference map (static)
    world/map          the merged map resampled onto the truth raster, every sim second
    world/frontiers    its frontier cells (free beside open unknown), every sim second
    world/robots/<id>  true position every tick; /path the whole path; /goal the current goal;
                       /assignment an arrow from the robot to its goal, every sim second;
                       /scan the scan's returns as a line strip at the true pose, every scan;
                       /estimate the robot's own pose estimate, placed by the merger's final
                       alignment of its map, every tick; /estimate_path all of them;
                       /own_map its own map placed the same way, at the end;
                       /loop_closures where it closed each loop
    events             merges, undone merges and loop closures (text)
    metrics/coverage, metrics/bytes_up, metrics/bytes_down, robots/states (text)

Goals and the assignment need known starts (the merger logs goals in its clusters' frames);
scans need sim.record_scans, which a recording turns on. Modes: save (OUT/recording.rrd), spawn
(a local viewer), connect (a viewer elsewhere, `rerun+http://HOST:9876/proxy`) and serve (a gRPC
server and the web viewer on this machine, for a browser: RERUN_GRPC_PORT, RERUN_WEB_PORT).

rerun-sdk is an optional dependency (`pip install 'fleetmap[rerun]'`); only this module imports
it, and only when a recording is asked for.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

from fleetmap.experiments.monitor import MapMirror
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN, classify
from fleetmap.gridmap.frontiers import frontier_mask
from fleetmap.gridmap.mapio import load_cells, load_npz
from fleetmap.gridmap.scoring import TruthRaster, truth_cells_in_map
from fleetmap.gridmap.transform import Pose2, apply, compose
from fleetmap.sim.scan_log import SCANS_FILE
from fleetmap.transport.messages import MapUpdate

log = logging.getLogger(__name__)
RERUN_MODES = ("off", "save", "spawn", "connect", "serve")
RERUN_GRPC_PORT = 9876  # rerun's own defaults: a viewer connects to ...:9876/proxy
RERUN_WEB_PORT = 9090
FRONTIER_COLOUR = (30, 150, 255)
ASSIGNMENT_COLOUR = (255, 110, 0)
SCAN_COLOUR = (220, 40, 40)
LOOP_COLOUR = (0, 170, 80)
VIEWER_FLUSH_LIMIT_S = 30.0
RECORDING_FILE = "recording.rrd"
CLASS_COLOURS = (
    (UNKNOWN, "unknown", (150, 150, 150)),
    (FREE, "free", (255, 255, 255)),
    (OCCUPIED, "occupied", (20, 20, 20)),
)


def check_mode(mode: str) -> str:
    """A recording mode: off, save, spawn, serve, or connect (connect ADDRESS for a viewer
    elsewhere, "connect" alone for one on this machine)."""
    if mode.split(" ", 1)[0] not in RERUN_MODES or (" " in mode and not mode.startswith("connect")):
        raise ValueError(f"--rerun must be one of {', '.join(RERUN_MODES)}, got {mode!r}")
    return mode


def world_to_pixels(truth: TruthRaster, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """World points [m] as (N, 2) positions in the truth raster's image, row 0 at the top (the
    raster's row 0 is its lowest y, so rows are flipped)."""
    res = truth.resolution_m
    u = np.asarray(x_m, dtype=np.float64) / res - truth.i0
    v = truth.occupied.shape[0] - (np.asarray(y_m, dtype=np.float64) / res - truth.j0)
    return np.stack([u, v], axis=-1)


class Recorder:
    """One run's rerun recording, saved to OUT/recording.rrd or streamed to a spawned viewer."""

    def __init__(
        self,
        mode: str,
        out: Path,
        truth: TruthRaster,
        run_id: str,
        robot_radius_m: float,
        background: np.ndarray | None = None,
        mirror: MapMirror | None = None,
    ):
        """truth: the raster every image lies on. background: its classes, when it is not a
        truth (a replay's reference map, with unknown cells). mirror: for a replay, the map
        mirror that on_map_update feeds (a run's monitor calls on_second itself)."""
        check_mode(mode)
        if mode == "off":
            raise ValueError("a Recorder's mode is save or spawn ('off' records nothing)")
        try:
            import rerun as rr
        except ImportError as e:
            raise ValueError("--rerun needs rerun-sdk: pip install 'fleetmap[rerun]'") from e
        self.rr = rr
        self.truth = truth
        self.path = out / RECORDING_FILE if mode == "save" else None
        self.robot_radius_px = robot_radius_m / truth.resolution_m
        self.rec = rr.RecordingStream("fleetmap", recording_id=run_id)
        self.served: str | None = None  # serve: the gRPC address viewers connect to
        kind, _, address = mode.partition(" ")
        if kind == "save":
            self.rec.save(self.path)
        elif kind == "connect":
            self.rec.connect_grpc(address or None)
        elif kind == "serve":
            self._serve()
        else:
            self._spawn_viewer()
        self.rec.log("world", rr.AnnotationContext(CLASS_COLOURS), static=True)
        classes = (
            np.where(truth.occupied, OCCUPIED, FREE).astype(np.uint8)
            if background is None
            else background
        )
        self.rec.log(
            "world/truth", rr.SegmentationImage(np.flipud(classes), draw_order=0.0), static=True
        )
        self._states = ""
        self._last_second = 0.0  # sim time of the last map
        self.mirror = mirror

    def on_second(self, time_s: float, classes_on_truth: np.ndarray, row: dict) -> None:
        """The merged map at every truth cell (Monitor.last_classes) and the timeline row the
        monitor just scored, at sim time time_s."""
        rr, rec = self.rr, self.rec
        self._last_second = time_s
        rec.set_time("sim_time", duration=time_s)
        rec.log("world/map", rr.SegmentationImage(np.flipud(classes_on_truth), draw_order=1.0))
        rec.log(
            "world/frontiers",
            rr.Points2D(
                _cell_pixels(frontier_mask(classes_on_truth)),
                radii=0.5,
                colors=FRONTIER_COLOUR,
                draw_order=1.5,
            ),
        )
        if "coverage" in row:
            rec.log("metrics/coverage", rr.Scalars(row["coverage"]))
        rec.log("metrics/bytes_up", rr.Scalars(row["bytes_up"]))
        rec.log("metrics/bytes_down", rr.Scalars(row["bytes_down"]))
        if row["states"] != self._states:
            self._states = row["states"]
            rec.log("robots/states", rr.TextLog(row["states"]))

    def on_map_update(self, update: MapUpdate, tick_s: float) -> None:
        """A replay's map update: into the mirror, then the map and the fleet's bytes."""
        if self.mirror is None:
            raise ValueError("on_map_update needs the Recorder made with a mirror")
        self.mirror.apply(update)
        self.on_second(update.tick * tick_s, self.mirror.on_raster(), self.mirror.fleet())

    def finish(self, out: Path, T_world_global: Pose2, tick_s: float, known_starts: bool) -> None:
        """The robots' true poses (every tick), paths and goals from the run's outputs; then
        the recording is flushed and closed. Goals only with known starts: the merger logs
        each in its robot's cluster frame, which is the global frame only then."""
        with np.load(out / "nodes" / "trajectories.npz") as z:
            for robot in z.files:
                self._log_trajectory(robot, z[robot], tick_s)
        for robot, T_global_robot in load_npz(out / "map.npz")["alignments"].items():
            estimate = out / "nodes" / f"{robot}_trajectory.npy"
            if np.isfinite(T_global_robot).all() and estimate.exists():
                self._log_estimate(
                    robot, np.load(estimate), compose(T_world_global, T_global_robot), tick_s
                )
        if known_starts:
            self._log_goals(out / "nodes" / "goals.csv", T_world_global)
            self._log_assignment(out, T_world_global, tick_s)
        self._log_scans(out / "nodes" / SCANS_FILE)
        self._log_own_maps(out, T_world_global)
        self._log_events(out, tick_s)
        self.close()

    def close(self) -> None:
        if self.served is not None:  # stays up for its viewers while this process runs
            self.rec.flush()
            return
        if self.path is not None:
            self.rec.flush()
        else:  # a viewer may have been closed, or never opened a window: lose nothing else
            try:
                self.rec.flush(timeout_sec=VIEWER_FLUSH_LIMIT_S)
            except RuntimeError as e:
                log.warning("the rerun viewer did not take the whole recording: %s", e)
        self.rec.disconnect()

    def _serve(self) -> None:
        """A gRPC server of the recording and the web viewer connected to it, on this
        machine's ports (a browser on another machine opens http://HOST:RERUN_WEB_PORT)."""
        grpc_port = int(os.environ.get("RERUN_GRPC_PORT", RERUN_GRPC_PORT))
        web_port = int(os.environ.get("RERUN_WEB_PORT", RERUN_WEB_PORT))
        self.served = self.rec.serve_grpc(grpc_port=grpc_port)
        self.rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.served)
        log.warning(
            "rerun: web viewer on http://0.0.0.0:%d (recording at %s)", web_port, self.served
        )

    def _spawn_viewer(self) -> None:
        """Start a rerun viewer; the one rerun-sdk installed beside this Python is found even
        when its folder is not on PATH (a venv used without activating it)."""
        here = str(Path(sys.executable).parent)
        if (Path(here) / "rerun").exists() and here not in os.environ["PATH"].split(os.pathsep):
            os.environ["PATH"] = here + os.pathsep + os.environ["PATH"]
        try:
            self.rec.spawn()
        except RuntimeError as e:
            raise RuntimeError(
                f"cannot start the rerun viewer ({e}); --rerun save writes "
                f"OUT/{RECORDING_FILE} for `rerun` to open later"
            ) from e

    def _log_trajectory(self, robot: str, poses: np.ndarray, tick_s: float) -> None:
        rr, rec = self.rr, self.rec
        xy = world_to_pixels(self.truth, poses[:, 0], poses[:, 1])
        heading = np.stack([np.cos(poses[:, 2]), -np.sin(poses[:, 2])], axis=-1)  # rows flipped
        entity = f"world/robots/{robot}"
        rec.log(f"{entity}/path", rr.LineStrips2D([xy], draw_order=2.0), static=True)
        for k in range(len(poses)):
            rec.set_time("sim_time", duration=k * tick_s)
            rec.log(
                entity,
                rr.Points2D(
                    xy[k : k + 1], radii=self.robot_radius_px, labels=[robot], draw_order=3.0
                ),
                rr.Arrows2D(
                    origins=xy[k : k + 1], vectors=heading[k : k + 1] * 2 * self.robot_radius_px
                ),
            )

    def _log_estimate(
        self, robot: str, estimate: np.ndarray, T_world_robot: Pose2, tick_s: float
    ) -> None:
        """The robot's own pose estimates (tick, x, y, yaw in its start frame), placed in the
        world by the merger's final alignment of its map: drift and misalignment both show."""
        if estimate.size == 0:
            return
        rr, rec = self.rr, self.rec
        wx, wy = apply(T_world_robot, estimate[:, 1], estimate[:, 2])
        xy = world_to_pixels(self.truth, wx, wy)
        entity = f"world/robots/{robot}/estimate"
        rec.log(f"{entity}_path", rr.LineStrips2D([xy], draw_order=2.0), static=True)
        for k, tick in enumerate(estimate[:, 0].astype(int)):
            rec.set_time("sim_time", duration=tick * tick_s)
            rec.log(
                entity, rr.Points2D(xy[k : k + 1], radii=0.5 * self.robot_radius_px, draw_order=3.0)
            )

    def _log_goals(self, goals_csv: Path, T_world_global: Pose2) -> None:
        """Each goal from when it was sent until it was reached, given up or replaced."""
        rr, rec = self.rr, self.rec
        with open(goals_csv, newline="") as f:
            for event in csv.DictReader(f):
                rec.set_time("sim_time", duration=float(event["t_s"]))
                entity = f"world/robots/{event['robot']}/goal"
                if event["event"] != "sent":
                    rec.log(entity, rr.Clear(recursive=False))
                    continue
                xy = world_to_pixels(
                    self.truth, *apply(T_world_global, float(event["x_m"]), float(event["y_m"]))
                )
                rec.log(
                    entity, rr.Points2D(xy[None], radii=0.5 * self.robot_radius_px, draw_order=3.0)
                )

    def _log_assignment(self, out: Path, T_world_global: Pose2, tick_s: float) -> None:
        """An arrow from each robot's true position to its goal, every sim second while it
        has one."""
        rr, rec = self.rr, self.rec
        with np.load(out / "nodes" / "trajectories.npz") as z:
            poses = {r: z[r] for r in z.files}
        goals: dict[str, tuple[float, float, int]] = {}  # robot: goal x, y [m] and tick sent
        with open(out / "nodes" / "goals.csv", newline="") as f:
            events = list(csv.DictReader(f))
        every = max(1, round(1.0 / tick_s))

        def arrows_until(robot: str, end_tick: int) -> None:
            x, y, start = goals.pop(robot)
            path = poses.get(robot)
            if path is None:
                return
            goal = world_to_pixels(self.truth, *apply(T_world_global, x, y))
            for k in range(start, min(end_tick, len(path)), every):
                at = world_to_pixels(self.truth, path[k, 0], path[k, 1])
                rec.set_time("sim_time", duration=k * tick_s)
                rec.log(
                    f"world/robots/{robot}/assignment",
                    rr.Arrows2D(
                        origins=at[None], vectors=(goal - at)[None], colors=ASSIGNMENT_COLOUR
                    ),
                )
            rec.set_time("sim_time", duration=end_tick * tick_s)
            rec.log(f"world/robots/{robot}/assignment", rr.Clear(recursive=False))

        for event in events:
            robot, tick = event["robot"], round(float(event["t_s"]) / tick_s)
            if robot in goals:
                arrows_until(robot, tick)
            if event["event"] == "sent":
                goals[robot] = (float(event["x_m"]), float(event["y_m"]), tick)
        for robot in list(goals):
            arrows_until(robot, len(poses.get(robot, ())))

    def _log_scans(self, scans: Path) -> None:
        """Each scan's returns as a line strip at the robot's true pose (sim.record_scans)."""
        if not scans.is_file():
            return
        rr, rec = self.rr, self.rec
        with np.load(scans) as z:
            data = {k: z[k] for k in z.files}
        tick_s, rmax = float(data["tick_s"]), float(data["max_range_m"])
        robots = sorted({k.split("/")[0] for k in data if "/" in k})
        for robot in robots:
            if f"{robot}/truth" not in data:
                continue
            ranges, truth = data[f"{robot}/ranges"], data[f"{robot}/truth"]
            if not len(ranges):
                continue
            angles = data["angle_min_rad"] + data["angle_increment_rad"] * np.arange(
                ranges.shape[1]
            )
            for n, tick in enumerate(data[f"{robot}/tick"]):
                x, y, yaw = truth[n]
                hit = ranges[n] < rmax
                r, a = ranges[n][hit], angles[hit] + yaw
                xy = world_to_pixels(self.truth, x + r * np.cos(a), y + r * np.sin(a))
                rec.set_time("sim_time", duration=int(tick) * tick_s)
                rec.log(
                    f"world/robots/{robot}/scan",
                    rr.LineStrips2D([xy], colors=SCAN_COLOUR, radii=0.3, draw_order=2.5),
                )

    def _log_own_maps(self, out: Path, T_world_global: Pose2) -> None:
        """Each merged robot's own map (the merger's layer of it) on the truth raster, placed
        by its final alignment, at the run's last second."""
        rr, rec = self.rr, self.rec
        layers = out / "nodes" / "layers.npz"
        m = load_npz(out / "map.npz")
        res = float(m["resolution_m"])
        for robot, T_global_robot in m["alignments"].items():
            if not np.isfinite(T_global_robot).all() or not layers.is_file():
                continue
            cells = load_cells(layers, robot)
            classes = classify(cells["value"], cells["known"])
            gi, gj = truth_cells_in_map(
                self.truth, compose(T_world_global, tuple(T_global_robot)), res
            )
            col, row = gi - cells["origin"][0], gj - cells["origin"][1]
            h, w = classes.shape
            inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
            image = np.full(gi.shape, UNKNOWN, np.uint8)
            image[inside] = classes[row[inside], col[inside]]
            rec.set_time("sim_time", duration=self._last_second)
            rec.log(
                f"world/robots/{robot}/own_map",
                rr.SegmentationImage(np.flipud(image), opacity=0.5, draw_order=0.5),
            )

    def _log_events(self, out: Path, tick_s: float) -> None:
        """Merges and undone merges (nodes/merger.json) and each robot's loop closures
        (nodes/<robot>.json), as text on one timeline, loop closures also where they were."""
        rr, rec = self.rr, self.rec
        merger = json.loads((out / "nodes" / "merger.json").read_text())
        for merge in merger.get("merges", []):
            rec.set_time("sim_time", duration=float(merge["time_s"]))
            rec.log(
                "events",
                rr.TextLog(
                    f"merge: {merge['source']} into {merge['target']} (score {merge['score']:.2f})",
                    level="INFO",
                ),
            )
            if merge.get("undone_at_s") is not None:
                rec.set_time("sim_time", duration=float(merge["undone_at_s"]))
                rec.log(
                    "events",
                    rr.TextLog(
                        f"merge undone: {merge['source']} from {merge['target']}", level="WARN"
                    ),
                )
        with np.load(out / "nodes" / "trajectories.npz") as z:
            poses = {r: z[r] for r in z.files}
        for robot, path in poses.items():
            facts = out / "nodes" / f"{robot}.json"
            if not facts.is_file():
                continue
            for tick in json.loads(facts.read_text()).get("loop_closure_ticks", []):
                rec.set_time("sim_time", duration=tick * tick_s)
                rec.log("events", rr.TextLog(f"loop closure: {robot}", level="INFO"))
                at = path[min(tick, len(path) - 1)]
                rec.log(
                    f"world/robots/{robot}/loop_closures",
                    rr.Points2D(
                        world_to_pixels(self.truth, at[0], at[1])[None],
                        radii=self.robot_radius_px,
                        colors=LOOP_COLOUR,
                        draw_order=3.5,
                    ),
                )


def _cell_pixels(mask: np.ndarray) -> np.ndarray:
    """Image positions (row 0 at the top) of the centres of a raster's cells where mask holds
    (the raster's row 0 is its lowest y)."""
    rows, cols = np.nonzero(mask)
    return np.stack([cols + 0.5, mask.shape[0] - (rows + 0.5)], axis=-1)
