"""Fleet load: 4, 8 and 16 robots on a 60 x 40 m office (seed 0, robots from a depot, default
settings), each run to "explored" or 1800 s of sim time, one row per fleet size into
experiments/results/fleet_load/runs.csv (the sizes not run keep their rows): how the run
ended, the sim's and the merger's CPU per tick, the fleet's bytes and the real-time factor.
Runs resume from their folders.

    python -m fleetmap.experiments.studies.fleet_load [--robots 4 8 16] [--out out/fleet_load]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.studies.common import run_or_load, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "fleet_load"
WORLD = {"world": "office", "world_size_m": [60.0, 40.0], "max_sim_time_s": 1800.0}


def load_row(n_robots: int, m: dict) -> dict:
    ticks = max(m["ticks"], 1)
    cpu = m["compute_s"]["cpu"]
    agents = [cpu[r] for r in m["robots"] if cpu[r] is not None]
    fleet_bytes = sum(v or 0 for v in m["bytes_sent"].values()) + sum(m["bytes_received"].values())
    return {
        "robots": n_robots,
        "end_reason": m["end_reason"],
        "sim_time_s": m["sim_time_s"],
        "coverage": round(m["coverage"], 4),
        "wall_time_s": m["wall_time_s"],
        "realtime_factor": m["realtime_factor"],
        "sim_cpu_ms_per_tick": round(1e3 * cpu["sim"] / ticks, 2),
        "merger_cpu_ms_per_tick": round(1e3 * cpu["merger"] / ticks, 2),
        "agent_cpu_ms_per_tick_mean": round(1e3 * sum(agents) / len(agents) / ticks, 2),
        "fleet_bytes": fleet_bytes,
        "fleet_bytes_per_s": round(fleet_bytes / max(m["sim_time_s"], 1e-9)),
        "collisions": sum(m["collisions"].values()),
        "robots_lost": len(m["robots_lost"]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, nargs="+", default=[4, 8, 16])
    p.add_argument("--out", type=Path, default=Path("out/fleet_load"))
    args = p.parse_args(argv)
    rows = []
    for n in args.robots:
        m = run_or_load(
            args.out / f"robots{n}",
            RunConfig(),
            run={"robots": [f"r{k}" for k in range(n)], "seed": 0},
            sim=WORLD,
        )
        rows.append(load_row(n, m))
        print(json.dumps(rows[-1]))
    write_csv(RESULTS / "runs.csv", _with_other_sizes(RESULTS / "runs.csv", rows))
    return 0


def _with_other_sizes(path: Path, rows: list[dict]) -> list[dict]:
    """rows, and the rows of path for the fleet sizes not run now, by fleet size."""
    ran = {row["robots"] for row in rows}
    kept = []
    if path.is_file():
        with path.open(newline="") as f:
            kept = [r for r in csv.DictReader(f) if int(r["robots"]) not in ran]
    return sorted(kept + rows, key=lambda r: int(r["robots"]))


if __name__ == "__main__":
    raise SystemExit(main())
