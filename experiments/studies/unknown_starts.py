"""Unknown starts on held-out offices: 3 robots started far apart (usually in different rooms)
on 30 x 20 m crops of the real Willow Garage map, the merger aligning their maps; per run
the merge outcome and map quality go to experiments/results/unknown_starts/<mode>.

    python -m fleetmap.experiments.studies.unknown_starts [--mode perfect|noisy] [--seeds 5]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.studies.common import run_or_load, write_csv
from fleetmap.experiments.studies.heldout_office import write_crop

RESULTS = Path(__file__).resolve().parent.parent / "results" / "unknown_starts"
CROPS = {"willow_tl": (0, 0, 400, 600), "willow_tr": (0, 565, 400, 600)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("perfect", "noisy"), default="perfect")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--work", type=Path, default=Path("runs/unknown_starts"))
    p.add_argument(
        "--worlds",
        nargs="+",
        choices=list(CROPS),
        default=list(CROPS),
        help="only these crops (run one process per crop to use both cores)",
    )
    p.add_argument(
        "--only-existing", action="store_true", help="collect finished runs only, start none"
    )
    args = p.parse_args(argv)
    noisy = args.mode == "noisy"
    rows = []
    for name in args.worlds:
        crop = CROPS[name]
        world = write_crop(args.work / "worlds", crop, name)
        for seed in range(args.seeds):
            folder = args.work / args.mode / f"{name}_seed{seed}"
            if args.only_existing and not (folder / "metrics.json").exists():
                continue
            m = run_or_load(
                folder,
                RunConfig(),
                run={
                    "seed": seed,
                    "robots": ["r0", "r1", "r2"],
                    "known_starts": False,
                    "start_layout": "spread",
                },
                sim={"world": str(world), "max_sim_time_s": 1200.0, "perfect_odometry": not noisy},
                agent={"scan_matching": noisy},
            )
            al = [a for r, a in m["alignment"].items() if r != "r0"]
            merged = all(a["merged_at_s"] is not None for a in al)
            rows.append(
                {
                    "world": name,
                    "seed": seed,
                    "end_reason": m["end_reason"],
                    "sim_time_s": m["sim_time_s"],
                    "all_merged": merged,
                    "last_merge_s": max((a["merged_at_s"] for a in al), default=None)
                    if merged
                    else None,
                    "max_error_m": max(a["error_m"] for a in al) if merged else None,
                    "max_error_deg": round(math.degrees(max(a["error_rad"] for a in al)), 4)
                    if merged
                    else None,
                    "merges_wrong": m["merges_wrong"],
                    "merges_rejected": m["merges_rejected"],
                    **{k: round(v, 4) for k, v in m["map_quality"].items()},
                    "ate_rmse_max_m": max(v for v in m["trajectory_ate_rmse_m"].values()),
                    "realtime_factor": m["realtime_factor"],
                }
            )
            print(json.dumps(rows[-1]))
    out = RESULTS / args.mode
    if not rows:
        print("no finished runs")
        return 1
    write_csv(out / "runs.csv", rows)
    ok = [
        r for r in rows if r["all_merged"] and r["max_error_m"] < 0.10 and r["max_error_deg"] < 1.0
    ]
    summary = {
        "runs": len(rows),
        "all_merged_within_0.10m_1deg": len(ok),
        "wrong_merges": sum(r["merges_wrong"] for r in rows),
        "min_coverage": min(r["coverage"] for r in rows),
        "min_occ_precision": min(r["occ_precision"] for r in rows),
        "min_wall_recall": min(r["wall_recall"] for r in rows),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
