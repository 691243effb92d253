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
