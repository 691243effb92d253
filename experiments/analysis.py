"""Numbers a paper reports from a sweep's results: speedup over robot counts and paired
comparisons of strategies, both per seed (same building) with Student t-intervals."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleetmap.experiments.sweep import SEED_AXIS, mean_interval

ROBOTS_AXIS = "run.robots"
STRATEGY_AXIS = "merger.strategy"


def time_to(row: dict, level: str = "95") -> float:
    """Sim time [s] to the coverage level; a run that never got there counts its max sim time."""
    t = row.get(f"t{level}_s")
    return float(t) if isinstance(t, int | float) else float(row["max_sim_time_s"])


def _other_axes(axes: list[str], *drop: str) -> list[str]:
    return [a for a in axes if a not in (SEED_AXIS, *drop)]


def speedup(rows: list[dict], axes: list[str], level: str = "95") -> list[dict[str, Any]]:
    """Per combination of the other axes and robot count N: the per-seed speedup
    t(1 robot) / t(N robots), its mean and 95 % t-interval over seeds."""
    if ROBOTS_AXIS not in axes or SEED_AXIS not in axes:
        return []
    others = _other_axes(axes, ROBOTS_AXIS)
    by = {(tuple(r[a] for a in others), r[ROBOTS_AXIS], r[SEED_AXIS]): r for r in rows}
    out = []
    for key in sorted({k[0] for k in by}, key=str):
        counts = sorted({k[1] for k in by if k[0] == key})
        if 1 not in counts:
            continue  # no single-robot runs to compare with
        for n in counts:
            ratios = {
                s: time_to(by[(key, 1, s)], level) / time_to(by[(key, n, s)], level)
                for (g, m, s) in by
                if g == key and m == n and (key, 1, s) in by
            }
            mean, std, lo, hi = mean_interval(list(ratios.values()))
            out.append(
                {
                    **dict(zip(others, key, strict=True)),
                    "robots": n,
                    "seeds": len(ratios),
                    f"speedup_t{level}_mean": mean,
                    "std": std,
                    "ci95_lo": lo,
                    "ci95_hi": hi,
                    "per_seed": " ".join(f"{s}:{v:.3f}" for s, v in sorted(ratios.items())),
                }
            )
    return out


# What a paired comparison can be made on: name -> (value of a run's row, unit). Times to a
# coverage level count the max sim time when never reached; "end" is the sim time the run ended
# (explored, at its coverage stop, or at max sim time); "distance" the team's path length.
PAIRED_METRICS: dict[str, tuple[Callable[[dict], float | None], str]] = {
    **{
        f"t{level}": (lambda row, level=level: time_to(row, level), "s")
        for level in ("90", "95", "99")
    },
    "end": (lambda row: _number(row.get("sim_time_s")), "s"),
    "distance": (lambda row: _number(row.get("distance_total_m")), "m"),
}


def _number(value: Any) -> float | None:
    """A row's value as a float, None when the run has none (it failed)."""
    return float(value) if isinstance(value, int | float) else None


def paired_differences(
    rows: list[dict], axes: list[str], baseline: str, metric: str = "t95"
) -> list[dict[str, Any]]:
    """Per robot count and strategy: mean of metric(strategy) - metric(baseline) over the
    seeds both ran, with its 95 % t-interval; 'excludes_0' says whether the interval leaves out
    zero. metric: a name of PAIRED_METRICS; a seed where either run lacks the value is left
    out."""
    if metric not in PAIRED_METRICS:
        raise ValueError(f"unknown paired metric {metric!r} (known: {', '.join(PAIRED_METRICS)})")
    value, unit = PAIRED_METRICS[metric]
    if STRATEGY_AXIS not in axes or SEED_AXIS not in axes:
        return []
    others = _other_axes(axes, STRATEGY_AXIS)
    by = {(tuple(r[a] for a in others), r[STRATEGY_AXIS], r[SEED_AXIS]): r for r in rows}
    strategies = sorted({k[1] for k in by} - {baseline})
    out = []
    for key in sorted({k[0] for k in by}, key=str):
        seeds = sorted({k[2] for k in by if k[0] == key and k[1] == baseline})
        for strategy in strategies:
            pairs = [
                (value(by[(key, strategy, s)]), value(by[(key, baseline, s)]))
                for s in seeds
                if (key, strategy, s) in by
            ]
            diffs = [a - b for a, b in pairs if a is not None and b is not None]
            mean, std, lo, hi = mean_interval(diffs)
            out.append(
                {
                    **dict(zip(others, key, strict=True)),
                    "strategy": strategy,
                    "baseline": baseline,
                    "seeds": len(diffs),
                    f"diff_{metric}_mean_{unit}": mean,
                    "std": std,
                    "ci95_lo": lo,
                    "ci95_hi": hi,
                    "excludes_0": lo is not None and (hi < 0 or lo > 0),
                }
            )
    return out


def paired_table(rows: list[dict], axes: list[str], baseline: str) -> list[dict[str, Any]]:
    """paired_differences on every PAIRED_METRICS entry, in one long table (a metric column,
    mean in the metric's unit)."""
    out = []
    for metric, (_, unit) in PAIRED_METRICS.items():
        for row in paired_differences(rows, axes, baseline, metric):
            mean_key = f"diff_{metric}_mean_{unit}"
            out.append(
                {("diff_mean" if k == mean_key else k): v for k, v in row.items()}
                | {"metric": metric, "unit": unit}
            )
    return out


def write_table(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    columns = list(rows[0])
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in columns})


def write_analysis(out: Path, rows: list[dict], axes: list[str]) -> None:
    """speedup.csv and paired comparisons against nearest (and greedy) where the axes allow:
    paired_vs_B.csv on time to 95 %, paired_vs_B_metrics.csv on every PAIRED_METRICS entry."""
    write_table(out / "speedup.csv", speedup(rows, axes))
    strategies = {r.get(STRATEGY_AXIS) for r in rows}
    for baseline in ("nearest", "greedy"):
        if baseline in strategies and len(strategies) > 1:
            write_table(out / f"paired_vs_{baseline}.csv", paired_differences(rows, axes, baseline))
            write_table(
                out / f"paired_vs_{baseline}_metrics.csv", paired_table(rows, axes, baseline)
            )
