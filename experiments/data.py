"""Where the shared real data lives: one setting, FLEETMAP_DATA (default
../shared/data beside the checkout)."""

from __future__ import annotations

import os
from pathlib import Path

_DEFAULT = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def data_dir() -> Path:
    """The shared data folder (FLEETMAP_DATA or ../shared/data); ValueError when missing."""
    path = Path(os.environ.get("FLEETMAP_DATA", _DEFAULT))
    if not path.is_dir():
        raise ValueError(f"data folder {path} not found: set FLEETMAP_DATA to the shared data")
    return path
