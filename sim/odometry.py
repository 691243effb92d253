"""Wheel odometry with the standard odometry motion model (Thrun et al., Probabilistic
Robotics, sample_motion_model_odometry): each tick's true motion is split into a first
rotation, a translation and a second rotation, and each part gets Gaussian noise whose variance
grows with the motion (alpha1..alpha4)."""

from __future__ import annotations

import math

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle


class Odometry:
    """A robot's odometry pose in its start frame, integrated from noisy motion increments.

    Parameters
    ----------
    alphas : (a1, a2, a3, a4): rotation noise from rotation, rotation from translation,
        translation from translation, translation from rotation (variances per unit motion).
    rng : the robot's own random stream (derived from the run seed).
    """

    def __init__(self, alphas: tuple[float, float, float, float], rng: np.random.Generator):
        if len(alphas) != 4 or any(a < 0 or not math.isfinite(a) for a in alphas):
            raise ValueError(f"odometry alphas must be 4 non-negative numbers, got {alphas}")
        self.alphas = alphas
        self.rng = rng
        self.pose: Pose2 = (0.0, 0.0, 0.0)

    def update(self, true_before: Pose2, true_after: Pose2) -> Pose2:
        """Add the noisy version of one true motion; returns the new odometry pose."""
        a1, a2, a3, a4 = self.alphas
        d = compose(invert(true_before), true_after)  # motion in the robot frame
        trans = math.hypot(d[0], d[1])
        rot1 = math.atan2(d[1], d[0]) if trans > 1e-6 else 0.0
        if abs(wrap_angle(rot1)) > math.pi / 2:  # driving backwards: keep rot1 small
            rot1 = wrap_angle(rot1 + math.pi)
            trans = -trans
        rot2 = wrap_angle(d[2] - rot1)
        if any(self.alphas):
            r1, t, r2 = abs(rot1), abs(trans), abs(rot2)
            rot1 -= self.rng.normal(0.0, math.sqrt(a1 * r1 * r1 + a2 * t * t))
            trans -= self.rng.normal(0.0, math.sqrt(a3 * t * t + a4 * (r1 * r1 + r2 * r2)))
            rot2 -= self.rng.normal(0.0, math.sqrt(a1 * r2 * r2 + a2 * t * t))
        x, y, th = self.pose
        self.pose = (
            x + trans * math.cos(th + rot1),
            y + trans * math.sin(th + rot1),
            wrap_angle(th + rot1 + rot2),
        )
        return self.pose
