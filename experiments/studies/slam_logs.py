"""Local SLAM on the shared laser logs, offline: each whole log as one robot, on the log's
odometry, through the agents' LocalSlam alone (no bus, no merger), scored against the log's
corrected poses. All 13 logs take about a minute, where replays take an hour, so a change to
the pose estimate is measured on every log rather than tuned on one. (The shared logs' odometry
is itself near the corrected poses: experiments/results/slam_logs/README.md.)

    python -m fleetmap.experiments.studies.slam_logs [--logs intel aces] [--jobs 2]
        [--set agent.KEY=VALUE ...] [--front-end corrected] [--table NAME.csv]

The agents are set up as `fleetmap replay LOG --robots 1 --poses odometry` sets them up (the
matcher for the log's median step between scans), and each scan goes in as the replay's
agent takes it, so the online ATE is the replay's.

Per log: the ATE of the log's odometry (what the estimate starts from), of the pose held at each
scan (online) and of the final pose graph's nodes (what the map is placed by), each in the
start frame and aligned (pose_errors), the graph's RPE over 1 m and 10 m of path, how far the
matched steps between nodes are off the corrected ones, and how many trusted loop edges are
more than WRONG_LOOP_M or WRONG_LOOP_DEG off.

--front-end corrected puts every scan at its corrected pose instead of matching it (an oracle
front end): what is left of the error is the back end's, from its loop search, its consistency
test and its optimisation against the odometry edges.

--odometry drifting replaces the log's odometry by odometry that drifts: the corrected motion
between scans, cut into steps a sim tick long, each given noise of the sim's odometry variances
(sim.odometry_alphas) from a stream seeded by run.seed (sim.odometry.drifting_odometry, what
`fleetmap replay --poses drifting` plays). The shared logs' own odometry stays near the
corrected poses, so only this tests the pose estimate on real scans against odometry that
drifts.
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetmap.agents.config import matcher_for_step
from fleetmap.agents.local_slam import LocalSlam
from fleetmap.experiments.config import RunConfig, config_from_dict
from fleetmap.experiments.data import data_dir
from fleetmap.experiments.outputs import pose_errors
from fleetmap.experiments.studies.common import write_csv
from fleetmap.experiments.studies.slam_offline import with_settings
from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle
from fleetmap.sim.carmen import mapping_ranges
from fleetmap.sim.log_player import LaserLog, load_laser_log
from fleetmap.sim.odometry import drifting_odometry
from fleetmap.transport.messages import Scan

RESULTS = Path(__file__).resolve().parent.parent / "results" / "slam_logs"
WRONG_LOOP_M = 0.3  # a trusted loop edge further than this off the corrected poses is wrong
WRONG_LOOP_DEG = 3.0
FRONT_ENDS = ("matched", "corrected")
ODOMETRIES = ("log", "drifting")
MARK_M = 0.10  # issue 33's ATE mark for a whole log as one robot


@dataclass(frozen=True)
class LogRun:
    slam: LocalSlam
    online: np.ndarray  # (scans, 3) the estimate held at each scan, start frame
    truth: np.ndarray  # (scans, 3) the corrected poses, start frame
    odometry: np.ndarray  # (scans, 3) the odometry it ran on, start frame
    cpu_s: float


class CorrectedFrontEnd:
    """A matcher that puts each scan at its corrected pose (LocalSlam calls match once per
    scan, in order): the oracle front end."""

    def __init__(self, truth: np.ndarray):
        self.truth = truth
        self.scans = 0

    def match(self, predicted: Pose2, *scan) -> tuple[Pose2, bool]:
        pose = tuple(float(v) for v in self.truth[self.scans])
        self.scans += 1
        return pose, True


def log_path(name: str) -> Path:
    return data_dir() / "laser" / name / f"{name}-corrected.log.gz"


def agent_config(config: RunConfig, log: LaserLog) -> RunConfig:
    """The agents as an odometry replay of log sets them up: the matcher for the log's step
    between scans (agent.matcher "auto")."""
    matcher = matcher_for_step(config.agent.matcher, log.median_step_m())
    return config.replace(agent={"matcher": matcher})


def run_log(
    config: RunConfig,
    name: str,
    front_end: str = "matched",
    scans: int | None = None,
    odometry: str = "log",
) -> LogRun:
    """The whole log name (one robot; scans: only its first so many, at least 2) through
    LocalSlam on its odometry ("log") or on odometry that drifts ("drifting")."""
    if front_end not in FRONT_ENDS:
        raise ValueError(f"front end must be one of {', '.join(FRONT_ENDS)}, got {front_end!r}")
    if odometry not in ODOMETRIES:
        raise ValueError(f"odometry must be one of {', '.join(ODOMETRIES)}, got {odometry!r}")
    if scans is not None and scans < 2:
        raise ValueError(f"scans must be at least 2, got {scans}")
    log = load_laser_log(log_path(name), 1, "odometry")
    seg = log.segments[0]  # its corrected poses are the log's, whatever poses it plays
    to_start = invert(tuple(seg.corrected[0]))
    truth = np.array([compose(to_start, tuple(p)) for p in seg.corrected[:scans]])
    config = agent_config(config, log)
    sim = config.sim
    local = np.asarray(seg.local[: len(truth)], np.float64)
    if odometry == "drifting":
        local = drifting_odometry(truth, sim.odometry_alphas, config.run.seed)
    cap_m = min(sim.log_max_range_m, log.max_range_m or sim.log_max_range_m)
    first, step = float(log.angles_rad[0]), float(log.angles_rad[1] - log.angles_rad[0])
    slam = LocalSlam(config.agent)
    if front_end == "corrected":
        slam.matcher = CorrectedFrontEnd(truth)
    online = []
    t0 = time.process_time()
    for tick, (ranges, odom) in enumerate(zip(seg.ranges, local, strict=False)):
        beams = mapping_ranges(ranges, cap_m, log.no_return_code_m).astype(np.float32)
        pose = tuple(float(v) for v in odom)
        scan = Scan(name, tick, beams, first, step, cap_m, pose, sim.log_no_return_m)
        slam.update(scan, pose)
        online.append(slam.pose)
    cpu_s = time.process_time() - t0
    return LogRun(slam, np.asarray(online), truth, local, cpu_s)


def summarise(name: str, run: LogRun) -> dict:
    """One row of the table: the run's trajectory and edge errors."""
    slam, truth = run.slam, run.truth
    row: dict = {"log": name, "scans": len(truth), "matcher": slam.config.scan_matcher}
    row["cpu_s"] = round(run.cpu_s, 1)
    odometry = pose_errors(run.odometry, truth)  # what the estimate starts from
    row["ate_odometry_m"] = round(odometry["ate_rmse_m"], 3)
    row["ate_odometry_aligned_m"] = round(odometry["ate_aligned_rmse_m"], 3)
    online = pose_errors(run.online, truth)
    row["ate_online_m"] = round(online["ate_rmse_m"], 3)
    row["ate_online_aligned_m"] = round(online["ate_aligned_rmse_m"], 3)
    graph = slam.graph_trajectory()
    if len(graph) < 2:
        return row
    ticks = graph[:, 0].astype(int)
    nodes, at = graph[:, 1:], truth[ticks]
    errors = pose_errors(nodes, at)
    row["nodes"] = len(nodes)
    row["ate_graph_m"] = round(errors["ate_rmse_m"], 3)
    row["ate_graph_aligned_m"] = round(errors["ate_aligned_rmse_m"], 3)
    for length in ("1m", "10m"):
        rpe = errors[f"rpe_{length}"]
        if rpe is not None:
            row[f"rpe_{length}_m"] = round(rpe["translation_m"], 3)
            row[f"rpe_{length}_deg"] = round(rpe["rotation_deg"], 2)
    lc = slam.loop_closer
    steps = np.array([_edge_error(at, k, k + 1, z) for k, z in enumerate(lc.steps)])
    row["step_error_m_p50"] = round(float(np.median(steps[:, 0])), 3)
    row["step_error_m_p90"] = round(float(np.percentile(steps[:, 0], 90)), 3)
    row["step_error_deg_p50"] = round(float(np.median(steps[:, 1])), 2)
    loops = np.array([_edge_error(at, e.anchor, e.node, z) for e, z in lc.loops]).reshape(-1, 2)
    row["loop_candidates"] = lc.candidates_found
    row["loops_trusted"] = len(loops)
    row["loops_wrong"] = int(((loops[:, 0] > WRONG_LOOP_M) | (loops[:, 1] > WRONG_LOOP_DEG)).sum())
    if len(loops):
        row["loop_error_m_p50"] = round(float(np.median(loops[:, 0])), 3)
    return row


