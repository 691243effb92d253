"""Worlds as truth rasters: built-in generators (office, repeated_office, maze) and imported
floor plans
(ROS map_server YAML + PGM, HouseExpo and Stage PNGs with their YAML sidecars).

Import rules (docs/running.md: Worlds): pixels neither free nor occupied are obstacles, the
boundary is sealed, and a truth cell is occupied when any source pixel in it is, so walls are
>= one cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetmap.gridmap.cells import FREE
from fleetmap.gridmap.mapio import read_ros_map
from fleetmap.gridmap.scoring import TruthRaster, drivable_regions
from fleetmap.sim.config import BUILTIN_WORLDS

BUILTIN = BUILTIN_WORLDS


@dataclass(frozen=True)
class World:
    """A named world: its truth raster in the world frame."""

    name: str
    truth: TruthRaster

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.truth.occupied.shape
        return w * self.truth.resolution_m, h * self.truth.resolution_m


def load_world(
    spec: str, seed: int = 0, size_m: tuple[float, float] = (30.0, 20.0), resolution_m: float = 0.05
) -> World:
    """A built-in world by name (BUILTIN) or a floor-plan YAML (or image with a YAML beside
    it). Raises ValueError naming the problem."""
    if spec in BUILTIN:
        if not (size_m[0] >= 6 and size_m[1] >= 6):
            raise ValueError(f"world size must be at least 6 x 6 m, got {size_m}")
        make = {"office": make_office, "repeated_office": make_repeated_office, "maze": make_maze}[
            spec
        ]
        return World(spec, make(size_m, seed, resolution_m))
    path = Path(spec)
    if path.suffix.lower() in (".png", ".pgm") and path.with_suffix(".yaml").exists():
        path = path.with_suffix(".yaml")
    if path.suffix.lower() not in (".yaml", ".yml"):
        raise ValueError(
            f"world {spec!r} is neither a built-in world {BUILTIN} nor a map "
            "YAML (or an image with a .yaml beside it)"
        )
    if not path.exists():
        raise ValueError(f"world file {path} does not exist")
    ros = read_ros_map(path)
    truth = rasterize(ros.classes != FREE, ros.resolution_m, ros.origin[:2], resolution_m)
    if not (~truth.occupied).any():
        raise ValueError(f"world {path} has no free space")
    return World(path.stem, truth)


def rasterize(
    blocked: np.ndarray, src_res_m: float, origin_xy: tuple[float, float], res_m: float
) -> TruthRaster:
    """Resample a source raster (True = obstacle, row 0 lowest y) onto the world lattice.

    A target cell is occupied if any source pixel overlapping it is blocked, or if no source
    pixel covers it; a one-cell ring around the plan seals the boundary.
    """
    H, W = blocked.shape
    x0, y0 = origin_xy
    i_lo = math.floor(x0 / res_m + 1e-9) - 1
    j_lo = math.floor(y0 / res_m + 1e-9) - 1
    i_hi = math.ceil((x0 + W * src_res_m) / res_m - 1e-9) + 1
    j_hi = math.ceil((y0 + H * src_res_m) / res_m - 1e-9) + 1
    cols = _source_spans(np.arange(i_lo, i_hi), res_m, x0, src_res_m, W)
    rows = _source_spans(np.arange(j_lo, j_hi), res_m, y0, src_res_m, H)
    sat = np.zeros((H + 1, W + 1), dtype=np.int64)  # summed-area table of blocked pixels
    sat[1:, 1:] = np.cumsum(np.cumsum(blocked, axis=0), axis=1)
    r_lo, r_hi, r_ok = rows
    c_lo, c_hi, c_ok = cols
    count = (
        sat[r_hi[:, None] + 1, c_hi[None, :] + 1]
        - sat[r_lo[:, None], c_hi[None, :] + 1]
        - sat[r_hi[:, None] + 1, c_lo[None, :]]
        + sat[r_lo[:, None], c_lo[None, :]]
    )
    occupied = (count > 0) | ~(r_ok[:, None] & c_ok[None, :])
    occupied[0, :] = occupied[-1, :] = True
    occupied[:, 0] = occupied[:, -1] = True
    return TruthRaster(occupied, res_m, i_lo, j_lo)


def _source_spans(cells: np.ndarray, res_m: float, origin_m: float, src_res_m: float, n: int):
    """Per target cell, the inclusive range of source pixels overlapping it and whether any does."""
    lo = np.floor((cells * res_m - origin_m) / src_res_m + 1e-9).astype(np.int64)
    hi = np.ceil(((cells + 1) * res_m - origin_m) / src_res_m - 1e-9).astype(np.int64) - 1
    ok = (hi >= 0) & (lo <= n - 1) & (hi >= lo)
    return np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1), ok


class _Canvas:
    """Obstacle raster drawn in metres (row 0 at y = 0)."""

    def __init__(self, size_m: tuple[float, float], res_m: float):
        self.res = res_m
        self.occ = np.zeros((round(size_m[1] / res_m), round(size_m[0] / res_m)), dtype=bool)

    def box(self, x0: float, y0: float, x1: float, y1: float, value: bool = True) -> None:
        c0, c1 = sorted((round(x0 / self.res), round(x1 / self.res)))
        r0, r1 = sorted((round(y0 / self.res), round(y1 / self.res)))
        self.occ[max(r0, 0) : max(r1, r0 + 1), max(c0, 0) : max(c1, c0 + 1)] = value

    def truth(self) -> TruthRaster:
        occ = self.occ.copy()
        occ[0, :] = occ[-1, :] = True
        occ[:, 0] = occ[:, -1] = True
        return TruthRaster(occ, self.res, 0, 0)


def make_office(size_m: tuple[float, float], seed: int, res_m: float = 0.05) -> TruthRaster:
    """An office: a corridor along x, rooms on both sides with doors, furniture in the rooms."""
    rng = np.random.default_rng([seed, 0x0FF1CE])
    W, H = size_m
    t = 0.1  # wall thickness [m]
    cv = _Canvas(size_m, res_m)
    cv.box(0, 0, W, t)
    cv.box(0, H - t, W, H)
    cv.box(0, 0, t, H)
    cv.box(W - t, 0, W, H)
    corridor_w = float(rng.uniform(1.8, 2.4))
    y_c0 = float(rng.uniform(0.4, 0.6)) * (H - corridor_w)
    y_c1 = y_c0 + corridor_w
    for y_wall, (ry0, ry1) in ((y_c0, (t, y_c0)), (y_c1, (y_c1 + t, H - t))):
        cv.box(0, y_wall, W, y_wall + t)
        x = t
        prev_room = None
        while x < W - t - 1.0:
            width = float(rng.uniform(4.0, 7.0))
            if W - t - (x + width) < 3.0:
                width = W - t - x
            x1 = x + width
            door = float(rng.uniform(x + 0.6, x1 - 1.6))
            cv.box(door, y_wall, door + 1.0, y_wall + t, value=False)
            if x1 < W - t - 0.5:
                cv.box(x1, ry0, x1 + t, ry1)
            if prev_room is not None and rng.random() < 0.5 and ry1 - ry0 > 2.5:
                yd = float(rng.uniform(ry0 + 0.5, ry1 - 1.5))
                cv.box(x, yd, x + t, yd + 1.0, value=False)
            _furnish(cv, rng, (x + t, ry0, x1, ry1), door, y_wall)
            prev_room = (x, x1)
            x = x1 + t
    return cv.truth()


def make_repeated_office(
    size_m: tuple[float, float], seed: int, res_m: float = 0.05
) -> TruthRaster:
    """An office of identical rooms: a corridor along x, rooms of one width on both sides,
    each with its door at the same place and the same furniture, the last room on each side
    taking what is left. A map that has seen a room or two fits one room along almost as well
    as where it is: the hard case for aligning robots' maps."""
    rng = np.random.default_rng([seed, 0x5EED])
    W, H = size_m
    t = 0.1
    cv = _Canvas(size_m, res_m)
    corridor_w = float(rng.uniform(1.8, 2.4))
    y_c0 = float(rng.uniform(0.4, 0.6)) * (H - corridor_w)
    y_c1 = y_c0 + corridor_w
    # Room width plus wall, and the door's offset in its room [m], in whole cells, so that
    # every room is the same raster.
    pitch = round(float(rng.uniform(3.5, 5.0)) / res_m) * res_m
    door_at = round(float(rng.uniform(0.6, pitch - t - 1.6)) / res_m) * res_m
    for y_wall, (ry0, ry1) in ((y_c0, (t, y_c0)), (y_c1, (y_c1 + t, H - t))):
        cv.box(0, y_wall, W, y_wall + t)
        # One furniture layout per side, in room coordinates, copied into every full room.
        layout = _furniture_layout(rng, pitch - t, ry1 - ry0, door_at, y_wall - ry0)
        x = t
        while x < W - t - 1.0:
            x1 = min(x + pitch - t, W - t)
            if W - t - x1 < pitch - t:  # the last room takes what is left
                x1 = W - t
            cv.box(x + door_at, y_wall, x + door_at + 1.0, y_wall + t, value=False)
            if x1 < W - t - 0.5:
                cv.box(x1, ry0, x1 + t, ry1)
            if x1 - x >= pitch - t - 1e-9:
                for fx, fy, fw, fh in layout:
                    if x + fx + fw < x1 - 0.8:
                        cv.box(x + fx, ry0 + fy, x + fx + fw, ry0 + fy + fh)
            x = x1 + t
    return cv.truth()


