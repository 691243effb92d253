"""Robots seeing each other: evidence for or against a merge hypothesis that the maps alone
cannot give.

In a building of identical rooms a map placed some rooms along fits the other map as well as
the truth, and nothing in the maps tells them apart. The robots can: each pose estimate comes
with where that tick's scan saw things the size of a teammate's body (PoseEstimate.seen). Under
a hypothesis T_x_y (robot y's frame in robot x's), at a tick both published, y stands at
q = T_x_y * pose_y. Where x's own map shows a clear line from x to q within range_m, a
sighting by x near q supports T. Where the lines passing just beside the body are clear too,
x's scan must have seen it, and none contradicts T: a body partly hidden behind a nearer thing
makes no run of returns standing out on both sides, and the scan cannot pick it out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from fleetmap.gridmap.cells import FREE, CellModel
from fleetmap.gridmap.grid import Grid
from fleetmap.gridmap.transform import Pose2, apply

HISTORY_TICKS = 240  # pose estimates kept per robot (4 min at the 1 s publish period)
NEAR_M = 0.5  # a sighting this near the place a hypothesis puts a robot is of it
BODY_M = 0.35  # the line of sight stops this short of that place (the body, mapped or not)
MIN_RANGE_M = 0.6  # nearer than this, two bodies touch: the scan cannot tell
SIDE_M = 0.4  # the lines beside a body pass this far from its centre (twice its radius)


@dataclass(frozen=True)
class Evidence:
    """Ticks a hypothesis said a robot was in another's clear view: seen there or not."""

    supports: int = 0
    contradictions: int = 0

    def __add__(self, other: Evidence) -> Evidence:
        return Evidence(self.supports + other.supports, self.contradictions + other.contradictions)

    def refutes(self, min_contradictions: int) -> bool:
        """At least min_contradictions ticks unseen, and more than twice as many as seen."""
        return self.contradictions >= min_contradictions and self.contradictions > 2 * self.supports


class SightingLog:
    """Each robot's recent pose estimates (own frame) and its scan's sightings, by tick."""

    def __init__(self, robots: list[str]):
        self.history: dict[str, deque] = {r: deque(maxlen=HISTORY_TICKS) for r in robots}

    def observe(
        self, robot: str, tick: int, pose: Pose2, seen: tuple[tuple[float, float], ...]
    ) -> None:
        h = self.history.get(robot)
        if h is None or (h and tick <= h[-1][0]):
            return  # unknown robot, or a resent or late estimate
        h.append((tick, pose, np.asarray(seen, dtype=np.float64).reshape(-1, 2)))

    def evidence(
        self,
        viewer: str,
        seen: str,
        T_viewer_seen: Pose2,
        layer: Grid,
        model: CellModel,
        range_m: float,
    ) -> Evidence:
        """What viewer's sightings say of seen standing where T_viewer_seen puts it, over
        the ticks both published; layer: viewer's own map (its frame, cells of model), for
        the lines of sight."""
        theirs = {tick: pose for tick, pose, _ in self.history.get(seen, ())}
        supports = contradictions = 0
        for tick, pose, sightings in self.history.get(viewer, ()):
            other = theirs.get(tick)
            if other is None:
                continue
            q = apply(T_viewer_seen, other[0], other[1])
            reach = math.dist(q, pose[:2])
            if not MIN_RANGE_M <= reach <= range_m or not _clear(layer, model, pose[:2], q):
                continue
            near = sightings.size and np.hypot(*(sightings - q).T).min() <= NEAR_M
            if near:
                supports += 1
            elif _in_plain_view(layer, model, pose[:2], q):
                contradictions += 1
        return Evidence(supports, contradictions)


def _in_plain_view(
    layer: Grid, model: CellModel, viewer: tuple[float, float], body: tuple[float, float]
) -> bool:
    """Whether the lines from viewer to the points SIDE_M either side of body (across the line
    of sight) are clear all the way: nothing nearer stands beside the body, and what is
    behind it lies farther, so its returns stand out on both sides."""
    dx, dy = body[0] - viewer[0], body[1] - viewer[1]
    reach = math.hypot(dx, dy)
    across = (-dy / reach * SIDE_M, dx / reach * SIDE_M)
    return all(
        _clear(layer, model, viewer, (body[0] + k * across[0], body[1] + k * across[1]), 0.0)
        for k in (-1, 1)
    )


def _clear(
    layer: Grid,
    model: CellModel,
    start: tuple[float, float],
    end: tuple[float, float],
    stop_short_m: float = BODY_M,
) -> bool:
    """Whether every cell on the segment from start to end, but for its last stop_short_m, is
    known free in layer."""
    length = math.dist(start, end) - stop_short_m
    if length <= 0:
        return True
    res = layer.spec.resolution_m
    t = np.arange(0.0, length, res / 2) / math.dist(start, end)
    x = start[0] + t * (end[0] - start[0])
    y = start[1] + t * (end[1] - start[1])
    cols = np.floor(x / res).astype(np.int64) - layer.i0
    rows = np.floor(y / res).astype(np.int64) - layer.j0
    h, w = layer.shape
    if rows.min() < 0 or cols.min() < 0 or rows.max() >= h or cols.max() >= w:
        return False
    misses = layer.arrays.get("misses")
    cells = model.classify(
        layer["value"][rows, cols],
        layer["known"][rows, cols],
        None if misses is None else misses[rows, cols],
    )
    return bool(np.all(cells == FREE))
