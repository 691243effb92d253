"""Writing a run's outputs: merged map (ROS + npz + picture), timeline and metrics.json."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.figures import MapPicture, caption_of, write_map_figure
from fleetmap.experiments.monitor import Monitor
from fleetmap.gridmap.cells import classify
from fleetmap.gridmap.grid import nonzero_box
from fleetmap.gridmap.mapio import load_npz, same_cells, write_ros_map
from fleetmap.gridmap.scoring import resample_to_truth
from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angles
from fleetmap.sim.motion import path_length
from fleetmap.sim.worlds import World
from fleetmap.transport.accounting import ZENOH_TCP_OVERHEAD_BYTES

COVERAGE_LEVELS = ("0.90", "0.95", "0.99")
# metrics.json fields that depend on the machine; everything else is fixed by config and seed.
WALL_CLOCK_KEYS = ("wall_time_s", "realtime_factor", "compute_s")


def write_outputs(
    out: Path,
    config: RunConfig,
    world: World,
    monitor: Monitor,
    T_world_global: Pose2,
    wall_s: float,
) -> dict:
    """Write map.yaml/.pgm/.png, timeline.csv and metrics.json; return the metrics."""
    nodes = out / "nodes"
    sim_facts = json.loads((nodes / "sim.json").read_text())
    merger_facts = json.loads((nodes / "merger.json").read_text())
    robots = list(config.run.robots)
    # An agent that died unplanned (killed, crashed) wrote no facts: its figures are None.
    agent_facts = {r: _agent_facts(nodes, r) for r in robots}
    reported = [r for r in robots if agent_facts[r] is not None]
    with np.load(nodes / "trajectories.npz") as z:
        trajectories = {r: z[r] for r in robots}

    m, _, (classes, i0, j0) = export_merged_map(out)
    res = float(m["resolution_m"])
    # The monitor's scorer already holds the truth's distance fields.
    quality = monitor.scorer.score_on_truth(
        resample_to_truth(classes, res, i0, j0, T_world_global, world.truth)
    )
    _write_timeline(out / "timeline.csv", monitor.rows)

    sim_time = float(sim_facts["sim_time_s"])
    distances = {r: path_length(trajectories[r]) for r in robots}
    errors = {
        r: trajectory_errors(nodes / f"{r}_trajectory.npy", trajectories[r], config.run.starts[k])
        for k, r in enumerate(robots)
    }
    metrics = {
        "schema": 1,
        "world": world.name,
        "robots": robots,
        "seed": config.run.seed,
        "sim_time_s": round(sim_time, 3),
        "max_sim_time_s": config.sim.max_sim_time_s,
        "wall_time_s": round(wall_s, 3),
        "realtime_factor": round(sim_time / wall_s, 3) if wall_s > 0 else None,
        "end_reason": sim_facts["end_reason"],
        "coverage": quality["coverage"],
        "time_to_coverage_s": {lv: monitor.time_to(float(lv)) for lv in COVERAGE_LEVELS},
        "map_quality": quality,
        "bytes_sent": {r: _fact(agent_facts[r], "bytes_sent") for r in robots},
        "bytes_sent_with_overhead": {
            r: agent_facts[r]
            and round(
                agent_facts[r]["bytes_sent"]
                + agent_facts[r]["messages_sent"] * ZENOH_TCP_OVERHEAD_BYTES
            )
            for r in robots
        },
        "bytes_received": {r: merger_facts["bytes_sent"].get(r, 0) for r in robots},
        # fleet payload bytes (both directions) per m^2 the merged map knows
        "bytes_per_m2_mapped": round(
            (
                sum(agent_facts[r]["bytes_sent"] for r in reported)
                + sum(merger_facts["bytes_sent"].values())
            )
            / max(float(np.count_nonzero(m["known"])) * res * res, 1e-9),
            3,
        ),
        "messages_sent": {r: _fact(agent_facts[r], "messages_sent") for r in robots},
        "messages_received": {r: merger_facts["messages_sent"].get(r, 0) for r in robots},
        "bytes_received_with_overhead": {
            r: round(
                merger_facts["bytes_sent"].get(r, 0)
                + merger_facts["messages_sent"].get(r, 0) * ZENOH_TCP_OVERHEAD_BYTES
            )
            for r in robots
        },
        "distance_m": {r: round(d, 3) for r, d in distances.items()},
        "distance_total_m": round(sum(distances.values()), 3),
        "idle_time_s": {
            r: idle_time_s(
                trajectories[r], config.sim.tick_s, sim_facts.get("out_of_run_ticks", {}).get(r, 0)
            )
            for r in robots
        },
        "overlap_ratio": merger_facts["overlap_ratio"],
        "goal_flips_deferred": merger_facts["flips_deferred"],
        "set_aside_lifts": merger_facts["set_aside_lifts"],
        # Invariants of exploration: seconds each robot held no goal while a frontier was
        # reachable for it, and frontier cells left on the merged map at the end (0 when a run
        # that ends "explored" truly explored its world), with how many of them no robot has
        # a path to (furniture outlines, or rooms behind a doorway the map closed).
        "idle_with_frontier_s": {
            r: round(merger_facts["idle_with_frontier_s"].get(r, 0.0), 3) for r in robots
        },
        "frontier_cells_at_end": merger_facts["frontier_cells_at_end"],
        "frontier_cells_unreachable_at_end": merger_facts["frontier_cells_unreachable_at_end"],
        # Robots whose agent went (run.faults), with the sim time the merger dropped them at.
        "robots_lost": {
            r: round(k * config.sim.tick_s, 3) for r, k in merger_facts["robots_lost"].items()
        },
        # How far each robot ended from its start (run.return_home brings them back).
        "distance_home_m": {
            r: round(math.dist(trajectories[r][-1][:2], config.run.starts[k][:2]), 3)
            for k, r in enumerate(robots)
        },
        # Robots that entered after the start (run.joins, a return after a crash or a freeze),
        # with the sim times they entered at.
        "robots_entered": {
            r: [round(k * config.sim.tick_s, 3) for k in ticks]
            for r, ticks in merger_facts.get("robots_entered", {}).items()
        },
        # Sim time exploration was paused (fleetmap pause / resume).
        "paused_s": merger_facts.get("paused_s", 0.0),
        # Robots whose agent ended without writing its facts (an unplanned crash).
        "robots_without_outputs": [r for r in robots if agent_facts[r] is None],
        # A merger that run.faults crashed, started again: when, and what it rebuilt its
        # layers from (cells and snapshot bytes per robot).
        "merger_restarts": merger_facts.get("restarts", []),
        "strategy": config.merger.strategy,
        "cell_model": config.run.cell_model,
        "encoding": config.run.encoding,
        "compute_s": {
            "assignment": round(merger_facts["assign_compute_s"], 3),
            "cpu": {
                "sim": round(sim_facts.get("cpu_s", 0.0), 3),
                "merger": round(merger_facts["cpu_s"], 3),
                **{r: agent_facts[r] and round(agent_facts[r]["cpu_s"], 3) for r in robots},
            },
        },
        "trajectory_ate_rmse_m": {r: e and e["ate_rmse_m"] for r, e in errors.items()},
        # ATE and relative pose errors over RPE_PATH_M of path, per robot.
        "trajectory_errors": errors,
        "collisions": sim_facts["collisions"],
        "global_frame_in_world": list(T_world_global),
        "true_start_poses": {r: list(s) for r, s in zip(robots, config.run.starts, strict=True)},
        "known_starts": config.run.known_starts,
        "alignment": _alignment_errors(m["alignments"], config, T_world_global, merger_facts),
        "merges_accepted": len(merger_facts["merges"]),
        "merges_rejected": merger_facts["merges_rejected"],
        # Every accepted merge counts, an undone one too; merges_wrong_kept: those in force at
        # the end.
        "merges_wrong": _wrong_merges(merger_facts["merges"], config),
        "merges_undone": sum("undone_at_s" in m for m in merger_facts["merges"]),
        "merges_wrong_kept": _wrong_merges(
            [m for m in merger_facts["merges"] if "undone_at_s" not in m], config
        ),
        "joint_graph": merger_facts.get("joint_graph"),
        "bad_messages": {
            "sim": sim_facts["bad_messages"],
            "merger": merger_facts["bad_messages"],
            **{r: _fact(agent_facts[r], "bad_messages") for r in robots},
        },
        "ticks": sim_facts["ticks"],
        "link": link_metrics(config, sim_facts, merger_facts, agent_facts),
        "layers_exact": layers_exact(out, robots, config.agent.value_step),
        "staleness_s": staleness(monitor.rows, robots),
    }
    write_link_timeline(out / "link_timeline.csv", merger_facts, agent_facts, robots)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    picture = MapPicture(classes, res, i0, j0, trajectories, T_world_global, caption_of(metrics))
    write_map_figure(out / "map.png", picture)
    return metrics


def _agent_facts(nodes: Path, robot: str) -> dict | None:
    path = nodes / f"{robot}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _fact(facts: dict | None, key: str):
    return None if facts is None else facts[key]


def link_metrics(config: RunConfig, sim_facts: dict, merger_facts: dict, agent_facts: dict) -> dict:
    """Per robot and direction what went on the link (payload + overhead, messages, losses,
    the busiest second), seconds over the cap, time out of reach and the end-of-run drain."""
    link = config.link
    cap = link.cap()
    robots = list(config.run.robots)
    ticks = max(
        1, sim_facts["ticks"] + round(sim_facts.get("drain_time_s", 0.0) / config.sim.tick_s)
    )

    def side(facts: dict) -> dict:
        per_second = facts["bytes_by_second"].values()
        return {
            "bytes_with_overhead": round(sum(per_second)),
            "messages": facts["sent_messages"],
            "lost": facts["lost_messages"] + facts["lost_in_air"],
            "max_second_bytes": facts["max_second_bytes"],
            "seconds_over_cap": sum(b > cap + 1e-6 for b in per_second) if cap else 0,
        }

    up = {r: agent_facts[r] and side(agent_facts[r]["uplink"]) for r in robots}
    down = {r: side(merger_facts["downlink"][r]) for r in robots}
    unreachable = sim_facts.get("unreachable_ticks", {})
    return {
        "cap_bytes_per_s": link.cap_bytes_per_s,
        "loss": link.loss,
        "latency_s": link.latency_s,
        "range_m": link.range_m,
        "line_of_sight": link.line_of_sight,
        "up": up,
        "down": down,
        "seconds_over_cap": sum(v["seconds_over_cap"] for v in [*up.values(), *down.values()] if v),
        "unreachable_fraction": {r: round(unreachable.get(r, 0) / ticks, 6) for r in robots},
        "drain_time_s": sim_facts.get("drain_time_s", 0.0),
        "drained": sim_facts.get("drained", False),
        "pending_cells_at_end": {r: _fact(agent_facts[r], "pending_cells") for r in robots},
    }


def layers_exact(out: Path, robots: list[str], value_step: int = 1) -> dict:
    """Per robot whether the merger's layer equals the robot's final grid bit for bit (known
    flags and values), how many cells differ and by how much at most; with quantized deltas
    also whether it equals the grid as quantized (what a lossy wire can promise)."""
    layers = out / "nodes" / "layers.npz"
    result = {}
    for r in robots:
        grid = out / "robots" / f"{r}_cells.npz"
        if not grid.exists():  # an agent that died unplanned saved no grid
            result[r] = {"equal": None, "cells_differing": None, "max_abs_error": None}
            continue
        same = same_cells(grid, r, layers, r)
        result[r] = {
            "equal": same["equal"],
            "cells_differing": same["cells_differing"],
            "max_abs_error": same["max_abs_error"],
        }
        if value_step > 1:
            result[r]["equal_quantized"] = same_cells(grid, r, layers, r, value_step)["equal"]
    return result


def staleness(rows: list[dict], robots: list[str]) -> dict:
    """Age [s] of the newest data the merger held of each robot, median and max over the
    timeline (per second in timeline.csv)."""
    out = {}
    for r in robots:
        ages = [row[f"age:{r}"] for row in rows if row.get(f"age:{r}") is not None]
        out[r] = (
            {"median": round(float(np.median(ages)), 3), "max": round(max(ages), 3)}
            if ages
            else {"median": None, "max": None}
        )
    return out


def write_link_timeline(
    path: Path, merger_facts: dict, agent_facts: dict, robots: list[str]
) -> None:
    """Bytes (payload + overhead) per sim second per robot and direction."""
    up = {r: agent_facts[r]["uplink"]["bytes_by_second"] if agent_facts[r] else {} for r in robots}
    down = {r: merger_facts["downlink"][r]["bytes_by_second"] for r in robots}
    seconds = sorted({int(s) for d in [*up.values(), *down.values()] for s in d})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", *[f"up:{r}" for r in robots], *[f"down:{r}" for r in robots]])
        for s in seconds:
            w.writerow(
                [
                    s,
                    *[up[r].get(str(s), 0) for r in robots],
                    *[down[r].get(str(s), 0) for r in robots],
                ]
            )


def idle_time_s(trajectory: np.ndarray, tick_s: float, out_of_run_ticks: int = 0) -> float:
    """Sim time [s] a robot stood still (moved < 1 mm and turned < 1 mrad in a tick) while in
    the run: out of it (yet to join, or dropped) its body stands, and those ticks do not
    count."""
    if len(trajectory) < 2:
        return 0.0
    step = np.diff(trajectory, axis=0)
    turn = np.abs(wrap_angles(step[:, 2]))
    still = (np.hypot(step[:, 0], step[:, 1]) < 1e-3) & (turn < 1e-3)
    return round(max(0.0, float(still.sum()) - out_of_run_ticks) * tick_s, 3)


def export_merged_map(out: Path) -> tuple[dict, tuple, tuple]:
    """Read the merger's OUT/map.npz and write it as OUT/map.yaml (cut to its known cells).

    Returns (npz fields, (classes, i0, j0) of the whole window, the same cut to known cells).
    """
    m = load_npz(out / "map.npz")
    res = float(m["resolution_m"])
    i0, j0 = int(m["i0"]), int(m["j0"])
    classes = classify(m["logodds"], m["known"])
    cropped = crop_to_known(classes, m["known"], i0, j0)
    write_ros_map(out / "map.yaml", cropped[0], res, (cropped[1] * res, cropped[2] * res))
    return m, (classes, i0, j0), cropped


def crop_to_known(
    classes: np.ndarray, known: np.ndarray, i0: int, j0: int, margin: int = 10
) -> tuple[np.ndarray, int, int]:
    """The class map cut to its known cells plus a margin; only unknown cells are dropped."""
    box = nonzero_box(known)
    if box is None:
        return classes, i0, j0
    r0, c0 = max(box[0] - margin, 0), max(box[2] - margin, 0)
    return classes[r0 : box[1] + margin, c0 : box[3] + margin], i0 + c0, j0 + r0


def _alignment_errors(
    alignments: dict, config: RunConfig, T_world_global: Pose2, merger_facts: dict
) -> dict:
    """Error of each T_global_r against ground truth at the robot's start pose (the merger's
    start alignment: with the joint graph, its frame as its first submap is placed)."""
    out = {}
    first = merger_facts.get("first_merge_s", {})
    starts = merger_facts.get("start_alignments", {})
    alignments = {r: tuple(starts.get(r, T)) for r, T in alignments.items()}
    for k, (r, start) in enumerate(zip(config.run.robots, config.run.starts, strict=True)):
        if r not in alignments:
            out[r] = {"merged_at_s": None, "error_m": None, "error_rad": None}
            continue
        true_T = compose(invert(T_world_global), tuple(start))
        err = compose(invert(true_T), alignments[r])
        merged_at = 0.0 if config.run.known_starts or k == 0 else first.get(r)
        out[r] = {
            "merged_at_s": merged_at,
            "error_m": round(math.hypot(err[0], err[1]), 6),
            "error_rad": round(abs(err[2]), 6),
        }
    return out


def _wrong_merges(merges: list[dict], config: RunConfig) -> int:
    """Accepted merges more than 0.5 m or 5 deg off the true relative pose of the two anchors."""
    starts = dict(zip(config.run.robots, config.run.starts, strict=True))
    wrong = 0
    for m in merges:
        truth = compose(invert(tuple(starts[m["target"]])), tuple(starts[m["source"]]))
        err = compose(invert(truth), tuple(m["T"]))
        wrong += int(math.hypot(err[0], err[1]) > 0.5 or abs(err[2]) > math.radians(5.0))
    return wrong


RPE_PATH_M = (1.0, 10.0)  # path lengths of the relative pose errors


def _estimate_and_truth(
    estimate_file: Path, true_world: np.ndarray, start: list
) -> tuple[np.ndarray, np.ndarray] | None:
    """The robot's own pose estimates (N, 3) and its true poses in its start frame (N, 3).

    The estimate of tick k is the pose the robot used for the scan at tick k, i.e. the true
    pose before the move of tick k: row k of the sim's trajectory.
    """
    if not estimate_file.exists():
        return None
    est = np.load(estimate_file)
    if est.size == 0:
        return None
    T = invert(tuple(start))
    ticks = est[:, 0].astype(int)
    ticks = ticks[ticks < len(true_world)]
    true_local = np.array([compose(T, tuple(true_world[k])) for k in ticks])
    return est[: len(ticks), 1:4], true_local


def trajectory_errors(estimate_file: Path, true_world: np.ndarray, start: list) -> dict | None:
    """ATE and relative pose errors (pose_errors) of a robot's estimates against the truth,
    in its start frame; None without estimates."""
    pair = _estimate_and_truth(estimate_file, true_world, start)
    if pair is None:
        return None
    return pose_errors(*pair)


def pose_errors(est: np.ndarray, true: np.ndarray) -> dict:
    """ATE (RMSE [m]) and relative pose errors of estimated poses (n, 3: x, y [m], yaw [rad])
    against the true ones, row by row, both in one frame.

    ATE twice: as given (in a robot's start frame, where the estimate and the truth start at
    the same pose), and after the rigid motion that fits the estimate best onto the truth
    (aligned_rmse_m), the ATE of the TUM benchmark and of evo's --align. A heading error in the
    first metres turns the whole start-frame trajectory and counts there at every pose.

    RPE over d metres of path: for every pose i and the first pose j at least d further along
    the true path, the error of the estimated motion i -> j against the true one; the mean of
    its translation [m] and of its rotation [deg] over all i (the segment-based relative error
    of odometry benchmarks, which Kummerle et al. 2009 average over pose pairs too)."""
    out: dict = {
        "ate_rmse_m": round(_rmse_m(est[:, :2] - true[:, :2]), 6),
        "ate_aligned_rmse_m": round(aligned_rmse_m(est[:, :2], true[:, :2]), 6),
    }
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(true[:, :2], axis=0).T))])
    for length in RPE_PATH_M:
        j = np.searchsorted(travelled, travelled + length - 1e-9)  # sums of steps round
        i = np.flatnonzero(j < len(true))
        key = f"rpe_{length:g}m"
        if i.size == 0:
            out[key] = None
            continue
        true_rel, est_rel = _relative(true, i, j[i]), _relative(est, i, j[i])
        # inv(true_rel) o est_rel: its translation is est_rel's less true_rel's, rotated.
        trans = np.hypot(est_rel[:, 0] - true_rel[:, 0], est_rel[:, 1] - true_rel[:, 1])
        rot = np.abs((est_rel[:, 2] - true_rel[:, 2] + np.pi) % (2 * np.pi) - np.pi)
        out[key] = {
            "translation_m": round(float(trans.mean()), 6),
            "rotation_deg": round(math.degrees(float(rot.mean())), 6),
            "pairs": int(i.size),
        }
    return out


def aligned_rmse_m(est_xy: np.ndarray, true_xy: np.ndarray) -> float:
    """RMSE [m] of est_xy (n, 2) against true_xy after the rotation and translation that
    minimise it (Horn's closed form: the SVD of the centred points' cross-covariance)."""
    if est_xy.shape != true_xy.shape or est_xy.ndim != 2 or est_xy.shape[1] != 2:
        raise ValueError(f"aligned RMSE of {est_xy.shape} against {true_xy.shape} positions")
    if len(est_xy) == 0:
        raise ValueError("aligned RMSE of no positions")
    a = est_xy - est_xy.mean(axis=0)
    b = true_xy - true_xy.mean(axis=0)
    u, _, vt = np.linalg.svd(b.T @ a)
    flip = np.diag([1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])  # a rotation, not a mirror
    return _rmse_m(a @ (u @ flip @ vt).T - b)


def _rmse_m(offsets_xy: np.ndarray) -> float:
    """Root mean square length [m] of (n, 2) position offsets."""
    return float(np.sqrt(np.mean(np.sum(offsets_xy * offsets_xy, axis=1))))


def _relative(poses: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """inv(poses[a]) o poses[b], row by row: (n, 3) x, y [m], yaw [rad]."""
    c, s = np.cos(poses[a, 2]), np.sin(poses[a, 2])
    dx, dy = poses[b, 0] - poses[a, 0], poses[b, 1] - poses[a, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, poses[b, 2] - poses[a, 2]], axis=1)


def _write_timeline(path: Path, rows: list[dict]) -> None:
    fields = [
        "t_s",
        "coverage",
        "occ_precision",
        "wall_recall",
        "false_free",
        "bytes_up",
        "bytes_down",
        "states",
    ]
    fields += sorted(
        {k for r in rows for k in r if k.startswith(("up:", "age:"))},
        key=lambda k: (k.split(":")[1], k),
    )
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        last = None
        for row in rows:  # one row per sim second (the map stream's period)
            if last is None or math.floor(row["t_s"]) != math.floor(last["t_s"]):
                w.writerow(row)
            last = row
