"""`fleetmap replay`: a real log split into N robots, or a ROS 2 bag's robots, that map through
the same agents, transport and merger (unknown starts), compared with the reference map built
from the whole log with its corrected poses (a bag's ground truth; a bag without one is
replayed with its odometry and has no reference to score against)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from fleetmap.agents.config import matcher_for_step
from fleetmap.experiments.config import RunConfig, write_config
from fleetmap.experiments.figures import MapPicture, write_map_figure
from fleetmap.experiments.monitor import MapMirror
from fleetmap.experiments.orchestrator import RunResult, run_nodes, with_run_secret
from fleetmap.experiments.outputs import export_merged_map, trajectory_errors
from fleetmap.experiments.recorder import Recorder, check_mode
from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.scoring import TruthRaster
from fleetmap.gridmap.transform import Pose2, compose, invert
from fleetmap.gridmap.warp import warp_box
from fleetmap.sim.carmen import mapping_ranges
from fleetmap.sim.log_player import LaserLog, load_laser_log
from fleetmap.transport.bus import free_tcp_port


def replay(
    config: RunConfig,
    log_path: Path,
    n_robots: int | None,
    poses: str,
    progress: bool = False,
    scan_matching: bool | None = None,
    rerun: str = "off",
) -> RunResult:
    """Replay log_path (a CARMEN log split into n_robots, 3 when None; or a ROS 2 bag, a robot
    per scan topic) with poses "corrected", "odometry" or "drifting" (odometry that drifts along
    the corrected poses: sim.log_player.load_laser_log, with sim.odometry_alphas and
    run.seed); outputs in out_dir.
    progress: a line with the sim time, against the end (the longest segment and the drain).
    scan_matching: whether the agents match their scans; None: with odometry poses only (the
    log's or drifting).
    agent.matcher "auto" becomes the matcher for the log's median step between scans.
    rerun: "save" records the replay to OUT/recording.rrd; "spawn", "connect [ADDRESS]" and
    "serve" stream it to a viewer (experiments.recorder)."""
    check_mode(rerun)
    log = load_laser_log(log_path, n_robots, poses, config.sim.odometry_alphas, config.run.seed)
    segments = log.segments
    robots = [f"r{k}" for k in range(len(segments))]
    port = free_tcp_port()
    config = config.replace(
        run={
            "robots": robots,
            "known_starts": False,
            "hub": f"tcp/127.0.0.1:{port}",
            "run_id": f"replay-{port}",
            "starts": [list(s.start) for s in segments],
        },
        sim={"log": str(log_path), "log_poses": poses},
        agent={
            "scan_matching": poses != "corrected" if scan_matching is None else scan_matching,
            "matcher": matcher_for_step(config.agent.matcher, log.median_step_m()),
        },
        # Segments of one robot's log drive at other times: none can see another, and a
        # merge must not be held against their sightings (merger.sightings).
        merger={} if log.simultaneous else {"sighting_range_m": 0.0},
    )
    if poses == "corrected" and config.agent.closes_loops:
        raise ValueError(
            "agent.loop_closure corrects odometry, and --poses corrected has "
            "none to correct: set agent.loop_closure = false or use --poses "
            "odometry or drifting"
        )
    out = Path(config.run.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    config = with_run_secret(config, out)
    write_config(config, out / "config.toml")
    T_log_global = segments[0].start  # the global frame is robot 0's start frame
    recorder = None if rerun == "off" else _recorder(rerun, out, config, log, T_log_global)
    try:
        t0 = time.monotonic()
        end_s = max(len(s.ranges) for s in segments) * config.sim.tick_s + config.sim.log_drain_s
        run_nodes(config, out / "config.toml", out, None, progress, end_s, recorder)
        wall_s = time.monotonic() - t0
        metrics = _write_outputs(out, config, log, segments, poses, wall_s, log_path)
        if recorder is not None:
            recorder.finish(out, T_log_global, config.sim.tick_s, known_starts=False)
            recorder = None
    finally:
        if recorder is not None:  # the replay failed: keep what was recorded
            recorder.close()
    return RunResult(out, metrics)


def _recorder(
    mode: str, out: Path, config: RunConfig, log: LaserLog, T_log_global: tuple
) -> Recorder:
    """A recording in the log's frame over the reference map (the whole log at its corrected
    poses; at its odometry for a bag without ground truth), with the merged map mirrored onto
    it every sim second."""
    ref = reference_map(
        log, config.sim.log_max_range_m, (0.0, 0.0, 0.0), config.sim.log_no_return_m
    )
    classes = classify(ref["value"], ref["known"])
    raster = TruthRaster(classes == OCCUPIED, ref.spec.resolution_m, ref.i0, ref.j0)
    mirror = MapMirror(config.merger.resolution_m, raster, T_log_global)
    return Recorder(
        mode,
        out,
        raster,
        config.run.run_id,
        config.sim.robot_radius_m,
        background=classes,
        mirror=mirror,
    )


def reference_map(log: LaserLog, cap_m: float, T_frame_log: tuple, no_return_m: float) -> tuple:
    """The whole log integrated with its corrected poses, in frame T_frame_log; beams treated
    as the robots' (mapping_ranges; no-returns clear no_return_m, sim.log_no_return_m in a
    replay)."""
    grid = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    for seg in log.segments:
        poses = [compose(T_frame_log, pose) for pose in seg.corrected]
        integrate_scans(grid, integ, log, poses, seg.ranges, cap_m, no_return_m)
    return grid


def integrate_scans(
    grid: Grid,
    integ: ScanIntegrator,
    log: LaserLog,
    poses: list,
    ranges: list[np.ndarray],
    cap_m: float,
    no_return_m: float,
) -> None:
    """The log's scans (ranges, beams treated as the robots': mapping_ranges) at poses in
    grid's frame, capped at cap_m and the sensor's range."""
    cap_m = min(cap_m, log.max_range_m or cap_m)
    for pose, r in zip(poses, ranges, strict=True):
        r = mapping_ranges(r, cap_m, log.no_return_code_m)
        integ.integrate(grid, *pose, r, log.angles_rad, cap_m, no_return_m)


def segment_overlaps(log: LaserLog, cap_m: float, no_return_m: float) -> list[list[float]]:
    """overlaps[k][m]: the share of segment k's map's known cells that segment m's map also
    knows, both built with the corrected poses (what a merge of the two has to go on); 0 on
    the diagonal."""
    grids = []
    for seg in log.segments:
        grid = robot_grid(GridSpec(0.05))
        integrate_scans(grid, ScanIntegrator(), log, seg.corrected, seg.ranges, cap_m, no_return_m)
        grids.append(grid)
    i0, j0 = min(g.i0 for g in grids), min(g.j0 for g in grids)
    i1 = max(g.i0 + g.shape[1] for g in grids)
    j1 = max(g.j0 + g.shape[0] for g in grids)
    known = []
    for g in grids:  # on one window of the log frame's lattice
        mask = np.zeros((j1 - j0, i1 - i0), bool)
        h, w = g.shape
        mask[g.j0 - j0 : g.j0 - j0 + h, g.i0 - i0 : g.i0 - i0 + w] = (
            classify(g["value"], g["known"]) != 0
        )
        known.append(mask)
    counts = [max(1, int(a.sum())) for a in known]
    return [
        [0.0 if m == k else float((a & b).sum()) / counts[k] for m, b in enumerate(known)]
        for k, a in enumerate(known)
    ]


def agreement(merged_cls: np.ndarray, ref_cls: np.ndarray) -> dict:
    """Occupied agreement (merged occupied with a reference occupied cell within 1 cell), free
    agreement (merged free where the reference is free, of merged free the reference knows) and
    the share of the reference's known cells the merged map knows."""
    from scipy import ndimage

    ref_known = ref_cls != 0
    ref_occ_near = ndimage.binary_dilation(ref_cls == OCCUPIED, np.ones((3, 3), bool))
    m_occ = (merged_cls == OCCUPIED) & ref_known
    m_free = (merged_cls == FREE) & ref_known
    return {
        "occupied_agreement": float((m_occ & ref_occ_near).sum() / max(1, m_occ.sum())),
        "free_agreement": float((m_free & (ref_cls == FREE)).sum() / max(1, m_free.sum())),
        "reference_covered": float(((merged_cls != 0) & ref_known).sum() / max(1, ref_known.sum())),
    }


