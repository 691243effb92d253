"""Local SLAM offline: a finished run's true trajectory cast again in PyBullet, with the sim's
odometry and lidar noise, through the agents' LocalSlam alone (no bus, no merger, no driving),
so a change to the pose estimate is measured on the very path the robot drove, in a fraction
of the run's time.

    python -m fleetmap.experiments.studies.slam_offline RUN [--set agent.loop_closure=true ...]
        [--robot r0] [--ticks 1000] [--recorded]

The lidar sees the teammates' bodies at their true poses, as the sim's did (sim.see_robots).

Prints, per robot, the ATE of the online estimate (the pose the robot held at each tick, as
a run's trajectory_errors), of the final pose graph's nodes (what the map is placed by) and
the robot's own map scored against the truth (occupied precision, wall recall, false free).
"""

from __future__ import annotations

import argparse
import json
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetmap.agents.local_slam import LocalSlam
from fleetmap.experiments.config import RunConfig, config_from_dict
from fleetmap.gridmap.cells import LOGODDS_MODEL
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.scoring import Scorer, reachable_area, resample_to_truth
from fleetmap.gridmap.transform import Pose2, compose, invert
from fleetmap.sim.odometry import Odometry
from fleetmap.sim.scene import Scene
from fleetmap.sim.simulation import noisy_ranges
from fleetmap.sim.worlds import World, load_world
from fleetmap.transport.messages import Scan


@dataclass
class OfflineRun:
    slam: LocalSlam
    grid: Grid  # the robot's own map at the end
    online: np.ndarray  # (ticks, 3) the estimate held at each tick, own frame
    truth_local: np.ndarray  # (ticks, 3) the true pose, own frame
    cpu_s: float  # of LocalSlam and the map's integration, not of casting the scans


def run_local_slam(
    config: RunConfig,
    world: World,
    true_world: np.ndarray,
    start: Pose2,
    index: int,
    teammates: list[np.ndarray] | None = None,
    ticks: int | None = None,
) -> OfflineRun:
    """Cast robot index's true path (world frame, one pose per tick) again and run LocalSlam
    on it as the agent does, integrating each scan into its map at the estimate. teammates:
    the other robots' true paths, whose bodies the lidar sees as the sim's did
    (sim.see_robots); ticks: only the first so many."""
    sim, agent = config.sim, config.agent
    seed = config.run.seed
    others = teammates if sim.see_robots and teammates else []
    scene = Scene(
        world.truth, 1 + len(others), sim.robot_radius_m, sim.robot_shape, sim.ray_threads
    )
    alphas = (0.0,) * 4 if sim.perfect_odometry else sim.odometry_alphas
    odometer = Odometry(alphas, np.random.default_rng([seed, index, 0x0D0]))
    lidar_rng = np.random.default_rng([seed, 0x5CA7, index])
    amin, inc = sim.beam_angles()
    angles = amin + inc * np.arange(sim.lidar_beams)
    slam = LocalSlam(agent, LOGODDS_MODEL)
    grid = robot_grid(GridSpec(agent.resolution_m))
    integrator = ScanIntegrator()
    T = invert(start)
    online, truth_local = [], []
    cast_s = 0.0
    t0 = time.process_time()
    for k in range(len(true_world) if ticks is None else min(ticks, len(true_world))):
        if k > 0:
            odometer.update(tuple(true_world[k - 1]), tuple(true_world[k]))
        scan = None
        if k % sim.scan_every_ticks == 0:
            c0 = time.process_time()
            pose = tuple(true_world[k])
            scene.place([pose] + [tuple(o[min(k, len(o) - 1)]) for o in others])
            true = scene.cast([pose], angles, sim.lidar_max_range_m, bool(others))[0]
            scan = Scan(
                "r",
                k,
                noisy_ranges(true, sim.lidar_max_range_m, sim.lidar_noise_m, lidar_rng),
                amin,
                inc,
                sim.lidar_max_range_m,
                odometer.pose,
            )
            cast_s += time.process_time() - c0
        rebuilt = slam.update(scan, odometer.pose)
        if rebuilt is not None:
            grid = rebuilt
        if scan is not None:
            integrator.integrate(
                grid, *slam.pose, scan.ranges_m, angles, scan.max_range_m, scan.no_return_m
            )
        online.append(slam.pose)
        truth_local.append(compose(T, tuple(true_world[k])))
    cpu_s = time.process_time() - t0 - cast_s
    scene.close()
    return OfflineRun(slam, grid, np.asarray(online), np.asarray(truth_local), cpu_s)


