"""`fleetmap score`: score any map file against a truth map, from files alone."""

from __future__ import annotations

import json
import math
from pathlib import Path

from fleetmap.gridmap.cells import FREE
from fleetmap.gridmap.mapio import read_ros_map
from fleetmap.gridmap.scoring import TruthRaster, reachable_area, score_map


def truth_from_yaml(path: Path) -> TruthRaster:
    """A truth raster from a map YAML whose origin lies on its lattice."""
    m = read_ros_map(path)
    res = m.resolution_m
    i0, j0 = round(m.origin[0] / res), round(m.origin[1] / res)
    if abs(i0 * res - m.origin[0]) > 1e-6 or abs(j0 * res - m.origin[1]) > 1e-6:
        raise ValueError(f"{path}: origin {m.origin[:2]} is not on its {res} m lattice")
    return TruthRaster(m.classes != FREE, res, i0, j0)


def score_files(
    map_yaml: Path,
    run_dir: Path | None,
    truth_yaml: Path | None,
    starts: list | None,
    frame: tuple | None,
    robot_radius_m: float,
) -> dict:
    """Coverage, occupied precision, wall recall and false free of map_yaml.

    With run_dir, truth, starts and frame come from the run's truth.yaml and metrics.json.
    """
    if run_dir is not None:
        if not (run_dir / "metrics.json").is_file():
            raise ValueError(f"--run {run_dir} is no finished run folder: no metrics.json")
        metrics = json.loads((run_dir / "metrics.json").read_text())
        truth_yaml = truth_yaml or run_dir / "truth.yaml"
        starts = starts or list(metrics["true_start_poses"].values())
        frame = frame or tuple(metrics["global_frame_in_world"])
    if truth_yaml is None or not starts or frame is None:
        raise ValueError("give --run OUT, or --truth, --starts and --frame")
    truth = truth_from_yaml(truth_yaml)
    m = read_ros_map(map_yaml)
    res = m.resolution_m
    i0, j0 = math.floor(m.origin[0] / res + 0.5), math.floor(m.origin[1] / res + 0.5)
    reachable = reachable_area(truth, [(s[0], s[1]) for s in starts], robot_radius_m)
    # The map's lattice origin may sit off the lattice: shift the frame by the remainder.
    dx, dy = m.origin[0] - i0 * res, m.origin[1] - j0 * res
    fx, fy, ft = frame
    c, s = math.cos(ft), math.sin(ft)
    T = (fx + c * dx - s * dy, fy + s * dx + c * dy, ft)
    return score_map(m.classes, res, i0, j0, T, truth, reachable)