def _write_outputs(
    out: Path,
    config: RunConfig,
    log: LaserLog,
    segments,
    poses: str,
    wall_s: float,
    log_path: Path,
) -> dict:
    nodes = out / "nodes"
    sim_facts = json.loads((nodes / "sim.json").read_text())
    merger_facts = json.loads((nodes / "merger.json").read_text())
    robots = list(config.run.robots)
    m, (merged, i0, j0), _ = export_merged_map(out)
    res = float(m["resolution_m"])
    T_global_log = invert(segments[0].start)  # the global frame is robot 0's start frame
    with np.load(nodes / "trajectories.npz") as z:
        paths = {r: np.array([compose(T_global_log, tuple(p)) for p in z[r]]) for r in robots}
    caption = f"replay of {log_path.name} · {len(robots)} robots · {poses} poses"
    write_map_figure(out / "map.png", MapPicture(merged, res, i0, j0, paths, caption=caption))
    if log.has_reference:
        agree = _reference_scores(log, config, merged, i0, j0, T_global_log)
        with np.load(nodes / "trajectories.npz") as z:  # the corrected poses, in the log frame
            trajectory, graph = (
                {
                    r: trajectory_errors(nodes / f"{r}_{name}.npy", z[r], list(segments[k].start))
                    for k, r in enumerate(robots)
                }
                for name in ("trajectory", "graph")
            )
        cap_m, no_return_m = config.sim.log_max_range_m, config.sim.log_no_return_m
        overlaps = segment_overlaps(log, cap_m, no_return_m)
    else:  # odometry poses only: nothing to score against
        agree = dict.fromkeys(("occupied_agreement", "free_agreement", "reference_covered"))
        trajectory = graph = dict.fromkeys(robots)
        overlaps = None
    segs = {}
    first = merger_facts.get("first_merge_s", {})
    # Each segment's start as the merger places it (with the joint graph: its first submap's).
    starts = merger_facts.get("start_alignments", {})
    placed = _placements(merger_facts, robots, starts)
    for k, r in enumerate(robots):
        T_est = tuple(starts[r]) if r in starts else m["alignments"].get(r)
        error = None
        if T_est is not None and log.has_reference:
            error = _pose_error(compose(T_global_log, segments[k].start), T_est)
        segs[r] = {
            "merged_at_s": None if T_est is None else (0.0 if k == 0 else first.get(r)),
            "error_m": None if error is None else error[0],
            "error_deg": None if error is None else error[1],
            "overlap": None if overlaps is None else round(max(overlaps[k]), 4),
            "pairs": _segment_pairs(k, robots, segments, placed, overlaps),
            "trajectory": trajectory[r],
            "graph_trajectory": graph[r],
        }
    metrics = {
        "schema": 1,
        "log": str(log_path),
        "poses": poses,
        # The scan matcher the agents used (None: they did not match their scans).
        "matcher": config.agent.scan_matcher if config.agent.scan_matching else None,
        "robots": robots,
        "scans": sum(len(seg.ranges) for seg in segments),
        "has_reference": log.has_reference,
        "sim_time_s": sim_facts["sim_time_s"],
        "wall_time_s": round(wall_s, 3),
        "end_reason": sim_facts["end_reason"],
        "segments": segs,
        **agree,
        "all_merged": all(s["merged_at_s"] is not None for s in segs.values()),
        "merges_rejected": merger_facts["merges_rejected"],
        "merges_rejected_by": merger_facts.get("merges_rejected_by", {}),
        "bytes_sent": {
            r: json.loads((nodes / f"{r}.json").read_text())["bytes_sent"] for r in robots
        },
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _placements(
    merger_facts: dict, robots: list[str], starts: dict
) -> dict[str, tuple[str, Pose2]]:
    """Each robot's cluster (by its anchor) and its start in the anchor's frame; from a merger
    that reports only its main cluster, robots outside it are alone."""
    clusters = merger_facts.get("cluster_start_alignments") or {robots[0]: starts}
    placed = {r: (r, (0.0, 0.0, 0.0)) for r in robots}
    for anchor, members in clusters.items():
        placed.update({r: (anchor, tuple(T)) for r, T in members.items()})
    return placed


def _pose_error(truth: Pose2, estimate: Pose2) -> tuple[float, float]:
    """(translation [m], |rotation| [deg]) of estimate off truth, rounded."""
    err = compose(invert(truth), estimate)
    return round(math.hypot(err[0], err[1]), 4), round(math.degrees(abs(err[2])), 4)


def _segment_pairs(
    k: int,
    robots: list[str],
    segments,
    placed: dict[str, tuple[str, Pose2]],
    overlaps: list[list[float]] | None,
) -> dict[str, dict]:
    """Segment k against each other segment: how much of k's map the other's knows, whether
    the merger holds the two in one cluster, and then how far their relative start pose is off
    the corrected poses' (None without a reference)."""
    pairs = {}
    for m, other in enumerate(robots):
        if m == k:
            continue
        (anchor_a, T_a), (anchor_b, T_b) = placed[robots[k]], placed[other]
        together = anchor_a == anchor_b
        error = None
        if together and overlaps is not None:
            truth = compose(invert(segments[k].start), segments[m].start)
            error = _pose_error(truth, compose(invert(T_a), T_b))
        pairs[other] = {
            "overlap": None if overlaps is None else round(overlaps[k][m], 4),
            "merged": together,
            "error_m": None if error is None else error[0],
            "error_deg": None if error is None else error[1],
        }
    return pairs


def _reference_scores(
    log: LaserLog, config: RunConfig, merged: np.ndarray, i0: int, j0: int, T_global_log: tuple
) -> dict:
    """The merged map's agreement with the reference map, sampled on its window."""
    ref = reference_map(log, config.sim.log_max_range_m, T_global_log, config.sim.log_no_return_m)
    h, w = merged.shape
    lo, kn = np.zeros((h, w), np.int16), np.zeros((h, w), np.uint8)
    warp_box(ref, (0.0, 0.0, 0.0), lo, kn, i0, j0, (0, h), (0, w))
    ref_cls = classify(lo, kn)
    # Reference cells outside the merged window are known cells the merged map lacks.
    ref_known_total = int((classify(ref["value"], ref["known"]) != 0).sum())
    agree = agreement(merged, ref_cls)
    agree["reference_covered"] = float(
        ((merged != 0) & (ref_cls != 0)).sum() / max(1, ref_known_total)
    )
    return agree
