"""`fleetmap bench`: ray integration, delta coding, decoding, lidar and whole-run speed."""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.data import data_dir
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.warmup import warm_kernels
from fleetmap.sim.carmen import flaser_angles, read_carmen
from fleetmap.transport.overhead import measure_overhead

N_SCANS = 50
LOG_MAX_RANGE_M = 20.0  # mapping cap for the real log (its no-return codes are 50-82 m)


def _integration_rate(scans: list[tuple[np.ndarray, np.ndarray]], max_range_m: float) -> dict:
    """Median cell updates per second over scans, each on a cold 5 cm grid (pre-grown)."""
    rates, cells = [], []
    for ranges, angles in scans:
        grid = robot_grid(GridSpec(0.05))
        grid.ensure_disc(0.0, 0.0, max_range_m)
        integ = ScanIntegrator()
        t = time.perf_counter()
        n = integ.integrate(grid, 0.0, 0.0, 0.0, ranges, angles, max_range_m)
        dt = time.perf_counter() - t
        rates.append(n / dt)
        cells.append(n)
    return {
        "cell_updates_per_s": statistics.median(rates),
        "cells_per_scan": statistics.median(cells),
    }


def synthetic_scans(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """360 beams over 360 deg, ranges uniform in 0.5..10 m, 20 % max-range returns."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    out = []
    for _ in range(n):
        r = rng.uniform(0.5, 10.0, 360)
        r[rng.random(360) < 0.2] = 10.0
        out.append((r, angles))
    return out


def log_scans(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    log = read_carmen(data_dir() / "laser" / "intel" / "intel-corrected.log.gz")
    step = max(1, len(log.scans) // n)
    out = []
    for s in log.scans[::step][:n]:
        r = np.where(s.ranges_m >= LOG_MAX_RANGE_M, LOG_MAX_RANGE_M, s.ranges_m)
        out.append((r, flaser_angles(r.size)))
    return out


def _lidar_rate() -> float:
    from fleetmap.sim.config import SimConfig
    from fleetmap.sim.simulation import Simulation
    from fleetmap.sim.worlds import depot_starts, load_world

    world = load_world("office")
    config = SimConfig()
    sim = Simulation(world, depot_starts(world.truth, 3, 0, 0.2), config, 0)
    times = []
    for _ in range(30):
        t = time.perf_counter()
        sim.scans()
        times.append(time.perf_counter() - t)
    sim.close()
    return 3 * config.lidar_beams / statistics.median(times)


def _run_figures(out: Path, run_seconds: float, robots: int) -> dict:
    """A run of the default world at the default rates with `robots` robots: ticks/s, the
    real-time factor, and the recorded deltas' bytes per changed cell."""
    from fleetmap.experiments.api import run
    from fleetmap.transport.messages import Delta

    result = run(
        RunConfig(),
        run={"out_dir": str(out), "robots": [f"r{k}" for k in range(robots)]},
        sim={"max_sim_time_s": run_seconds},
        agent={"record_deltas": True},
    )
    per_cell, decode_us = [], []
    for path in sorted((out / "deltas").glob("*.bin")):
        payload = path.read_bytes()
        t = time.perf_counter()
        d = Delta.decode(payload)
        decode_us.append((time.perf_counter() - t) * 1e6)
        if d.index.size:
            per_cell.append(len(payload) / d.index.size)
    sim_facts = json.loads((out / "nodes" / "sim.json").read_text())
    return {
        "run_robots": robots,
        "run_sim_time_s": result.metrics["sim_time_s"],
        "run_ticks_per_s": sim_facts["ticks"] / sim_facts["loop_wall_s"],
        "run_realtime_factor": sim_facts["sim_time_s"] / sim_facts["loop_wall_s"],
        "deltas_recorded": len(per_cell),
        "delta_bytes_per_changed_cell_median": statistics.median(per_cell),
        "delta_bytes_per_changed_cell_p90": float(np.percentile(per_cell, 90)),
        "delta_decode_us_median": statistics.median(decode_us),
    }


def _exact_odometry_run_figure(out: Path, run_seconds: float, robots: int) -> dict:
    """The same run with exact odometry and no scan matching (sim.perfect_odometry = true),
    as the committed sweeps that ask for it run."""
    from fleetmap.experiments.api import run

    run(
        RunConfig(),
        run={"out_dir": str(out), "robots": [f"r{k}" for k in range(robots)]},
        sim={"max_sim_time_s": run_seconds, "perfect_odometry": True},
        agent={"scan_matching": False},
    )
    sim_facts = json.loads((out / "nodes" / "sim.json").read_text())
    return {
        "run_exact_odometry_realtime_factor": sim_facts["sim_time_s"] / sim_facts["loop_wall_s"]
    }


def run_benchmarks(out: Path, run_seconds: float, robots: int = 4) -> dict:
    warm_kernels()
    result = {
        "ray_integration_synthetic": _integration_rate(synthetic_scans(N_SCANS), 10.0),
        "ray_integration_intel_log": _integration_rate(log_scans(N_SCANS), LOG_MAX_RANGE_M),
        "lidar_rays_per_s": _lidar_rate(),
        "zenoh_overhead_bytes_per_message": {
            "spaced_2ms": measure_overhead(gap_s=0.002),
            "burst": measure_overhead(gap_s=0.0),
        },
    }
    result.update(_run_figures(out, run_seconds, robots))
    result.update(_exact_odometry_run_figure(out / "exact_odometry", run_seconds, robots))
    return result
