"""Wheel odometry with the standard odometry motion model (Thrun et al., Probabilistic
Robotics, sample_motion_model_odometry): each tick's true motion is split into a first
rotation, a translation and a second rotation, and each part gets Gaussian noise whose variance
grows with the motion (alpha1..alpha4). drifting_odometry gives a recorded trajectory (a real
log's corrected poses) odometry that drifts with the same variances."""

from __future__ import annotations

import math

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert, wrap_angle

# The steps drifting_odometry draws its noise for: a sim robot moves 5 cm a tick at its top
# speed (0.5 m/s, 0.1 s).
SUBSTEP_M = 0.05
SUBSTEP_RAD = 0.1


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


def drifting_odometry(
    truth: np.ndarray, alphas: tuple[float, float, float, float], seed: int, stream: int = 0
) -> np.ndarray:
    """Odometry that drifts along truth (n, 3: the corrected poses in the start frame),
    starting at truth[0]: each motion between scans, in the robot's frame, cut into equal steps
    of at most SUBSTEP_M and SUBSTEP_RAD, each step's x, y and yaw given Gaussian noise of the
    sim's odometry variances (alphas: a1, a2 rotation from rotation and from translation; a3,
    a4 translation from translation and from rotation). Noise on the step itself, not on the
    first-rotation, translation, second-rotation split of Odometry: a laser's
    corrected poses move sideways (the laser is off the axis the robot turns about, and the
    poses jitter), and that split turns a small sideways step into a quarter turn.
    stream: which of seed's streams draws the noise (one per robot of a replay)."""
    a1, a2, a3, a4 = alphas
    rng = np.random.default_rng([seed, 0x0D0 + stream])
    pose = tuple(float(v) for v in truth[0])
    out = [pose]
    for before, after in zip(truth[:-1], truth[1:], strict=True):
        delta = compose(invert(tuple(before)), tuple(after))
        steps = max(
            1,
            math.ceil(math.hypot(delta[0], delta[1]) / SUBSTEP_M),
            math.ceil(abs(delta[2]) / SUBSTEP_RAD),
        )
        x, y, th = _root(delta, steps)  # steps of these compose to delta exactly
        t2, r2 = x * x + y * y, th * th
        for _ in range(steps):
            sigma_xy = math.sqrt(a3 * t2 + a4 * r2)
            sigma_th = math.sqrt(a1 * r2 + a2 * t2)
            noisy = (
                x + rng.normal(0.0, sigma_xy),
                y + rng.normal(0.0, sigma_xy),
                th + rng.normal(0.0, sigma_th),
            )
            pose = compose(pose, noisy)
        out.append(pose)
    return np.asarray(out)


def _root(delta: Pose2, n: int) -> Pose2:
    """The motion that, done n times, is delta: a constant turn rate along the arc through it
    (delta's exponential coordinates over n)."""
    x, y, th = delta
    if abs(th) < 1e-9:
        return x / n, y / n, th / n
    a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th  # delta's translation is V (rho)
    det = a * a + b * b
    rho_x, rho_y = (a * x + b * y) / det, (a * y - b * x) / det
    t = th / n
    a_n, b_n = math.sin(t) / t, (1.0 - math.cos(t)) / t
    return (a_n * rho_x - b_n * rho_y) / n, (b_n * rho_x + a_n * rho_y) / n, t
