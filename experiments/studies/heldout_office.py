"""Held-out office: a 30 x 20 m crop of the real Willow Garage map (ROS YAML + PGM), explored
by 3 robots started near each other; the run's figures go to experiments/results/heldout_office.

    python -m fleetmap.experiments.studies.heldout_office [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.data import data_dir
from fleetmap.experiments.scoring_cli import score_files
from fleetmap.experiments.studies.common import run_or_load
from fleetmap.sim.worlds import depot_starts, load_world

RESULTS = Path(__file__).resolve().parent.parent / "results" / "heldout_office"
CROP_PX = (0, 0, 400, 600)  # rows, cols of the 0.05 m PGM: top-left 20 x 30 m (offices)


def write_crop(
    folder: Path, crop_px: tuple[int, int, int, int] = CROP_PX, name: str = "willow_office"
) -> Path:
    """Write a crop (row, col, height, width of the 0.05 m PGM) as a map_server YAML + PGM
    into folder; returns the YAML path."""
    src = data_dir() / "floorplans" / "ros_maps" / "willow_garage" / "willow-full-0.05.yaml"
    meta = yaml.safe_load(src.read_text())
    img = np.array(Image.open(src.parent / meta["image"]))
    r0, c0, h, w = crop_px
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img[r0 : r0 + h, c0 : c0 + w]).save(folder / f"{name}.pgm")
    meta.update({"image": f"{name}.pgm", "origin": [0.0, 0.0, 0.0]})
    (folder / f"{name}.yaml").write_text(yaml.safe_dump(meta))
    return folder / f"{name}.yaml"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("runs/heldout_office"))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    world_yaml = write_crop(args.work / "world")
    world = load_world(str(world_yaml))
    starts = depot_starts(world.truth, 3, args.seed, 0.2)
    out = args.work / f"seed{args.seed}"
    config = RunConfig()
    metrics = run_or_load(
        out,
        config,
        run={"seed": args.seed, "robots": ["r0", "r1", "r2"], "starts": [list(s) for s in starts]},
        # Exact odometry, as the committed results were made.
        sim={"world": str(world_yaml), "max_sim_time_s": 1200.0, "perfect_odometry": True},
        agent={"scan_matching": False},
    )
    rescored = score_files(out / "map.yaml", out, None, None, None, 0.2)
    RESULTS.mkdir(parents=True, exist_ok=True)
    summary = {
        "world": "willow-full-0.05 crop rows 0-400, cols 0-600 (30 x 20 m)",
        "seed": args.seed,
        "starts": starts,
        "end_reason": metrics["end_reason"],
        "sim_time_s": metrics["sim_time_s"],
        "map_quality": metrics["map_quality"],
        "fleetmap_score_on_exported_files": rescored,
        "time_to_coverage_s": metrics["time_to_coverage_s"],
        "bytes_sent": metrics["bytes_sent"],
        "realtime_factor": metrics["realtime_factor"],
    }
    (RESULTS / f"seed{args.seed}.json").write_text(json.dumps(summary, indent=2))
    shutil.copy(out / "map.png", RESULTS / f"seed{args.seed}_map.png")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
