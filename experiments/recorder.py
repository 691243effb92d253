"""A rerun recording of a run (`fleetmap run --rerun save|spawn`): the merged map, coverage and
bytes every sim second as the monitor scores them, then each robot's true and estimated pose every
tick, its whole path and (with known starts) its goals, read from the run's outputs once it ends.
A replayed log (`fleetmap replay --rerun save|spawn`) is recorded the same way in the log's frame,
over its reference map instead of a truth, with no coverage (nothing to score against).

Everything lies on one timeline, `sim_time`, in one 2-D space, `world`, whose units are the truth
raster's pixels (sim.resolution_m, 5 cm by default) with +y up on the screen, so the map images
and the robots line up in the viewer:

    world              class colours (unknown, free, occupied)
    world/truth        the world's truth raster, or a replay's reference map (static)
    world/map          the merged map resampled onto the truth raster, every sim second
    world/robots/<id>  true position every tick; /path the whole path; /goal the current goal;
                       /estimate the robot's own pose estimate, placed by the merger's final
                       alignment of its map, every tick; /estimate_path all of them
    metrics/coverage, metrics/bytes_up, metrics/bytes_down, robots/states (text)

rerun-sdk is an optional dependency (`pip install 'fleetmap[rerun]'`); only this module imports
it, and only when a recording is asked for.
"""

from __future__ import annotations

import csv
import logging
import os
import sys
from pathlib import Path

import numpy as np

from fleetmap.experiments.monitor import MapMirror
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.mapio import load_npz
from fleetmap.gridmap.scoring import TruthRaster
from fleetmap.gridmap.transform import Pose2, apply, compose
from fleetmap.transport.messages import MapUpdate

log = logging.getLogger(__name__)
RERUN_MODES = ("off", "save", "spawn")
VIEWER_FLUSH_LIMIT_S = 30.0
RECORDING_FILE = "recording.rrd"
CLASS_COLOURS = (
    (UNKNOWN, "unknown", (150, 150, 150)),
    (FREE, "free", (255, 255, 255)),
    (OCCUPIED, "occupied", (20, 20, 20)),
)


def check_mode(mode: str) -> str:
    if mode not in RERUN_MODES:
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
        if mode == "save":
            self.rec.save(self.path)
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
        self.mirror = mirror

    def on_second(self, time_s: float, classes_on_truth: np.ndarray, row: dict) -> None:
        """The merged map at every truth cell (Monitor.last_classes) and the timeline row the
        monitor just scored, at sim time time_s."""
        rr, rec = self.rr, self.rec
        rec.set_time("sim_time", duration=time_s)
        rec.log("world/map", rr.SegmentationImage(np.flipud(classes_on_truth), draw_order=1.0))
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
        self.close()

    def close(self) -> None:
        if self.path is not None:
            self.rec.flush()
        else:  # a viewer may have been closed, or never opened a window: lose nothing else
            try:
                self.rec.flush(timeout_sec=VIEWER_FLUSH_LIMIT_S)
            except RuntimeError as e:
                log.warning("the rerun viewer did not take the whole recording: %s", e)
        self.rec.disconnect()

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
