"""Pose graph optimisation: poses tied by measured relative poses (edges), solved by sparse
least squares with an analytic Jacobian and a Huber loss (a wrong edge pulls less)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gridmap.transform import Pose2, wrap_angle, wrap_angles

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix


def optimise_pose_graph(poses: list[Pose2], ei: np.ndarray, ej: np.ndarray, z: np.ndarray,
                        w_xy: np.ndarray, w_th: np.ndarray, huber_sigmas: float,
                        max_evaluations: int) -> list[Pose2]:
    """The poses that best fit the edges, pose 0 held fixed.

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
    fit = least_squares(residuals, x0, jac=jacobian, loss="huber", f_scale=huber_sigmas,
                        max_nfev=max_evaluations, x_scale="jac", tr_solver="lsmr")
    return [poses[0]] + [(float(p[0]), float(p[1]), wrap_angle(float(p[2])))
                         for p in fit.x.reshape(-1, 3)]


def _edge_residuals(pi: np.ndarray, pj: np.ndarray, z: np.ndarray, w_xy: np.ndarray,
                    w_th: np.ndarray) -> np.ndarray:
    """Weighted error of each edge's measured relative pose z against inv(pi) * pj, all x
    first, then all y, then all angles."""
    ci, si = np.cos(pi[:, 2]), np.sin(pi[:, 2])
    dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
    ex, ey = ci * dx + si * dy - z[:, 0], -si * dx + ci * dy - z[:, 1]
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    eth = wrap_angles(pj[:, 2] - pi[:, 2] - z[:, 2])
    return np.concatenate([w_xy * (cz * ex + sz * ey), w_xy * (-sz * ex + cz * ey), w_th * eth])


def _edge_jacobian(pi: np.ndarray, pj: np.ndarray, ei: np.ndarray, ej: np.ndarray,
                   z: np.ndarray, w_xy: np.ndarray, w_th: np.ndarray, n_nodes: int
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
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * m, 3 * (n_nodes - 1)))
