"""Submaps on the wire against the map: what a robot's uplink carries with agent.send_submaps
off (its map's changed cells, the default) and on (its submaps' cells, and their poses when
a loop closure moves them), on the same runs, one row per case and mode into
experiments/results/submaps_on_wire/runs.csv: bytes, loop closures that moved the map, what
each cost on the wire (the cells it changed in the map, as a delta of the map carries them,
against the poses sent in their stead), and whether the merger's layers ended equal to what
the robots sent. Runs resume from their folders.

    python -m fleetmap.experiments.studies.submaps_on_wire [--out out/submaps_on_wire]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.data import carmen_log
from fleetmap.experiments.replay import replay
from fleetmap.experiments.studies.common import run_or_load, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "submaps_on_wire"
MODES = {"map": False, "submaps": True}
# Sim runs: (run table, sim table). Replays: a CARMEN log by name as one robot, odometry poses.
SIM_CASES = {
    "office 30x20, 3 robots": ({"robots": ["r0", "r1", "r2"], "seed": 0}, {}),
    "office 40x30, 1 robot": (
        {"robots": ["r0"], "seed": 0},
        {"world_size_m": [40.0, 30.0], "max_sim_time_s": 1500.0},
    ),
}
REPLAYS = {"intel log, 1 robot": "intel"}


def run_case(out: Path, case: str, send_submaps: bool) -> dict:
    agent = {"send_submaps": send_submaps}
    if case in SIM_CASES:
        run, sim = SIM_CASES[case]
        return run_or_load(out, RunConfig(), run=run, sim=sim, agent=agent)
    if not (out / "metrics.json").exists():
        config = RunConfig().replace(run={"out_dir": str(out)}, agent=agent)
        replay(config, carmen_log(REPLAYS[case]), 1, "odometry")
    return json.loads((out / "metrics.json").read_text())


def load_row(case: str, mode: str, out: Path, m: dict) -> dict:
    facts = [json.loads((out / "nodes" / f"{r}.json").read_text()) for r in m["robots"]]
    rebuild_bytes = [b for f in facts for b in f["rebuild_bytes"]]
    pose_bytes = [b for f in facts for b in f["submap_pose_bytes"]]
    up = sum(f["bytes_sent"] for f in facts)
    exact = m.get("layers_exact")
    return {
        "case": case,
        "mode": mode,
        "sim_time_s": m["sim_time_s"],
        "uplink_bytes": up,
        "uplink_bytes_per_s": round(up / max(m["sim_time_s"], 1e-9)),
        "map_moves": len(rebuild_bytes),
        "map_cells_per_move_median": _median([c for f in facts for c in f["rebuild_cells"]]),
        "map_bytes_per_move_median": _median(rebuild_bytes),
        "pose_sends": len(pose_bytes),
        "pose_bytes_per_send_median": _median(pose_bytes),
        "layers_exact": None if exact is None else all(v["equal"] for v in exact.values()),
    }


def _median(values: list[int]) -> float | None:
    return round(statistics.median(values), 1) if values else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/submaps_on_wire"))
    args = p.parse_args(argv)
    rows = []
    for n, case in enumerate([*SIM_CASES, *REPLAYS]):
        for mode, send_submaps in MODES.items():
            out = args.out / f"case{n}_{mode}"
            rows.append(load_row(case, mode, out, run_case(out, case, send_submaps)))
            print(json.dumps(rows[-1]))
    write_csv(RESULTS / "runs.csv", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
