"""The Python API: the same runs as `fleetmap run`, from a script or a notebook.

    from experiments.api import run
    result = run(None, run={"robots": ["r0", "r1"], "out_dir": "out"}, sim={"world": "maze"})
    result.metrics["coverage"], result.map_yaml
"""

from __future__ import annotations

from pathlib import Path

from experiments.config import RunConfig, load_config
from experiments.orchestrator import RunResult, run_experiment


def run(config: RunConfig | str | Path | None = None, progress: bool = False,
        **tables: dict) -> RunResult:
    """Run one experiment. config: a RunConfig, a TOML path or None for the defaults; tables:
    overrides per table, e.g. run={"seed": 3}, sim={"world": "maze"}."""
    base = config if isinstance(config, RunConfig) else load_config(config)
    return run_experiment(base.replace(**{k: v for k, v in tables.items() if v}), progress)
