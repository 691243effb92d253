"""Where the shared real data lives: one setting, FLEETMAP_DATA (default ../shared/data, taken
from the working directory, else from beside the source checkout)."""

from __future__ import annotations

import os
from pathlib import Path

_BESIDE_CHECKOUT = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def data_dir() -> Path:
    """The shared data folder; ValueError naming where it looked when it is missing."""
    if "FLEETMAP_DATA" in os.environ:
        candidates = [Path(os.environ["FLEETMAP_DATA"])]
    else:
        candidates = [Path("../shared/data").resolve(), _BESIDE_CHECKOUT]
    for path in candidates:
        if path.is_dir():
            return path
    raise ValueError(f"data folder not found at {', '.join(map(str, candidates))}: "
                     "set FLEETMAP_DATA to the shared data")


DATA_PREFIX = "data:"


def resolve_world(spec: str) -> str:
    """A world spec with "data:" (a path inside the shared data folder) made absolute, so
    scenarios name real floor plans the same way on every machine."""
    if spec.startswith(DATA_PREFIX):
        return str(data_dir() / spec[len(DATA_PREFIX):])
    return spec
