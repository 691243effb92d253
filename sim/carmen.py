"""Reading CARMEN laser logs (FLASER with its pose, raw ODOM), gzip or plain.

In the shared logs the FLASER pose fields hold the SLAM-corrected pose, and the ODOM line right
after each FLASER repeats that corrected pose; it is dropped, so ODOM lines are raw odometry.
Timestamps are unreliable: order is line order.
"""

from __future__ import annotations

import gzip
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class LaserScan:
    """One FLASER scan: ranges [m] from -90 deg to +90 deg (counter-clockwise) and its pose."""

    ranges_m: np.ndarray
    pose: tuple[float, float, float]  # corrected pose in these logs [m, m, rad]
    line: int  # 1-based line number in the file


@dataclass
class CarmenLog:
    scans: list[LaserScan] = field(default_factory=list)
    odometry: list[tuple[int, tuple[float, float, float]]] = field(default_factory=list)


def read_carmen(path: str | Path) -> CarmenLog:
    """Parse FLASER and raw ODOM lines; ValueError naming the file and line when malformed."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    log = CarmenLog()
    drop_next_odom = False
    try:
        with opener(path, "rt") as f:
            for n, line in enumerate(f, start=1):
                parts = line.split()
                if not parts or parts[0].startswith("#"):
                    continue
                if parts[0] == "FLASER":
                    log.scans.append(_flaser(parts, path, n))
                    drop_next_odom = True
                elif parts[0] == "ODOM":
                    if drop_next_odom:
                        drop_next_odom = False  # the repeated corrected pose
                        continue
                    if len(parts) < 4:
                        raise ValueError(
                            f"{path}:{n}: ODOM needs x y theta, got {len(parts) - 1} fields"
                        )
                    pose = _floats(parts[1:4], path, n, "ODOM pose")
                    log.odometry.append((n, (pose[0], pose[1], pose[2])))
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read log: {e}") from e
    if not log.scans:
        raise ValueError(f"{path}: no FLASER scans")
    return log


def no_return_code(log: CarmenLog, min_share: float = 0.001) -> float | None:
    """The log's "no return" value [m]: its largest range when at least min_share of all beams
    sit at it (within 1 cm), as the 81.91 / 81.83 / 50.00 / 32.77 codes do; None otherwise
    (a largest range held by few beams is a real return)."""
    ranges = np.concatenate([s.ranges_m for s in log.scans])
    top = float(ranges.max())
    return top if float(np.mean(ranges >= top - 0.01)) >= min_share else None


def mapping_ranges(ranges_m: np.ndarray, cap_m: float, no_return_m: float | None) -> np.ndarray:
    """Beams as the integrator takes them: returns past cap_m clipped to it (nothing within
    range: free up to the cap) and the log's no-return code as +inf (free only up to the
    integrator's no_return_m).

    Indoors a no-return is a dark or specular surface as often as open space: clearing 30 m
    along it carves free space through walls (freiburg-079: a 30 m disc of free space around
    the building, which the other robots' walls then contradict)."""
    out = np.minimum(ranges_m, cap_m).astype(np.float64)
    if no_return_m is not None:
        out[ranges_m >= no_return_m - 0.01] = np.inf
    return out


def _flaser(parts: list[str], path: Path, n: int) -> LaserScan:
    try:
        count = int(parts[1])
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}:{n}: FLASER without a beam count") from e
    if count < 1 or len(parts) < 2 + count + 6:
        raise ValueError(f"{path}:{n}: FLASER with {count} beams has {len(parts)} fields")
    ranges = np.array(_floats(parts[2 : 2 + count], path, n, "FLASER ranges"))
    pose = _floats(parts[2 + count : 5 + count], path, n, "FLASER pose")
    return LaserScan(ranges, (pose[0], pose[1], pose[2]), n)


def _floats(fields: list[str], path: Path, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in fields]
    except ValueError as e:
        raise ValueError(f"{path}:{n}: {what}: {e}") from e
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{path}:{n}: {what} is not finite")
    return vals


def flaser_angles(n_beams: int) -> np.ndarray:
    """Beam angles [rad] of an n-beam FLASER scan, from the robot's right counter-clockwise.

    Odd counts (181, 361) span -90..+90 deg inclusive; even counts (180, 360) lost one end
    beam: -90 deg + i * 180/n deg, as the data READMEs' check renders use.
    """
    if n_beams % 2:
        return np.deg2rad(np.linspace(-90.0, 90.0, n_beams))
    return np.deg2rad(-90.0 + np.arange(n_beams) * 180.0 / n_beams)
