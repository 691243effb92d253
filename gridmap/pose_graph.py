"""Pose graph optimisation: poses tied by measured relative poses (edges), solved by gtsam's
Levenberg-Marquardt with a Huber loss on every edge (a wrong edge pulls less).

gtsam rather than scipy's least_squares: on the Intel log's graph (909 nodes, 148 loop edges),
from the chain of matched steps, both reach the same optimum (0.58 m RMSE against the corrected
poses), gtsam in about a twentieth of the CPU time (experiments/results/pose_graph).
"""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.transform import Pose2, wrap_angle


def load_optimiser() -> None:
    """Import gtsam now (a node that closes loops calls it before it reports ready: the import
    takes a fraction of a second that would otherwise stall a tick of the run)."""
    import gtsam  # noqa: F401


def optimise_pose_graph(
    poses: list[Pose2],
    ei: np.ndarray,
    ej: np.ndarray,
    z: np.ndarray,
    w_xy: np.ndarray,
    w_th: np.ndarray,
    huber_sigmas: float,
    max_iterations: int,
    information: dict[int, np.ndarray] | None = None,
) -> list[Pose2]:
    """The poses that best fit the edges, from poses as the first guess, pose 0 held fixed.

    Edge e says pose ej[e] is z[e] (x, y [m], angle [rad]) in the frame of pose ei[e], with
    weights w_xy [1/m] and w_th [1/rad] (one over the standard deviations), or for the edges
    information names the (3, 3) information matrix of its error (x, y in z[e]'s frame, then
    the angle); an edge whose whitened error is beyond huber_sigmas counts linearly.
    """
    import gtsam  # here: a node that never closes a loop does not load it (load_optimiser)

    n = len(poses)
    if n < 2:
        return list(poses)
    edges = len(ei)
    if not (len(ej) == edges == len(z) == len(w_xy) == len(w_th)):
        raise ValueError("edge arrays differ in length")
    if edges and (min(ei.min(), ej.min()) < 0 or max(ei.max(), ej.max()) >= n):
        raise ValueError(f"edge ends outside the {n} poses")
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        gtsam.PriorFactorPose2(0, gtsam.Pose2(*poses[0]), gtsam.noiseModel.Constrained.All(3))
    )
    huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_sigmas)
    noises: dict[tuple[float, float], object] = {}  # one model per weights: most edges share
    information = information or {}
    for e, (a, b, zz, wx, wt) in enumerate(
        zip(ei.tolist(), ej.tolist(), z.tolist(), w_xy.tolist(), w_th.tolist(), strict=True)
    ):
        if e in information:
            shaped = gtsam.noiseModel.Gaussian.Information(np.asarray(information[e], float))
            graph.add(
                gtsam.BetweenFactorPose2(
                    a, b, gtsam.Pose2(*zz), gtsam.noiseModel.Robust.Create(huber, shaped)
                )
            )
            continue
        noise = noises.get((wx, wt))
        if noise is None:
            noise = noises[wx, wt] = gtsam.noiseModel.Robust.Create(
                huber, gtsam.noiseModel.Diagonal.Sigmas(np.array([1 / wx, 1 / wx, 1 / wt]))
            )
        graph.add(gtsam.BetweenFactorPose2(a, b, gtsam.Pose2(*zz), noise))
    guess = gtsam.Values()
    for k, p in enumerate(poses):
        guess.insert(k, gtsam.Pose2(*p))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    fit = gtsam.LevenbergMarquardtOptimizer(graph, guess, params).optimize()
    out = [poses[0]]
    for k in range(1, n):
        p = fit.atPose2(k)
        out.append((float(p.x()), float(p.y()), wrap_angle(float(p.theta()))))
    return out