def _furniture_layout(
    rng, room_w: float, room_h: float, door_x: float, door_y: float
) -> list[tuple[float, float, float, float]]:
    """_furnish's rule, drawn once in room coordinates: [(x, y, w, h), ...] [m]."""
    out = []
    for _ in range(int(rng.integers(1, 4))):
        w, h = float(rng.uniform(0.6, 1.6)), float(rng.uniform(0.4, 0.9))
        if rng.random() < 0.5:
            w, h = h, w
        if room_w - 1.6 < w or room_h - 1.6 < h:
            continue
        fx = float(rng.uniform(0.8, room_w - 0.8 - w))
        fy = float(rng.uniform(0.8, room_h - 0.8 - h))
        near_door_x = abs(fx + w / 2 - (door_x + 0.5)) < 1.5 + w / 2
        if near_door_x and abs(fy + h / 2 - door_y) < 1.5 + h / 2:
            continue
        out.append((fx, fy, w, h))
    return out


def _furnish(
    cv: _Canvas, rng, room: tuple[float, float, float, float], door_x: float, door_y: float
) -> None:
    """1-3 desks or cabinets, kept 0.8 m from the walls and 1.5 m from the door."""
    x0, y0, x1, y1 = room
    for _ in range(int(rng.integers(1, 4))):
        w, h = float(rng.uniform(0.6, 1.6)), float(rng.uniform(0.4, 0.9))
        if rng.random() < 0.5:
            w, h = h, w
        if x1 - x0 - 1.6 < w or y1 - y0 - 1.6 < h:
            continue
        fx = float(rng.uniform(x0 + 0.8, x1 - 0.8 - w))
        fy = float(rng.uniform(y0 + 0.8, y1 - 0.8 - h))
        near_door_x = abs(fx + w / 2 - (door_x + 0.5)) < 1.5 + w / 2
        if near_door_x and abs(fy + h / 2 - door_y) < 1.5 + h / 2:
            continue
        cv.box(fx, fy, fx + w, fy + h)


