"""`fleetmap export`: a run's merged map, or one robot's own map, as a map_server map in the
frame asked for (the map's own, or the world's) and in trinary or probability ("scale") form."""

from __future__ import annotations

import json
from pathlib import Path

from fleetmap.experiments.config import load_config
from fleetmap.experiments.outputs import crop_to_known
from fleetmap.gridmap.cells import cell_model, classify
from fleetmap.gridmap.export import to_world, write_scale_map
from fleetmap.gridmap.mapio import load_cells, load_npz, write_ros_map

FRAMES = ("own", "world")
MODES = ("trinary", "scale")


def export_map(
    run_dir: str | Path,
    out_yaml: str | Path,
    robot: str | None = None,
    frame: str = "own",
    mode: str = "trinary",
) -> dict:
    """Write run_dir's merged map (or robot's) to out_yaml and its image (trinary: PGM;
    scale: grey + alpha PNG); returns what it wrote.

    frame "own": the map's frame (the merged map's global frame, a robot's start frame);
    "world": resampled into the world frame (nearest cell), so it overlays the truth and the
    floor plan even when the robots' starts were unknown. mode "trinary" (docs/concepts.md:
    Cells) or "scale" (occupancy probabilities that reload as the same classes).
    """
    run_dir, out_yaml = Path(run_dir), Path(out_yaml)
    if frame not in FRAMES:
        raise ValueError(f"export frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    if mode not in MODES:
        raise ValueError(f"export mode must be one of {', '.join(MODES)}, got {mode!r}")
    if out_yaml.suffix != ".yaml":
        raise ValueError(f"export writes a map YAML (and its image): {out_yaml} is no .yaml")
    metrics_path = run_dir / "metrics.json"
    if not metrics_path.is_file():
        raise ValueError(f"{run_dir} is no finished run folder: no metrics.json")
    metrics = json.loads(metrics_path.read_text())
    values, known, res, i0, j0, T_world_map = _source(run_dir, metrics, robot)
    if frame == "world":
        values, known, i0, j0 = to_world(values, known, res, i0, j0, T_world_map)
    classes = classify(values, known)  # the values are log-odds display units
    classes, ci0, cj0 = crop_to_known(classes, known, i0, j0)
    r0, c0 = cj0 - j0, ci0 - i0
    h, w = classes.shape
    origin = (ci0 * res, cj0 * res)
    out_yaml.parent.mkdir(parents=True, exist_ok=True)
    if mode == "trinary":
        write_ros_map(out_yaml, classes, res, origin)
    else:
        write_scale_map(
            out_yaml,
            values[r0 : r0 + h, c0 : c0 + w],
            known[r0 : r0 + h, c0 : c0 + w],
            classes,
            res,
            origin,
        )
    return {
        "map": str(out_yaml),
        "source": robot or "merged",
        "frame": frame,
        "mode": mode,
        "resolution_m": res,
        "origin_m": list(origin),
        "shape": [h, w],
        "frame_in_world": list(T_world_map) if frame == "own" else [0.0, 0.0, 0.0],
    }


def _source(run_dir: Path, metrics: dict, robot: str | None) -> tuple:
    """(values in log-odds display units, known, resolution, i0, j0, T_world_map) of the merged
    map, or of robot's own map."""
    if robot is None:
        m = load_npz(run_dir / "map.npz")
        return (
            m["logodds"],
            m["known"],
            float(m["resolution_m"]),
            int(m["i0"]),
            int(m["j0"]),
            tuple(metrics["global_frame_in_world"]),
        )
    if robot not in metrics["robots"]:
        raise ValueError(f"robot {robot!r} is not one of the run's robots {metrics['robots']}")
    g = load_cells(run_dir / "robots" / f"{robot}_cells.npz", robot)
    model = cell_model(metrics["cell_model"])
    values = model.display(g["value"], g["known"], g.get("misses"))
    res = load_config(run_dir / "config.toml").agent.resolution_m
    return (values, g["known"], res, *g["origin"], tuple(metrics["true_start_poses"][robot]))
