"""The joint graph against the whole-map merge: the same runs with the robots sending submaps
(agent.send_submaps) and the merger either placing each robot's map by one alignment (the
default merge) or each submap by the joint graph (merger.joint_graph); one row per case and
mode into experiments/results/joint_graph/runs.csv: each merged robot's start error, the
merged map's quality, and what the joint graph matched and trusted. Runs resume from their
folders.

    python -m fleetmap.experiments.studies.joint_graph [--out out/joint_graph]

The cases need the shared data (FLEETMAP_DATA): freiburg-079 as 3 robots on raw odometry, the
one log whose segments all merge so (with corrected poses a replay's robots match no scans,
close no loops and send no submaps), and the wrong-merge-office regression world with its
starts and unknown starts.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.data import carmen_log, data_dir
from fleetmap.experiments.replay import replay
from fleetmap.experiments.studies.common import run_or_load, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "joint_graph"
MODES = {"merge": False, "joint graph": True}
REPLAYS = {  # case: (log, poses)
    "freiburg-079, 3 robots, odometry": ("freiburg-079", "odometry"),
}
REGRESSION_WORLD = "wrong-merge-office"


def run_case(out: Path, case: str, joint: bool) -> dict:
    tables = {"agent": {"send_submaps": True}, "merger": {"joint_graph": joint}}
    if case in REPLAYS:
        if not (out / "metrics.json").exists():
            log, poses = REPLAYS[case]
            config = RunConfig().replace(run={"out_dir": str(out)}, **tables)
            replay(config, carmen_log(log), 3, poses)
        return json.loads((out / "metrics.json").read_text())
    world = data_dir() / "regressions" / REGRESSION_WORLD
    starts = [
        [float(v) for v in pose.split(",")]
        for pose in (world / "starts.txt").read_text().strip().split(";")
    ]
    run = {"robots": ["r0", "r1", "r2"], "seed": 2, "starts": starts, "known_starts": False}
    sim = {"world": str(world / "world.yaml"), "max_sim_time_s": 1200.0}
    return run_or_load(out, RunConfig(), run=run, sim=sim, **tables)


def load_row(case: str, mode: str, out: Path, m: dict) -> dict:
    if "segments" in m:  # a replay
        errors = [(s["error_m"], s["error_deg"]) for k, s in m["segments"].items() if k != "r0"]
        quality = {
            "occupied_agreement": m["occupied_agreement"],
            "reference_covered": m["reference_covered"],
        }
        joint = json.loads((out / "nodes" / "merger.json").read_text())["joint_graph"]
    else:
        errors = [
            (
                a["error_m"],
                None if a["error_rad"] is None else round(math.degrees(a["error_rad"]), 4),
            )
            for r, a in m["alignment"].items()
            if r != "r0"
        ]
        q = m["map_quality"]
        quality = {
            "coverage": round(q["coverage"], 4),
            "occupied_precision": round(q["occ_precision"], 4),
            "wall_recall": round(q["wall_recall"], 4),
            "false_free": round(q["false_free"], 5),
            "merges_wrong": m["merges_wrong"],
        }
        joint = m["joint_graph"]
    merged = all(e is not None for e, _ in errors)
    joint = joint or {}
    return {
        "case": case,
        "mode": mode,
        "all_merged": merged,
        "max_start_error_m": max(e for e, _ in errors) if merged else None,
        "max_start_error_deg": max(d for _, d in errors) if merged else None,
        **quality,
        "matches_tried": joint.get("matches_tried"),
        "candidates": joint.get("candidates"),
        "trusted": joint.get("trusted_at_last"),
        "match_cpu_ms_median": joint.get("match_cpu_ms_median"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/joint_graph"))
    args = p.parse_args(argv)
    rows = []
    for n, case in enumerate([*REPLAYS, REGRESSION_WORLD]):
        for mode, joint in MODES.items():
            out = args.out / f"case{n}_{mode.replace(' ', '_')}"
            rows.append(load_row(case, mode, out, run_case(out, case, joint)))
            print(json.dumps(rows[-1]))
    write_csv(RESULTS / "runs.csv", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
