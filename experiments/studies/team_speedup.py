"""Team speed-up: sim time to 95 % coverage of 1 robot vs 3 robots on the default world over
seeds; table and plot into experiments/results/team_speedup (runs resume from --work).

    python -m fleetmap.experiments.studies.team_speedup [--seeds 5] [--work runs/team_speedup]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from matplotlib.figure import Figure

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.studies.common import mean_sd, run_or_load, write_csv

RESULTS = Path(__file__).resolve().parent.parent / "results" / "team_speedup"
TEAMS = (1, 3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--work", type=Path, default=Path("runs/team_speedup"))
    p.add_argument("--max-sim-time", type=float, default=2400.0)
    args = p.parse_args(argv)
    rows = []
    for seed in range(args.seeds):
        for n in TEAMS:
            m = run_or_load(
                args.work / f"n{n}_seed{seed}",
                RunConfig(),
                run={"seed": seed, "robots": [f"r{k}" for k in range(n)]},
                # Exact odometry, as the committed results were made.
                sim={"max_sim_time_s": args.max_sim_time, "perfect_odometry": True},
                agent={"scan_matching": False},
            )
            rows.append(
                {
                    "robots": n,
                    "seed": seed,
                    "end_reason": m["end_reason"],
                    "sim_time_s": m["sim_time_s"],
                    "t90_s": m["time_to_coverage_s"]["0.90"],
                    "t95_s": m["time_to_coverage_s"]["0.95"],
                    "coverage": round(m["coverage"], 4),
                    "occ_precision": round(m["map_quality"]["occ_precision"], 4),
                    "wall_recall": round(m["map_quality"]["wall_recall"], 4),
                    "fleet_kB": round(sum(m["bytes_sent"].values()) / 1000, 1),
                    "realtime_factor": m["realtime_factor"],
                }
            )
            print(json.dumps(rows[-1]))
    write_csv(RESULTS / "runs.csv", rows)
    summary = {}
    for n in TEAMS:
        t95 = [r["t95_s"] for r in rows if r["robots"] == n]
        reached = [t for t in t95 if t is not None]
        mean, sd = mean_sd(reached) if reached else (None, None)
        summary[f"{n}_robots"] = {
            "t95_mean_s": mean,
            "t95_sd_s": sd,
            "reached": len(reached),
            "runs": len(t95),
            "t95_s": t95,
        }
    per_seed = [
        a["t95_s"] / b["t95_s"]
        for a, b in zip(
            [r for r in rows if r["robots"] == 1],
            [r for r in rows if r["robots"] == 3],
            strict=True,
        )
        if a["t95_s"] and b["t95_s"]
    ]
    summary["speedup_per_seed"] = per_seed
    if per_seed:
        summary["speedup_mean"], summary["speedup_sd"] = mean_sd(per_seed)
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=2))
    _plot(rows)
    print(json.dumps(summary, indent=2))
    return 0


def _plot(rows: list[dict]) -> None:
    fig = Figure(figsize=(5, 3.5), dpi=110)
    ax = fig.add_subplot()
    for n in TEAMS:
        t = [r["t95_s"] for r in rows if r["robots"] == n and r["t95_s"] is not None]
        ax.scatter([n] * len(t), t, label=f"{n} robot{'s' * (n > 1)}")
    ax.set_xticks(TEAMS)
    ax.set_xlabel("robots")
    ax.set_ylabel("sim time to 95 % coverage [s]")
    ax.set_title("default office, 30 x 20 m")
    fig.tight_layout()
    fig.savefig(RESULTS / "t95.png")


if __name__ == "__main__":
    raise SystemExit(main())
