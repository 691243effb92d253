"""Helpers shared by the shipped studies: resumable runs and small result tables."""

from __future__ import annotations

import csv
import json
import statistics
import tomllib
from pathlib import Path

from fleetmap.experiments.api import run
from fleetmap.experiments.config import RunConfig


def run_or_load(out: Path, config: RunConfig, **tables: dict) -> dict:
    """metrics.json of a run folder, running it first when it has none (so studies resume)."""
    metrics = out / "metrics.json"
    if metrics.exists():
        return json.loads(metrics.read_text())
    return run(config, run={**tables.pop("run", {}), "out_dir": str(out)}, **tables).metrics


def write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        # Every row's columns, in order of first appearance: a failed run's row has fewer, and
        # rows of an older table may lack newer columns.
        fields = list(dict.fromkeys(k for row in rows for k in row))
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def sweep_metrics(sweep: Path) -> list[tuple[int, dict]]:
    """(seed, metrics.json) of every finished run of a sweep folder, by seed."""
    out = []
    for metrics in sorted(sweep.glob("runs/*/metrics.json")):
        with (metrics.parent / "config.toml").open("rb") as f:
            seed = tomllib.load(f)["run"]["seed"]
        out.append((seed, json.loads(metrics.read_text())))
    return sorted(out, key=lambda pair: pair[0])
