"""Diff-drive motion with velocity limits, checked as a swept disc against walls and robots."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.raycast import disc_touches_occupied
from fleetmap.gridmap.scoring import TruthRaster
from fleetmap.gridmap.transform import Pose2, wrap_angle


@dataclass(frozen=True)
class DriveLimits:
    v_max_mps: float = 0.5
    w_max_radps: float = 1.5


def clamp_command(v_mps: float, w_radps: float, limits: DriveLimits) -> tuple[float, float]:
    """Velocities clipped to the limits; non-finite commands become a stop."""
    if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
        return 0.0, 0.0
    return (
        max(-limits.v_max_mps, min(limits.v_max_mps, v_mps)),
        max(-limits.w_max_radps, min(limits.w_max_radps, w_radps)),
    )


def integrate(pose: Pose2, v_mps: float, w_radps: float, dt_s: float) -> Pose2:
    """Exact unicycle motion over dt_s."""
    x, y, t = pose
    if abs(w_radps) < 1e-9:
        return x + v_mps * dt_s * math.cos(t), y + v_mps * dt_s * math.sin(t), t
    t1 = t + w_radps * dt_s
    r = v_mps / w_radps
    return (
        x + r * (math.sin(t1) - math.sin(t)),
        y - r * (math.cos(t1) - math.cos(t)),
        wrap_angle(t1),
    )


class SweptDiscChecker:
    """Checks discs of radius r along a motion against the truth raster and other robots."""

    def __init__(self, truth: TruthRaster, robot_radius_m: float, step_m: float = 0.02):
        self.truth = truth
        self.radius = robot_radius_m
        self.step = step_m

    def disc_free(self, x: float, y: float, others: list[tuple[float, float]]) -> bool:
        """Whether the body at (x, y) overlaps no wall cell (each the square it covers: a
        0.4 m body fits a 0.45 m gap) and no other robot's body."""
        t = self.truth
        if disc_touches_occupied(t.occupied, t.i0, t.j0, t.resolution_m, x, y, self.radius):
            return False
        return all(math.hypot(x - ox, y - oy) >= 2 * self.radius for ox, oy in others)

    def move(
        self,
        pose: Pose2,
        v_mps: float,
        w_radps: float,
        dt_s: float,
        others: list[tuple[float, float]],
    ) -> tuple[Pose2, bool]:
        """The pose after the motion, stopped at the last free sample; (pose, collided)."""
        dist = abs(v_mps) * dt_s
        n = max(1, math.ceil(dist / self.step), math.ceil(abs(w_radps) * dt_s / 0.1))
        last = pose
        for k in range(1, n + 1):
            p = integrate(pose, v_mps, w_radps, dt_s * k / n)
            if dist > 0 and not self.disc_free(p[0], p[1], others):
                return last, True
            last = p
        return last, False


def path_length(poses: np.ndarray) -> float:
    """Length [m] of a polyline of (x, y, ...) rows."""
    if len(poses) < 2:
        return 0.0
    return float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())


def check_starts(
    truth: TruthRaster, starts: list[Pose2], robot_radius_m: float
) -> SweptDiscChecker:
    """The motion checker of a world, once every start pose is clear of walls and of the other
    robots; ValueError naming the first start that is not."""
    checker = SweptDiscChecker(truth, robot_radius_m)
    for k, (x, y, _) in enumerate(starts):
        others = [(p[0], p[1]) for m, p in enumerate(starts) if m != k]
        if not checker.disc_free(x, y, others):
            raise ValueError(
                f"run.starts: start {k} at ({x:.2f}, {y:.2f}) overlaps a wall or another robot"
            )
    return checker
