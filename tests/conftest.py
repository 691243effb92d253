"""Shared fixtures: the real data folder (fails under CI when missing, skips elsewhere), and a
reader of rerun recordings."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _zenoh_sessions_only_in_network_tests(request, monkeypatch):
    """A test that opens a Zenoh session (a run, a bus) must carry the network mark: the test
    command runs the other tests two at a time (pytest -n 2) and these one at a time: once, a
    run of a test beside the other tests gave other bits, for a reason not found (README:
    Tests)."""
    if request.node.get_closest_marker("network"):
        return
    from fleetmap.transport.bus import Bus

    def refuse(*args, **kwargs):
        raise AssertionError(f"{request.node.nodeid} opens a Zenoh session: mark it network")

    monkeypatch.setattr(Bus, "__init__", refuse)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The data root, skipping (failing in CI) with the `fleetmap data fetch` that would bring
    what it lacks."""
    from fleetmap.experiments.data import DATASETS, cache_dir
    from fleetmap.experiments.data import data_dir as find

    try:
        root = find()
    except ValueError as e:
        _no_data(str(e))
    lacking = [
        d.name for d in DATASETS.values() if not all((root / f.path).is_file() for f in d.files)
    ]
    if lacking:
        where = "" if root == cache_dir() else f" --dir {root}"
        _no_data(
            f"{root} lacks {', '.join(lacking)}: `fleetmap data fetch {' '.join(lacking)}"
            f"{where}` brings them"
        )
    return root


def _no_data(why: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI needs the data: {why}")
    pytest.skip(why)


@pytest.fixture(scope="session")
def willow(data_dir, tmp_path_factory):
    """The real Willow Garage plan's 30 x 20 m office crop (the held-out study's) as a truth
    raster, and three seeded start positions far apart in its free space."""
    from fleetmap.experiments.studies.heldout_office import write_crop
    from fleetmap.sim.worlds import load_world, spread_starts

    world = load_world(str(write_crop(tmp_path_factory.mktemp("willow"))))
    starts = spread_starts(world.truth, 3, 0, 0.2)
    return world.truth, [(s[0], s[1]) for s in starts]


@pytest.fixture(scope="session")
def window_in():
    """window_in(grid, other): the array slice of grid over other's window, grid grown to hold
    it, so two grids compare cell for cell: grid["value"][window_in(grid, other)]."""

    def window(grid, other) -> tuple[slice, slice]:
        i0, j0, i1, j1 = other.bounds
        grid.ensure(i0, j0, i1 - 1, j1 - 1)
        r0, c0 = other.j0 - grid.j0, other.i0 - grid.i0
        h, w = other.shape
        return np.s_[r0 : r0 + h, c0 : c0 + w]

    return window


@pytest.fixture(scope="session")
def older_cpus() -> list[dict[str, str]]:
    """Settings that make this machine compute as older CPUs do: NumPy's CPU-dispatched paths
    off (NPY_DISABLE_CPU_FEATURES) and OpenBLAS held to an older core (OPENBLAS_CORETYPE)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    dispatched = " ".join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))
    arch = platform.machine()
    if arch in ("x86_64", "AMD64"):
        cores = ["Sandybridge", "Prescott"]  # AVX, SSE3: both run on any x86-64 that runs NumPy
    elif arch in ("aarch64", "arm64"):
        cores = ["ARMV8"]
    else:
        pytest.skip(f"no OpenBLAS core names known here for {arch}")
    return [{"NPY_DISABLE_CPU_FEATURES": dispatched, "OPENBLAS_CORETYPE": core} for core in cores]


@pytest.fixture(scope="session")
def rrd_columns():
    """Reads a rerun recording back: {entity path: {column name: values, in time order}}."""
    return _entity_columns


def _entity_columns(path) -> dict:
    """{entity path: {column name: values, in time order}} of a recording."""
    import rerun.chunk

    out: dict[str, dict[str, list]] = {}
    for chunk in rerun.chunk.RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        columns = out.setdefault(chunk.entity_path, {})
        order = (
            np.argsort(batch.column("sim_time").cast("int64").to_numpy(), kind="stable")
            if "sim_time" in batch.schema.names
            else np.arange(batch.num_rows)
        )
        for name in batch.schema.names:
            if name == "sim_time":
                values = (batch.column(name).cast("int64").to_numpy() / 1e9).tolist()
            elif ":" in name:
                values = _rows(batch.column(name))
            else:
                continue
            columns.setdefault(name, []).extend(values[k] for k in order)
    return out


def _rows(column) -> list:
    """Each row's component instances. Image buffers (lists of integers) come as NumPy arrays:
    to_pylist would make a Python int of every pixel (20 s for the Intel replay's maps)."""
    import pyarrow as pa

    t = column.type
    if not (
        pa.types.is_list(t)
        and pa.types.is_list(t.value_type)
        and pa.types.is_integer(t.value_type.value_type)
    ):
        return column.to_pylist()
    return [
        [instance.values.to_numpy() for instance in row.values] if row.is_valid else None
        for row in column
    ]


@pytest.fixture()
def fleetmap_cli():
    """Start `fleetmap ARGS` as its own process (start(*args, **env) -> Popen, output piped);
    finish(proc) waits for it and returns its output; any still running at teardown is
    killed."""
    import subprocess

    from fleetmap.experiments.orchestrator import PYTHON_ARGV, fleetmap_env

    started: list[subprocess.Popen] = []

    def start(*args: str, **env: str) -> subprocess.Popen:
        proc = subprocess.Popen(
            [*PYTHON_ARGV, "-m", "fleetmap", *args],
            env=fleetmap_env(**env),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        started.append(proc)
        return proc

    def finish(proc: subprocess.Popen, timeout_s: float = 300.0) -> str:
        text, _ = proc.communicate(timeout=timeout_s)
        return text.decode(errors="replace")

    def wait_ready(out: Path, limit_s: float = 120.0) -> None:
        """Until the run in out has every node ready (its sim's log says so)."""
        import time

        sim_log = out / "logs" / "sim.log"
        deadline = time.monotonic() + limit_s
        while not (sim_log.exists() and "nodes ready" in sim_log.read_text()):
            if time.monotonic() > deadline:
                raise AssertionError(f"the run in {out} never started")
            time.sleep(0.2)

    def agent_pid(out: Path, robot: str) -> int:
        """The pid of robot's agent in the run in out (started with FLEETMAP_NODE_START=exec,
        so each node is its own process, found by its command line)."""
        pids = subprocess.run(
            ["pgrep", "-f", f"agent --config {out}/config.toml --id {robot}"],
            capture_output=True,
            text=True,
        ).stdout.split()
        assert len(pids) == 1, pids
        return int(pids[0])

    start.finish = finish
    start.wait_ready = wait_ready
    start.agent_pid = agent_pid
    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
