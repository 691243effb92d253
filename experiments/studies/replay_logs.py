"""Replay every shared laser log as 3 robots, with corrected and with odometry poses; one row
per log and mode into experiments/results/replay/runs.csv (runs resume from --work).

    python -m fleetmap.experiments.studies.replay_logs [--timeout 600] [--work runs/replay]
        [--logs intel aces] [--modes corrected] [--config C.toml --table runs_C.csv]

With --logs or --modes only those rows are run again; the table keeps the other rows. With
--config every replay takes that run configuration (for instance
experiments/results/replay/recent_loops.toml: the recent-scans matcher and loop closure), its
replays resume from WORK/<config name>/, and --table names the table its rows go to.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
from pathlib import Path

from fleetmap.experiments.data import data_dir
from fleetmap.experiments.orchestrator import fleetmap_command, fleetmap_env
from fleetmap.experiments.studies.common import write_csv
from fleetmap.sim.config import LOG_POSES

RESULTS = Path(__file__).resolve().parent.parent / "results" / "replay"
FIRST = ("intel", "aces", "freiburg-079")  # the logs the acceptance names, then the rest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timeout", type=float, default=600.0, help="wall time per replay [s]")
    p.add_argument("--work", type=Path, default=Path("runs/replay"))
    p.add_argument("--robots", type=int, default=3)
    p.add_argument("--logs", nargs="+", help="only these logs (folder names)")
    p.add_argument(
        "--modes",
        nargs="+",
        choices=LOG_POSES,
        default=["corrected", "odometry"],
        help="the replays' --poses (drifting: odometry that drifts along the corrected poses)",
    )
    p.add_argument("--config", type=Path, help="run configuration TOML for every replay")
    p.add_argument(
        "--table", default="runs.csv", help="rows go to experiments/results/replay/TABLE"
    )
    args = p.parse_args(argv)
    logs = sorted((data_dir() / "laser").glob("*/*-corrected.log.gz"))
    logs.sort(
        key=lambda q: (
            q.parent.name not in FIRST,
            FIRST.index(q.parent.name) if q.parent.name in FIRST else 0,
            q.parent.name,
        )
    )
    if args.logs:
        unknown = set(args.logs) - {q.parent.name for q in logs}
        if unknown:
            raise SystemExit(f"no such logs: {', '.join(sorted(unknown))}")
        logs = [q for q in logs if q.parent.name in args.logs]
    table = RESULTS / args.table
    rows = {(r["log"], r["poses"]): r for r in _read(table)}
    # A configuration's replays resume from folders of their own, not from the default's.
    work = args.work / args.config.stem if args.config else args.work
    for log in logs:
        for poses in args.modes:
            out = work / f"{log.parent.name}_{poses}"
            rows[(log.parent.name, poses)] = _row(log, poses, out, args)
            print(json.dumps(rows[(log.parent.name, poses)]), flush=True)
            write_csv(table, list(rows.values()))
    return 0


def _read(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _row(log: Path, poses: str, out: Path, args) -> dict:
    row = {"log": log.parent.name, "poses": poses}
    metrics = out / "metrics.json"
    if not metrics.exists():
        cmd = fleetmap_command(
            "replay",
            str(log),
            "--robots",
            str(args.robots),
            "--poses",
            poses,
            "--out",
            str(out),
            "--quiet",
            *(["--config", str(args.config)] if args.config else []),
        )
        try:
            done = subprocess.run(
                cmd, capture_output=True, text=True, timeout=args.timeout, env=fleetmap_env()
            )
        except subprocess.TimeoutExpired:
            return {**row, "status": f"timeout after {args.timeout:.0f} s"}
        if done.returncode != 0:
            return {**row, "status": "failed: " + done.stderr.strip().splitlines()[-1][:200]}
    m = json.loads(metrics.read_text())
    segs = [s for r, s in m["segments"].items() if r != "r0"]
    merged = all(s["merged_at_s"] is not None for s in segs)
    return {
        **row,
        "status": "ok",
        "scans": m["scans"],
        "all_merged": merged,
        # One robot: no segment to merge, nothing to be off.
        "max_error_m": max((s["error_m"] for s in segs), default=None) if merged else None,
        "max_error_deg": max((s["error_deg"] for s in segs), default=None) if merged else None,
        "occupied_agreement": round(m["occupied_agreement"], 4),
        "free_agreement": round(m["free_agreement"], 4),
        "reference_covered": round(m["reference_covered"], 4),
        "merges_rejected": m["merges_rejected"],
        "wall_time_s": m["wall_time_s"],
        **_trajectory_columns(m["segments"].values()),
        **_overlap_columns(m["segments"]),
    }


# A segment whose map shares at least this much of its known cells with another's must merge
# with it.
MUST_MERGE_OVERLAP = 0.3


def _overlap_columns(segments: dict[str, dict]) -> dict:
    """The smallest overlap of a segment after the first with another's map; how many
    segments overlap another by MUST_MERGE_OVERLAP yet are not merged with it (in one cluster,
    whether or not the first segment's); and the largest error of the later segment's start
    in the earlier one's frame over the pairs merged with each other (None where a replay
    predates these or has no reference)."""
    later = list(segments.values())[1:]
    pairs = [s.get("pairs") for s in segments.values()]
    if not later or any(s.get("overlap") is None for s in later) or any(p is None for p in pairs):
        return dict.fromkeys(
            ("min_overlap", "unmerged_overlapping", "merged_max_error_m", "merged_max_error_deg")
        )
    # Each pair once, as the later segment's start in the earlier one's frame (as T_r0_rk).
    names = list(segments)
    together = [
        q
        for k, p in enumerate(pairs)
        for other, q in p.items()
        if q["merged"] and names.index(other) > k
    ]
    return {
        "min_overlap": min(s["overlap"] for s in later),
        "unmerged_overlapping": sum(
            any(q["overlap"] >= MUST_MERGE_OVERLAP and not q["merged"] for q in p.values())
            for p in pairs
        ),
        "merged_max_error_m": max((q["error_m"] for q in together), default=None),
        "merged_max_error_deg": max((q["error_deg"] for q in together), default=None),
    }


def _trajectory_columns(segments) -> dict:
    """The largest ATE and relative errors over the segments (None where a replay predates
    them or a segment has no estimates)."""
    errors = [s.get("trajectory") for s in segments]
    graphs = [s.get("graph_trajectory") for s in segments]
    if any(e is None for e in errors):
        errors, graphs = [], []  # every column None

    def worst(key: str) -> float | None:
        values = [e[key]["translation_m"] for e in errors if e[key] is not None]
        return max(values) if values else None

    def largest(of: list, key: str) -> float | None:
        values = [e[key] for e in of if e and e.get(key) is not None]
        return max(values) if values else None

    return {
        "max_ate_m": largest(errors, "ate_rmse_m"),
        "max_aligned_ate_m": largest(errors, "ate_aligned_rmse_m"),
        "max_rpe_1m_m": worst("rpe_1m"),
        "max_rpe_10m_m": worst("rpe_10m"),
        # The final pose graph's nodes (what the map is placed by), where there is one.
        "max_graph_ate_m": largest(graphs, "ate_rmse_m"),
        "max_graph_aligned_ate_m": largest(graphs, "ate_aligned_rmse_m"),
    }


if __name__ == "__main__":
    raise SystemExit(main())
