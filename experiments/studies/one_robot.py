"""One robot on the 40 x 30 m office: its trajectory and map against issue 33's pass marks,
one row per run of a sweep of experiments/scenarios/one_robot_office.toml, into
experiments/results/one_robot_office.

    fleetmap sweep experiments/scenarios/one_robot_office.toml --out SWEEP
    python -m fleetmap.experiments.studies.one_robot SWEEP [--name runs]

--name heldout for a sweep of one_robot_office_heldout.toml: the rows go to heldout.csv and
heldout_summary.json (runs: runs.csv and summary.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleetmap.experiments.studies.common import sweep_metrics, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "one_robot_office"
PASS = {"ate_m": 0.05, "occ_precision": 0.97, "wall_recall": 0.95, "frontier_cells": 0}


def run_row(seed: int, m: dict) -> dict:
    q, t = m["map_quality"], m["trajectory_errors"]["r0"]
    row = {
        "seed": seed,
        "end_reason": m["end_reason"],
        "sim_time_s": m["sim_time_s"],
        "coverage": round(q["coverage"], 4),
        "occ_precision": round(q["occ_precision"], 4),
        "wall_recall": round(q["wall_recall"], 4),
        "false_free": round(q["false_free"], 5),
        "ate_m": t["ate_rmse_m"],
        "rpe_1m_m": t["rpe_1m"]["translation_m"],
        "rpe_10m_m": t["rpe_10m"]["translation_m"],
        "frontier_cells_at_end": m["frontier_cells_at_end"],
    }
    row["passes"] = (
        row["ate_m"] <= PASS["ate_m"]
        and row["occ_precision"] >= PASS["occ_precision"]
        and row["wall_recall"] >= PASS["wall_recall"]
        and row["frontier_cells_at_end"] <= PASS["frontier_cells"]
    )
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sweep", type=Path, help="the sweep's --out folder")
    p.add_argument("--name", default="runs", help="results file stem")
    args = p.parse_args(argv)
    rows = [run_row(seed, m) for seed, m in sweep_metrics(args.sweep)]
    if not rows:
        print(f"no finished runs in {args.sweep}")
        return 1
    write_csv(RESULTS / f"{args.name}.csv", rows)
    summary = {
        "runs": len(rows),
        "passing_every_mark": sum(r["passes"] for r in rows),
        "max_ate_m": max(r["ate_m"] for r in rows),
        "min_occ_precision": min(r["occ_precision"] for r in rows),
        "min_wall_recall": min(r["wall_recall"] for r in rows),
        "max_frontier_cells_at_end": max(r["frontier_cells_at_end"] for r in rows),
    }
    summary_name = "summary.json" if args.name == "runs" else f"{args.name}_summary.json"
    (RESULTS / summary_name).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