def make_maze(
    size_m: tuple[float, float], seed: int, res_m: float = 0.05, cell_m: float = 2.0
) -> TruthRaster:
    """A perfect maze (randomised depth-first search) of cell_m corridors."""
    rng = np.random.default_rng([seed, 0x3A2E])
    nx, ny = int(size_m[0] // cell_m), int(size_m[1] // cell_m)
    t = 0.1
    cv = _Canvas((nx * cell_m + t, ny * cell_m + t), res_m)
    for i in range(nx + 1):
        cv.box(i * cell_m, 0, i * cell_m + t, ny * cell_m + t)
    for j in range(ny + 1):
        cv.box(0, j * cell_m, nx * cell_m + t, j * cell_m + t)
    seen = np.zeros((nx, ny), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    while stack:
        i, j = stack[-1]
        nbrs = [
            (i + di, j + dj)
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= i + di < nx and 0 <= j + dj < ny and not seen[i + di, j + dj]
        ]
        if not nbrs:
            stack.pop()
            continue
        a, b = nbrs[int(rng.integers(len(nbrs)))]
        if a != i:  # knock down the vertical wall between (i, j) and (a, j)
            xw = max(a, i) * cell_m
            cv.box(xw, j * cell_m + t, xw + t, (j + 1) * cell_m, value=False)
        else:
            yw = max(b, j) * cell_m
            cv.box(i * cell_m + t, yw, (i + 1) * cell_m, yw + t, value=False)
        seen[a, b] = True
        stack.append((a, b))
    return cv.truth()


def spread_starts(
    truth: TruthRaster,
    n_robots: int,
    seed: int,
    robot_radius_m: float,
    min_separation_m: float = 6.0,
) -> list[tuple[float, float, float]]:
    """Seeded start poses far apart (pairwise >= min_separation_m, so usually in different
    rooms), all in the free space connected to the first one, which lies in the world's
    largest drivable region."""
    if n_robots < 1:
        raise ValueError(f"need at least one robot, got {n_robots}")
    rng = np.random.default_rng([seed, 0x5B4EAD])
    clear = truth.clearance_m()
    res = truth.resolution_m
    ok = np.argwhere(clear >= robot_radius_m + 0.3)
    if ok.size == 0:
        raise ValueError("the world has no place with room for a robot")
    labels, sizes = drivable_regions(truth, robot_radius_m + 0.1)
    first = _pick_in_main_region(labels, sizes, ok, rng)
    first_xy = ((first[1] + truth.i0 + 0.5) * res, (first[0] + truth.j0 + 0.5) * res)
    region = (labels == labels[first[0], first[1]]) & (clear >= robot_radius_m + 0.3)
    cells = np.argwhere(region)
    xy = (cells[:, ::-1] + [truth.i0 + 0.5, truth.j0 + 0.5]) * res
    starts = [(float(first_xy[0]), float(first_xy[1]), float(rng.uniform(-math.pi, math.pi)))]
    if _place_apart(xy[rng.permutation(len(xy))], starts, min_separation_m, n_robots, rng):
        return starts
    raise ValueError(f"no room for {n_robots} robots {min_separation_m} m apart")


def _place_apart(
    candidates_xy: np.ndarray,
    starts: list,
    spacing_m: float,
    n_robots: int,
    rng: np.random.Generator,
) -> bool:
    """Append candidates (in order) at least spacing_m from every start, with random headings,
    until there are n_robots; True when there are."""
    for x, y in candidates_xy:
        if len(starts) == n_robots:
            break
        if all(math.hypot(x - sx, y - sy) >= spacing_m for sx, sy, _ in starts):
            starts.append((float(x), float(y), float(rng.uniform(-math.pi, math.pi))))
    return len(starts) == n_robots


def _pick_in_main_region(
    labels: np.ndarray, sizes: np.ndarray, candidates: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """A seeded pick among candidate cells (rows of (row, col)) in the largest drivable region
    (labels and sizes of gridmap.scoring.drivable_regions) that holds any of them: on a real
    plan the building, not a room whose door the plan draws shut. A first draw among all
    candidates is kept when it lies there, so worlds of one region (the generators) keep the
    starts they always had."""
    pick = candidates[int(rng.integers(len(candidates)))]
    label_of = labels[candidates[:, 0], candidates[:, 1]]
    held = np.unique(label_of[label_of > 0])
    if held.size == 0:
        raise ValueError("no candidate start lies where the robot centre can drive")
    main = held[np.argmax(sizes[held])]
    if labels[pick[0], pick[1]] == main:
        return pick
    inside = candidates[label_of == main]
    return inside[int(rng.integers(len(inside)))]


def depot_starts(
    truth: TruthRaster, n_robots: int, seed: int, robot_radius_m: float, spacing_m: float = 0.8
) -> list[tuple[float, float, float]]:
    """Seeded start poses: a depot point with clearance in the world's largest drivable
    region, the robots placed around it."""
    if n_robots < 1:
        raise ValueError(f"need at least one robot, got {n_robots}")
    rng = np.random.default_rng([seed, 0xDE907])
    clear = truth.clearance_m()
    res = truth.resolution_m
    candidates = np.argwhere(clear >= max(1.0, robot_radius_m + 0.6))
    if candidates.size == 0:
        candidates = np.argwhere(clear >= robot_radius_m + 0.15)
    if candidates.size == 0:
        raise ValueError("the world has no place with room for a robot")
    labels, sizes = drivable_regions(truth, robot_radius_m + 0.1)
    r, c = _pick_in_main_region(labels, sizes, candidates, rng)
    depot = ((c + truth.i0 + 0.5) * res, (r + truth.j0 + 0.5) * res)
    region = labels == labels[r, c]
    ok = np.argwhere(region & (clear >= robot_radius_m + 0.15))
    xy = (ok[:, ::-1] + [truth.i0 + 0.5, truth.j0 + 0.5]) * res
    order = np.argsort(np.hypot(xy[:, 0] - depot[0], xy[:, 1] - depot[1]), kind="stable")
    starts: list[tuple[float, float, float]] = []
    if _place_apart(xy[order], starts, spacing_m, n_robots, rng):
        return starts
    raise ValueError(f"no room for {n_robots} robots around the depot at {depot}")
