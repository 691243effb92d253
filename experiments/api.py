"""The Python API: the same runs as `fleetmap run`, from a script or a notebook.

from fleetmap.experiments.api import run
result = run(None, run={"robots": ["r0", "r1"], "out_dir": "out"}, sim={"world": "maze"})
result.metrics["coverage"], result.map_yaml
run(None, rerun="save", run={"out_dir": "out"})  # also out/recording.rrd (fleetmap[rerun])

from fleetmap.experiments.api import sweep
result = sweep("experiments/scenarios/smoke.toml", out="out/smoke", jobs=1)
result.rows  # one dict per run: axis values and metrics, as in results.csv
"""

from __future__ import annotations

from pathlib import Path

from fleetmap.experiments.config import RunConfig, load_config
from fleetmap.experiments.orchestrator import RunResult, run_experiment
from fleetmap.experiments.sweep import SweepResult, load_scenario, parse_shard, run_sweep


def run(
    config: RunConfig | str | Path | None = None,
    progress: bool = False,
    rerun: str = "off",
    only: tuple[str, ...] | None = None,
    **tables: dict,
) -> RunResult:
    """Run one experiment. config: a RunConfig, a TOML path or None for the defaults; tables:
    overrides per table, e.g. run={"seed": 3}, sim={"world": "maze"}; rerun: "save" records
    the run to OUT/recording.rrd, "spawn" to a rerun viewer, "connect ADDRESS" to one elsewhere,
    "serve" to the web viewer on this machine (experiments.recorder; needs fleetmap[rerun]); only:
    the nodes started here (sim, merger and some robots; the rest join through
    network.router), None for all."""
    base = config if isinstance(config, RunConfig) else load_config(config)
    return run_experiment(
        base.replace(**{k: v for k, v in tables.items() if v}), progress, rerun, only
    )


def sweep(
    scenario: str | Path,
    out: str | Path | None = None,
    jobs: int | None = None,
    shard: str = "1/1",
    progress: bool = False,
    plots: bool = True,
) -> SweepResult:
    """Run (or resume) a scenario's sweep, as `fleetmap sweep`; returns its rows and paths."""
    s = load_scenario(scenario)
    folder = Path(out) if out is not None else Path("out") / "sweeps" / s.name
    return run_sweep(s, folder, jobs, parse_shard(shard), progress, plots)