def _edge_error(truth: np.ndarray, a: int, b: int, z: Pose2) -> tuple[float, float]:
    """How far [m, deg] an edge's measured pose of node b in node a's frame is off the truth."""
    d = compose(invert(compose(invert(tuple(truth[a])), tuple(truth[b]))), z)
    return math.hypot(d[0], d[1]), abs(math.degrees(wrap_angle(d[2])))


def summary(rows: list[dict]) -> str:
    """One line over the logs: the median graph ATE, start frame and aligned, and how many
    logs end within MARK_M (a change's effect over all the logs, not one)."""
    parts = [f"{len(rows)} logs"]
    for key in ("ate_graph_m", "ate_graph_aligned_m"):
        values = [row[key] for row in rows if key in row]
        if values:
            within = sum(v <= MARK_M for v in values)
            parts.append(f"{key} median {np.median(values):.3f}, {within} within {MARK_M} m")
    return "; ".join(parts)


def _row(args: tuple[RunConfig, str, str, int | None, str]) -> dict:
    config, name, front_end, scans, odometry = args
    return summarise(name, run_log(config, name, front_end, scans, odometry))


def config_with(settings: list[str]) -> RunConfig:
    """The default run configuration with --set TABLE.KEY=VALUE changes; the agents match
    their scans unless agent.scan_matching says otherwise (as a replay with --poses odometry)."""
    return config_from_dict(with_settings({"agent": {"scan_matching": True}}, settings), "--set")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--logs", nargs="+", help="only these logs (folder names; default all)")
    p.add_argument("--jobs", type=int, default=2, help="logs run at once")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.add_argument("--front-end", choices=FRONT_ENDS, default="matched")
    p.add_argument("--scans", type=int, help="only each log's first so many scans")
    p.add_argument("--odometry", choices=ODOMETRIES, default="log")
    p.add_argument("--table", help="write the rows to experiments/results/slam_logs/TABLE")
    args = p.parse_args(argv)
    found = sorted(q.parent.name for q in (data_dir() / "laser").glob("*/*-corrected.log.gz"))
    names = args.logs or found
    unknown = sorted(set(names) - set(found))
    if unknown:
        raise SystemExit(f"no such logs: {', '.join(unknown)}")
    if args.jobs < 1 or (args.scans is not None and args.scans < 2):
        raise SystemExit("--jobs must be at least 1 and --scans at least 2")
    try:
        config = config_with(args.set)
    except ValueError as e:
        raise SystemExit(str(e)) from e
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        rows = list(
            pool.map(_row, [(config, n, args.front_end, args.scans, args.odometry) for n in names])
        )
    for row in rows:
        print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    print(summary(rows))
    if args.table:
        write_csv(RESULTS / args.table, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