def run_recorded(
    config: RunConfig, scans: dict, robot: str, start: Pose2, ticks: int | None = None
) -> OfflineRun:
    """Robot's own scans and odometry as the run's sim sent them (nodes/scans.npz, kept with
    sim.record_scans) through LocalSlam: the agent's input to the bit."""
    agent = config.agent
    amin, inc = float(scans["angle_min_rad"]), float(scans["angle_increment_rad"])
    rmax = float(scans["max_range_m"])
    ranges, odom = scans[f"{robot}/ranges"], scans[f"{robot}/odom"]
    angles = amin + inc * np.arange(ranges.shape[1])
    slam = LocalSlam(agent, LOGODDS_MODEL)
    grid = robot_grid(GridSpec(agent.resolution_m))
    integrator = ScanIntegrator()
    T = invert(start)
    online, truth_local = [], []
    n = len(ranges) if ticks is None else min(ticks, len(ranges))
    t0 = time.process_time()
    for k in range(n):
        scan = Scan(
            robot, int(scans[f"{robot}/tick"][k]), ranges[k], amin, inc, rmax, tuple(odom[k])
        )
        rebuilt = slam.update(scan, scan.odom)
        if rebuilt is not None:
            grid = rebuilt
        integrator.integrate(grid, *slam.pose, scan.ranges_m, angles, rmax, None)
        online.append(slam.pose)
        truth_local.append(compose(T, tuple(scans[f"{robot}/truth"][k])))
    return OfflineRun(
        slam, grid, np.asarray(online), np.asarray(truth_local), time.process_time() - t0
    )


def summarise(config: RunConfig, world: World, run: OfflineRun, start: Pose2) -> dict:
    """ATE of the online estimate and of the pose graph, loops, and the map's scores."""
    sim, agent, slam = config.sim, config.agent, run.slam
    online, truth_local, grid = run.online, run.truth_local, run.grid
    out = {
        "ticks": len(online),
        "cpu_s": round(run.cpu_s, 1),
        "ate_online_m": _rmse(online, truth_local),
        "scans_matched": slam.scans_matched,
        "scans_recovered": slam.scans_recovered,
        "loops_closed": slam.loops_closed,
        "map_rebuilds": slam.map_rebuilds,
    }
    lc = slam.loop_closer
    if lc is not None:
        node_ticks = [k * sim.scan_every_ticks for k in lc.node_scans]
        out["ate_graph_m"] = _rmse(np.asarray(lc.poses), truth_local[node_ticks])
        out["loop_candidates"] = lc.candidates_found
        out["loops_trusted"] = len(lc.loops)
        out["loops_wrong"] = sum(
            _loop_error(e, z, truth_local, node_ticks) > 0.1 for e, z in lc.loops
        )
    classes = LOGODDS_MODEL.classify_grid(grid)
    reach = reachable_area(world.truth, [start[:2]], sim.robot_radius_m)
    on_truth = resample_to_truth(classes, agent.resolution_m, grid.i0, grid.j0, start, world.truth)
    out.update(
        {k: round(v, 4) for k, v in Scorer(world.truth, reach).score_on_truth(on_truth).items()}
    )
    return out


def _rmse(est: np.ndarray, true: np.ndarray) -> float:
    d = est[:, :2] - true[:, :2]
    return round(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))), 4)


def _loop_error(edge, z: Pose2, truth_local: np.ndarray, node_ticks: list[int]) -> float:
    """How far [m] a loop edge's measured pose is from the true relative pose."""
    a, b = truth_local[node_ticks[edge.anchor]], truth_local[node_ticks[edge.node]]
    rel = compose(invert(tuple(a)), tuple(b))
    return math.dist(rel[:2], z[:2])


def parse_value(text: str):
    """A --set value as TOML reads it (true, 3, 0.5, "x"), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def with_settings(data: dict, settings: list[str]) -> dict:
    """data (a run configuration's tables, as TOML reads them) with --set TABLE.KEY=VALUE
    changes made; ValueError naming a setting not of that form."""
    for item in settings:
        key, eq, value = item.partition("=")
        table, dot, name = key.partition(".")
        if not (eq and dot and table and name):
            raise ValueError(f"--set {item!r}: expected TABLE.KEY=VALUE")
        data.setdefault(table, {})[name] = parse_value(value)
    return data


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a finished run's --out folder")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="change a setting of the run's config (repeatable)",
    )
    p.add_argument("--robot", action="append", help="only these robots (repeatable)")
    p.add_argument("--ticks", type=int, help="only the first so many ticks")
    p.add_argument(
        "--recorded",
        action="store_true",
        help="the run's own scans (nodes/scans.npz, sim.record_scans) instead of casting again",
    )
    args = p.parse_args(argv)
    try:
        data = with_settings(tomllib.loads((args.run / "config.toml").read_text()), args.set)
    except ValueError as e:
        raise SystemExit(str(e)) from e
    config = config_from_dict(data, str(args.run / "config.toml"))
    sim = config.sim
    world = load_world(sim.world, config.run.seed, sim.world_size_m, sim.resolution_m)
    with np.load(args.run / "nodes" / "trajectories.npz") as z:
        paths = {r: z[r] for r in config.run.robots}
    scans = None
    if args.recorded:
        with np.load(args.run / "nodes" / "scans.npz") as z:
            scans = {f: z[f] for f in z.files}
    for k, r in enumerate(config.run.robots):
        if args.robot and r not in args.robot:
            continue
        start = tuple(config.run.starts[k])
        if scans is not None:
            run = run_recorded(config, scans, r, start, args.ticks)
        else:
            teammates = [paths[o] for o in config.run.robots if o != r]
            run = run_local_slam(config, world, paths[r], start, k, teammates, args.ticks)
        print(json.dumps({"robot": r, **summarise(config, world, run, start)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
