"""Pose graph solvers on a real log's graph: gtsam's Levenberg-Marquardt (what fleetmap uses,
gridmap.pose_graph) and iSAM2 against scipy's least_squares, into
experiments/results/pose_graph.

The graph is the one agents.loop_closure builds over a whole CARMEN log replayed on raw
odometry with the recent-scans matcher (as `fleetmap replay --poses odometry` does), its loop
edges the trusted (pairwise consistent) ones at the end. Each solver starts from the chain of
matched steps; CPU times are medians of 5 solves.

    python -m fleetmap.experiments.studies.pose_graph_solvers [--log intel]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fleetmap.agents.loop_closure import LoopCloser
from fleetmap.agents.scan_matching import RecentScansMatcher
from fleetmap.experiments.data import data_dir
from fleetmap.gridmap.pose_graph import optimise_pose_graph
from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle, wrap_angles
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.log_player import LogPlayer, carmen_laser_log

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

RESULTS = Path(__file__).resolve().parent.parent / "results" / "pose_graph"
LOGS = {
    "intel": "intel/intel-corrected.log.gz",
    "aces": "aces/aces-corrected.log.gz",
    "freiburg-079": "freiburg-079/freiburg-079-corrected.log.gz",
}


def build_graph(log_name: str) -> tuple[LoopCloser, np.ndarray]:
    """The loop closer after the whole log, and the corrected poses of its nodes."""
    log = read_carmen(data_dir() / "laser" / LOGS[log_name])
    player = LogPlayer(carmen_laser_log(log, 1, "odometry"), 30.0)
    seg = player.segments[0]
    origin = invert(seg.corrected[0])
    truth = np.array([compose(origin, p) for p in seg.corrected])
    lc = replay_segment(player, 0)
    return lc, truth[lc.node_scans]


def replay_segment(player: LogPlayer, segment: int, close_loops: bool = True) -> LoopCloser:
    """One segment's scans from raw odometry, matched scan by scan against the recent scans
    (as replay does), into a loop closer; after each loop closure the matcher takes the
    corrected poses. Without close_loops every matched pose is kept as a node and no loop is
    searched (the open-loop baseline)."""
    seg = player.segments[segment]
    matcher, lc = RecentScansMatcher(), LoopCloser(player.angles, 0.05)
    pose, last = (0.0, 0.0, 0.0), seg.local[0]
    for k in range(len(seg.ranges)):
        ranges, odo = player.at(segment, k)
        ranges = ranges.astype(np.float64)
        pose = compose(pose, compose(invert(last), odo))
        last = odo
        pose, _ = matcher.match(pose, ranges, player.angles, 30.0, 0.0)
        if not close_loops:
            lc.poses.append(pose)
            lc.node_scans.append(k)
        elif lc.add(pose, ranges):
            pose = lc.poses[-1]
            matcher.rebuild(lc.poses, lc.ranges, player.angles, 30.0, 0.0)
    return lc


def edges_of(lc: LoopCloser) -> tuple[np.ndarray, ...]:
    c, n = lc.config, len(lc.poses)
    ei = np.array(list(range(n - 1)) + [e.anchor for e, _ in lc.loops])
    ej = np.array(list(range(1, n)) + [e.node for e, _ in lc.loops])
    z = np.array(lc._steps + [p for _, p in lc.loops])
    w_xy = np.array([1 / c.step_sigma_m] * (n - 1) + [1 / c.loop_sigma_m] * len(lc.loops))
    w_th = np.array([1 / c.step_sigma_rad] * (n - 1) + [1 / c.loop_sigma_rad] * len(lc.loops))
    return ei, ej, z, w_xy, w_th


def isam2_incremental(lc: LoopCloser) -> tuple[list[Pose2], float]:
    """iSAM2 fed node by node (each loop edge when its node comes): final poses and CPU [s]."""
    import gtsam

    c, n = lc.config, len(lc.poses)
    at_node: dict[int, list] = {}
    for e, z in lc.loops:
        at_node.setdefault(e.node, []).append((e.anchor, z))
    step = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([c.step_sigma_m, c.step_sigma_m, c.step_sigma_rad])
    )
    loop = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(c.huber_sigmas),
        gtsam.noiseModel.Diagonal.Sigmas(
            np.array([c.loop_sigma_m, c.loop_sigma_m, c.loop_sigma_rad])
        ),
    )
    chain = lc._chain
    t0 = time.process_time()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, guess = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose2(0, gtsam.Pose2(*chain[0]), gtsam.noiseModel.Constrained.All(3))
    )
    guess.insert(0, gtsam.Pose2(*chain[0]))
    isam.update(graph, guess)
    last = isam.calculateEstimate().atPose2(0)
    for k in range(1, n):
        graph, guess = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(*lc._steps[k - 1]), step))
        guess.insert(k, last.compose(gtsam.Pose2(*lc._steps[k - 1])))
        for a, z in at_node.get(k, []):
            graph.add(gtsam.BetweenFactorPose2(a, k, gtsam.Pose2(*z), loop))
        isam.update(graph, guess)
        last = isam.calculateEstimate().atPose2(k)
    fit = isam.calculateEstimate()
    cpu = time.process_time() - t0
    return [(fit.atPose2(k).x(), fit.atPose2(k).y(), fit.atPose2(k).theta()) for k in range(n)], cpu


def rmse_m(poses: list[Pose2], truth: np.ndarray) -> float:
    p = np.asarray(poses)
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - truth[:, :2]) ** 2, axis=1))))


def median_cpu(solve, reps: int = 5) -> tuple[list[Pose2], float]:
    times, out = [], None
    for _ in range(reps):
        t0 = time.process_time()
        out = solve()
        times.append(time.process_time() - t0)
    return out, float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--log", choices=sorted(LOGS), default="intel")
    args = p.parse_args(argv)
    lc, truth = build_graph(args.log)
    c, chain = lc.config, list(lc._chain)
    edges = edges_of(lc)
    gtsam_fit, gtsam_s = median_cpu(
        lambda: optimise_pose_graph(chain, *edges, c.huber_sigmas, c.max_iterations)
    )
    scipy_fit, scipy_s = median_cpu(lambda: scipy_least_squares(chain, *edges, c.huber_sigmas, 200))
    isam_fit, isam_s = isam2_incremental(lc)
    row = {
        "log": args.log,
        "nodes": len(lc.poses),
        "loop_edges": len(lc.loops),
        "loop_candidates": lc.candidates_found,
        "chain_rmse_m": round(rmse_m(chain, truth), 3),
        "gtsam_lm": {
            "rmse_m": round(rmse_m(gtsam_fit, truth), 3),
            "cpu_ms_per_solve": round(gtsam_s * 1000, 1),
        },
        "scipy_least_squares": {
            "rmse_m": round(rmse_m(scipy_fit, truth), 3),
            "cpu_ms_per_solve": round(scipy_s * 1000, 1),
        },
        "gtsam_isam2_incremental": {
            "rmse_m": round(rmse_m(isam_fit, truth), 3),
            "cpu_ms_whole_log": round(isam_s * 1000, 1),
        },
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.log}.json").write_text(json.dumps(row, indent=2) + "\n")
    print(json.dumps(row, indent=2))
    return 0


def scipy_least_squares(
    poses: list[Pose2],
    ei: np.ndarray,
    ej: np.ndarray,
    z: np.ndarray,
    w_xy: np.ndarray,
    w_th: np.ndarray,
    huber_sigmas: float,
    max_evaluations: int,
) -> list[Pose2]:
    """The baseline: scipy's least_squares (trust region, lsmr, sparse analytic Jacobian,
    Huber per residual), pose 0 held fixed.

    Edge e says pose ej[e] is z[e] (x, y [m], angle [rad]) in the frame of pose ei[e], with
    weights w_xy [1/m] and w_th [1/rad] (one over the standard deviations); residuals beyond
    huber_sigmas count linearly.
    """
    from scipy.optimize import least_squares  # here: 0.4 s of import a node without loops skips

    n = len(poses)
    if n < 2:
        return list(poses)
    first = np.array(poses[0], dtype=np.float64)

    def residuals(x: np.ndarray) -> np.ndarray:
        P = np.vstack([first, x.reshape(-1, 3)])
        return _edge_residuals(P[ei], P[ej], z, w_xy, w_th)

    def jacobian(x: np.ndarray) -> csr_matrix:
        P = np.vstack([first, x.reshape(-1, 3)])
        return _edge_jacobian(P[ei], P[ej], ei, ej, z, w_xy, w_th, n)

    x0 = np.array(poses[1:], dtype=np.float64).ravel()
    fit = least_squares(
        residuals,
        x0,
        jac=jacobian,
        loss="huber",
        f_scale=huber_sigmas,
        max_nfev=max_evaluations,
        x_scale="jac",
        tr_solver="lsmr",
    )
    return [poses[0]] + [
        (float(p[0]), float(p[1]), wrap_angle(float(p[2]))) for p in fit.x.reshape(-1, 3)
    ]


def _edge_residuals(
    pi: np.ndarray, pj: np.ndarray, z: np.ndarray, w_xy: np.ndarray, w_th: np.ndarray
) -> np.ndarray:
    """Weighted error of each edge's measured relative pose z against inv(pi) * pj, all x
    first, then all y, then all angles."""
    ci, si = np.cos(pi[:, 2]), np.sin(pi[:, 2])
    dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
    ex, ey = ci * dx + si * dy - z[:, 0], -si * dx + ci * dy - z[:, 1]
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    eth = wrap_angles(pj[:, 2] - pi[:, 2] - z[:, 2])
    return np.concatenate([w_xy * (cz * ex + sz * ey), w_xy * (-sz * ex + cz * ey), w_th * eth])


def _edge_jacobian(
    pi: np.ndarray,
    pj: np.ndarray,
    ei: np.ndarray,
    ej: np.ndarray,
    z: np.ndarray,
    w_xy: np.ndarray,
    w_th: np.ndarray,
    n_nodes: int,
) -> csr_matrix:
    """d _edge_residuals / d (poses of nodes 1..n-1), sparse: an edge's rows touch its two
    nodes. With a = th_i + z_th, the x, y error is rot(-a) (p_j - p_i)."""
    from scipy.sparse import csr_matrix

    m = len(ei)
    a = pi[:, 2] + z[:, 2]
    ca, sa = np.cos(a), np.sin(a)
    dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
    e = np.arange(m)
    rows, cols, vals = [], [], []

    def put(row, node, k, v):
        keep = node > 0  # node 0 is fixed: no column
        rows.append(row[keep])
        cols.append(3 * (node[keep] - 1) + k)
        vals.append(v[keep])

    for sign, node in ((-1.0, ei), (1.0, ej)):
        put(e, node, 0, sign * w_xy * ca)
        put(e, node, 1, sign * w_xy * sa)
        put(e + m, node, 0, -sign * w_xy * sa)
        put(e + m, node, 1, sign * w_xy * ca)
        put(e + 2 * m, node, 2, sign * w_th)
    put(e, ei, 2, w_xy * (-sa * dx + ca * dy))
    put(e + m, ei, 2, w_xy * (-ca * dx - sa * dy))
    return csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(3 * m, 3 * (n_nodes - 1)),
    )


if __name__ == "__main__":
    raise SystemExit(main())
