"""Rigid 2-D transforms as (x [m], y [m], yaw [rad]) triples; T_a_b maps frame b into frame a."""

from __future__ import annotations

import math

import numpy as np

Pose2 = tuple[float, float, float]
IDENTITY: Pose2 = (0.0, 0.0, 0.0)


def compose(T_a_b: Pose2, T_b_c: Pose2) -> Pose2:
    """T_a_c = T_a_b * T_b_c."""
    x, y, t = T_a_b
    c, s = math.cos(t), math.sin(t)
    return (
        x + c * T_b_c[0] - s * T_b_c[1],
        y + s * T_b_c[0] + c * T_b_c[1],
        wrap_angle(t + T_b_c[2]),
    )


def invert(T_a_b: Pose2) -> Pose2:
    """T_b_a."""
    x, y, t = T_a_b
    c, s = math.cos(t), math.sin(t)
    return (-c * x - s * y, s * x - c * y, wrap_angle(-t))


def apply(T_a_b: Pose2, x_b: float, y_b: float) -> tuple[float, float]:
    """Point (x, y) of frame b expressed in frame a."""
    x, y, t = T_a_b
    c, s = math.cos(t), math.sin(t)
    return x + c * x_b - s * y_b, y + s * x_b + c * y_b


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi), element-wise as wrap_angle. Not np.angle(np.exp(1j * a)):
    NumPy's arctan2 takes an AVX-512 code path where the CPU has one, with other last bits."""
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


def moved_apart(a: Pose2, b: Pose2, distance_m: float, angle_rad: float) -> bool:
    """Whether pose b lies distance_m or more from pose a, or is turned angle_rad or more."""
    return (
        math.hypot(b[0] - a[0], b[1] - a[1]) >= distance_m
        or abs(wrap_angle(b[2] - a[2])) >= angle_rad
    )
