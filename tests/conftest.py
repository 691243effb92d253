"""Shared fixtures: the real data folder (fails under CI when missing, skips elsewhere)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def data_dir() -> Path:
    from experiments.data import data_dir as find

    try:
        return find()
    except ValueError as e:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI needs the shared data: {e}")
        pytest.skip(str(e))


@pytest.fixture(scope="session")
def willow(data_dir, tmp_path_factory):
    """The real Willow Garage plan's 30 x 20 m office crop (the held-out study's) as a truth
    raster, and three seeded start positions far apart in its free space."""
    from experiments.studies.heldout_office import write_crop
    from sim.worlds import load_world, spread_starts

    world = load_world(str(write_crop(tmp_path_factory.mktemp("willow"))))
    starts = spread_starts(world.truth, 3, 0, 0.2)
    return world.truth, [(s[0], s[1]) for s in starts]
