"""Which beams of a range scan hit something, and the runs of them on small things standing in
front of what is behind (a teammate's body, a person): the scan matcher leaves those out, and
a robot reports the teammates it sees from them."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def wall_returns(ranges_m: np.ndarray, max_range_m: float) -> np.ndarray:
    """The beams that hit something: finite, positive and short of max_range_m."""
    return np.isfinite(ranges_m) & (ranges_m > 0) & (ranges_m < max_range_m)


def small_foreground_returns(
    ranges_m: np.ndarray,
    angles_rad: np.ndarray,
    max_range_m: float,
    max_width_m: float,
    jump_m: float,
) -> np.ndarray:
    """The beams of every run of consecutive returns at most max_width_m [m] from its first
    point to its last that is more than jump_m [m] nearer than the beam on either side of it
    (a beam with no return counts as far). Runs break where neighbouring returns differ by
    more than jump_m. A scan that spans the full circle wraps around; at the edge of a
    narrower one the beam beyond is unknown and the run is kept."""
    hit = wall_returns(ranges_m, max_range_m)
    n = ranges_m.size
    if n < 2 or not hit.any():
        return np.zeros(n, bool)
    r = np.where(hit, ranges_m, np.inf)
    step = (angles_rad[-1] - angles_rad[0]) / (n - 1)
    wraps = n * abs(step) >= 2 * math.pi - 1e-6
    return _small_foreground(r, np.asarray(angles_rad, np.float64), max_width_m, jump_m, wraps)


@njit(cache=True, inline="always")
def _breaks(a: float, b: float, jump_m: float) -> bool:
    """Whether neighbouring ranges a, b (inf: no return) belong to different runs."""
    return not (math.isfinite(a) and math.isfinite(b)) or abs(a - b) > jump_m


@njit(cache=True)
def _small_foreground(r, angles_rad, max_width_m, jump_m, wraps):
    """small_foreground_returns on ranges r with inf where a beam has no return. A wrapping
    scan is walked from just after a break, so that no run crosses the array's end."""
    n = r.size
    out = np.zeros(n, np.bool_)
    shift = 0
    if wraps:
        shift = -1
        for k in range(n):
            if _breaks(r[k], r[(k + 1) % n], jump_m):
                shift = k + 1
                break
        if shift < 0:
            return out
    m = 0
    while m < n:  # m: position in walking order, beam (m + shift) % n
        first = m
        while m < n - 1 and not _breaks(r[(m + shift) % n], r[(m + 1 + shift) % n], jump_m):
            m += 1
        last = m
        m += 1
        kf, kl = (first + shift) % n, (last + shift) % n
        rf, rl = r[kf], r[kl]
        if not math.isfinite(rf):
            continue
        edge = -np.inf  # the beam beyond a narrower scan's edge is unknown: never "far"
        before = r[(first - 1 + shift) % n] if first > 0 or wraps else edge
        after = r[(last + 1 + shift) % n] if last < n - 1 or wraps else edge
        dx = rf * math.cos(angles_rad[kf]) - rl * math.cos(angles_rad[kl])
        dy = rf * math.sin(angles_rad[kf]) - rl * math.sin(angles_rad[kl])
        if math.hypot(dx, dy) <= max_width_m and before > rf + jump_m and after > rl + jump_m:
            for q in range(first, last + 1):
                out[(q + shift) % n] = True
    return out
