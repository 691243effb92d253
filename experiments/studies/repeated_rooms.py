"""Map merging in buildings of identical rooms: the table of a sweep of
experiments/scenarios/repeated_rooms.toml, one row per run (merges, alignment errors, map
quality) and a summary against issue 33's pass marks, into experiments/results/repeated_rooms.

    fleetmap sweep experiments/scenarios/repeated_rooms.toml --out SWEEP
    python -m fleetmap.experiments.studies.repeated_rooms SWEEP --name NAME
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fleetmap.experiments.studies.common import sweep_metrics, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "repeated_rooms"
# Issue 33's pass marks for every run of the study.
PASS = {
    "merged_m": 0.10,
    "merged_deg": 1.0,
    "coverage": 0.95,
    "occ_precision": 0.97,
    "wall_recall": 0.95,
    "false_free": 0.005,
}


def run_row(seed: int, m: dict) -> dict:
    """One run's merging outcome and map quality from its metrics.json."""
    others = [a for r, a in m["alignment"].items() if r != m["robots"][0]]
    merged = all(a["merged_at_s"] is not None for a in others)
    q = m["map_quality"]
    row = {
        "seed": seed,
        "end_reason": m["end_reason"],
        "sim_time_s": m["sim_time_s"],
        "all_merged": merged,
        "last_merge_s": max(a["merged_at_s"] for a in others) if merged else None,
        "max_error_m": max(a["error_m"] for a in others) if merged else None,
        "max_error_deg": round(math.degrees(max(a["error_rad"] for a in others)), 4)
        if merged
        else None,
        "merges_accepted": m["merges_accepted"],
        "merges_wrong": m["merges_wrong"],
        "merges_undone": m["merges_undone"],
        "merges_wrong_kept": m["merges_wrong_kept"],
        "coverage": round(q["coverage"], 4),
        "occ_precision": round(q["occ_precision"], 4),
        "wall_recall": round(q["wall_recall"], 4),
        "false_free": round(q["false_free"], 5),
        "max_idle_with_frontier_s": max(m["idle_with_frontier_s"].values()),
        "max_ate_m": max(v for v in m["trajectory_ate_rmse_m"].values() if v is not None),
    }
    row["passes"] = (
        merged
        and row["merges_wrong"] == 0
        and row["max_error_m"] <= PASS["merged_m"]
        and row["max_error_deg"] <= PASS["merged_deg"]
        and row["coverage"] >= PASS["coverage"]
        and row["occ_precision"] >= PASS["occ_precision"]
        and row["wall_recall"] >= PASS["wall_recall"]
        and row["false_free"] <= PASS["false_free"]
    )
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sweep", type=Path, help="the sweep's --out folder")
    p.add_argument("--name", required=True, help="results file stem, e.g. before or after")
    args = p.parse_args(argv)
    rows = [run_row(seed, m) for seed, m in sweep_metrics(args.sweep)]
    if not rows:
        print(f"no finished runs in {args.sweep}")
        return 1
    write_csv(RESULTS / f"{args.name}.csv", rows)
    summary = {
        "runs": len(rows),
        "passing_every_mark": sum(r["passes"] for r in rows),
        "runs_with_wrong_merges": sum(r["merges_wrong"] > 0 for r in rows),
        "wrong_merges": sum(r["merges_wrong"] for r in rows),
        "wrong_merges_kept": sum(r["merges_wrong_kept"] for r in rows),
        "all_merged_within_marks": sum(
            r["all_merged"]
            and r["max_error_m"] <= PASS["merged_m"]
            and r["max_error_deg"] <= PASS["merged_deg"]
            for r in rows
        ),
        "min_coverage": min(r["coverage"] for r in rows),
        "min_occ_precision": min(r["occ_precision"] for r in rows),
        "min_wall_recall": min(r["wall_recall"] for r in rows),
        "max_false_free": max(r["false_free"] for r in rows),
    }
    (RESULTS / f"{args.name}_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
