"""Path costs on grids: a traversal cost map and an 8-connected Dijkstra / A* kernel."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.distance import distance_cells, lower_envelope

LETHAL = np.inf


def coarsen_classes(classes: np.ndarray, factor: int) -> np.ndarray:
    """Downsample a class map by an integer factor: occupied if any cell is, else free if any is.

    The array is padded with UNKNOWN to a multiple of factor. With UNKNOWN < FREE < OCCUPIED
    that rule is the maximum of each block: factor^2 element-wise maxima of strided views,
    several times faster than a loop that divides every index by the factor.
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    if factor == 1:
        return classes.copy()
    h, w = classes.shape
    H, W = -(-h // factor), -(-w // factor)
    padded = np.full((H * factor, W * factor), UNKNOWN, dtype=np.uint8)
    padded[:h, :w] = classes
    out = padded[::factor, ::factor].copy()
    for a in range(factor):
        for b in range(factor):
            if a or b:
                np.maximum(out, padded[a::factor, b::factor], out=out)
    return out


assert UNKNOWN < FREE < OCCUPIED  # coarsen_classes takes the maximum


def obstacle_distance_m(occupied: np.ndarray, cell_m: float) -> np.ndarray:
    """Distance [m] from each cell centre to the nearest occupied cell's centre (inf if none)."""
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    return distance_cells(occupied) * cell_m


def coarse_obstacle_distance_m(
    occupied: np.ndarray, res_m: float, factor: int, max_m: float
) -> np.ndarray:
    """Distance [m] from each coarse cell's centre (blocks of factor x factor cells, the array
    padded as coarsen_classes pads it) to the nearest occupied fine cell's centre, inf beyond
    max_m. Measured on the fine cells, so coarsening does not widen obstacles: a coarse cell
    holding one occupied corner is a whole cell wide, and a 0.6 m door between two walls
    closed to a 0.4 m robot at 10 cm cells where it is open at 5 cm.

    Exact, as a distance transform separated by axes (Felzenszwalb & Huttenlocher): along
    each fine column the squared distance from every coarse centre's row to the nearest
    occupied cell, then along each coarse row the lower envelope of those parabolas at the
    coarse centres' columns. Squared distances are sums of squared multiples of 1/2, exact in
    floating point, so the result is the same float as a brute-force minimum."""
    H, W = -(-occupied.shape[0] // factor), -(-occupied.shape[1] // factor)
    out = np.full((H, W), np.inf)
    if occupied.any():
        _coarse_distances(np.ascontiguousarray(occupied, np.bool_), factor, res_m, max_m, out)
    return out


@njit(cache=True)
def _coarse_distances(occupied, factor, res_m, max_m, out):
    h, w = occupied.shape
    H, W = out.shape
    half = 0.5 * (factor - 1)  # a coarse centre's offset from its block's first fine centre
    # Column distances that alone put a centre beyond max_m are left out (inf), with a margin
    # of a cell for rounding: most columns lie far from any wall along most rows.
    beyond = (max_m / res_m + 1.0) ** 2
    # Pass 1: column[R, c] = squared distance from row R * factor + half to the nearest
    # occupied cell of fine column c, -1 if the column has none within reach.
    column = np.full((H, w), -1.0)
    last = np.full(w, -1, np.int64)  # the latest occupied row at or above, per column
    r = 0
    for R in range(H):
        y = R * factor + half
        while r < h and r <= y:
            for c in range(w):
                if occupied[r, c]:
                    last[c] = r
            r += 1
        for c in range(w):
            if last[c] >= 0 and (y - last[c]) ** 2 <= beyond:
                column[R, c] = (y - last[c]) ** 2
    last[:] = -1  # now the nearest occupied row at or below
    r = h - 1
    for R in range(H - 1, -1, -1):
        y = R * factor + half
        while r >= 0 and r >= y:
            for c in range(w):
                if occupied[r, c]:
                    last[c] = r
            r -= 1
        for c in range(w):
            if last[c] >= 0:
                d = (last[c] - y) ** 2
                if d <= beyond and (column[R, c] < 0 or d < column[R, c]):
                    column[R, c] = d
    # Pass 2, per coarse row: the lower envelope of the parabolas (x - c)^2 + column[R, c],
    # taken at x = C * factor + half.
    apex = np.empty(w, np.int64)
    bound = np.empty(w + 1)
    for R in range(H):
        f = column[R]
        k = lower_envelope(f, apex, bound)
        if k < 0:
            continue
        k = 0
        for C in range(W):
            x = C * factor + half
            while bound[k + 1] < x:
                k += 1
            p = apex[k]
            d = math.sqrt((x - p) ** 2 + f[p]) * res_m
            if d <= max_m:
                out[R, C] = d


def traversal_costs(
    classes: np.ndarray,
    res_m: float,
    factor: int,
    robot_radius_m: float,
    inflation_m: float,
    unknown_cost: float,
    inflated_cost: float = 8.0,
    near_wall_m: float = 0.6,
    near_wall_cost: float = 2.0,
) -> np.ndarray:
    """Cost per coarse cell entered (blocks of factor x factor cells of res_m), from a class map.

    inf where the robot would touch an obstacle (its centre within robot_radius_m plus half a
    fine cell of an occupied cell's centre, the discretisation), + inflated_cost up to
    inflation_m (passable, so a robot that is already close to a wall can still leave and
    narrow doors stay usable), a gradient up to near_wall_m, and x unknown_cost in cells that
    are unknown on the coarse map (coarsen_classes). Obstacle distances are measured from the
    coarse cells' centres to the fine occupied cells (coarse_obstacle_distance_m). Every finite
    cost is >= 1 (the A* heuristic needs it).

    Returns (ceil(H / factor), ceil(W / factor)) float64.
    """
    lethal_m = robot_radius_m + 0.5 * res_m
    # Only distances up to the widest band below matter; farther cells cost 1 either way.
    dist_m = coarse_obstacle_distance_m(
        classes == OCCUPIED, res_m, factor, max(near_wall_m, inflation_m, lethal_m)
    )
    coarse = coarsen_classes(classes, factor)
    cost = np.empty(coarse.shape, dtype=np.float64)
    _costs(
        coarse,
        dist_m,
        near_wall_m,
        near_wall_cost,
        inflation_m,
        inflated_cost,
        unknown_cost,
        lethal_m,
        cost,
    )
    return cost


@njit(cache=True)
def _costs(
    classes,
    dist_m,
    near_wall_m,
    near_wall_cost,
    inflation_m,
    inflated_cost,
    unknown_cost,
    lethal_m,
    cost,
):
    """traversal_costs' rule cell by cell (one pass; the same float operations in the same
    order as the array version it replaced, so the same costs)."""
    h, w = classes.shape
    for r in range(h):
        for c in range(w):
            d = dist_m[r, c]
            v = 1.0
            if d < near_wall_m:
                v += near_wall_cost * (near_wall_m - d) / near_wall_m
            if d <= inflation_m:
                v += inflated_cost
            if classes[r, c] == UNKNOWN:
                v *= unknown_cost
            if d <= lethal_m:
                v = LETHAL
            cost[r, c] = v


# A 4-ary min-heap of (key, cell) in two arrays: half the depth of a binary heap, and a node's
# four children share a cache line or two (with the skip of settled cells below, the Dijkstra
# ran 1.5-1.9x faster on the 40 x 30 m office).
@njit(cache=True)
def _heap_push(heap_key, heap_val, size, key, val):
    i = size
    while i > 0:
        p = (i - 1) >> 2
        if heap_key[p] <= key:
            break
        heap_key[i] = heap_key[p]
        heap_val[i] = heap_val[p]
        i = p
    heap_key[i] = key
    heap_val[i] = val
    return size + 1


@njit(cache=True)
def _heap_pop(heap_key, heap_val, size):
    key = heap_key[0]
    val = heap_val[0]
    size -= 1
    last_key = heap_key[size]
    last_val = heap_val[size]
    i = 0
    while True:
        child = 4 * i + 1
        if child >= size:
            break
        m = child
        m_key = heap_key[child]
        for j in range(child + 1, min(child + 4, size)):
            if heap_key[j] < m_key:
                m_key = heap_key[j]
                m = j
        if last_key <= m_key:
            break
        heap_key[i] = m_key
        heap_val[i] = heap_val[m]
        i = m
    heap_key[i] = last_key
    heap_val[i] = last_val
    return key, val, size


@njit(cache=True)
def _dijkstra(cost, start, goal, dist, parent):
    """8-connected shortest paths; edge cost = step length x mean cost of its two cells.

    Stops early when goal (flat index, or -1 for none) is settled (A* heuristic toward goal).
    """
    h, w = cost.shape
    n = h * w
    dist[:] = np.inf
    parent[:] = -1
    done = np.zeros(n, dtype=np.uint8)
    cap = 8 * n + 8
    heap_key = np.empty(cap, dtype=np.float64)
    heap_val = np.empty(cap, dtype=np.int64)
    size = 0
    gr = goal // w
    gc = goal % w
    dist[start] = 0.0
    size = _heap_push(heap_key, heap_val, size, 0.0, start)
    dr = (-1, -1, -1, 0, 0, 1, 1, 1)
    dc = (-1, 0, 1, -1, 1, -1, 0, 1)
    while size > 0:
        _, u, size = _heap_pop(heap_key, heap_val, size)
        if done[u]:
            continue
        done[u] = 1
        if u == goal:
            break
        ur = u // w
        uc = u % w
        cu = cost[ur, uc]
        for k in range(8):
            vr = ur + dr[k]
            vc = uc + dc[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            cv = cost[vr, vc]
            if not (cv < np.inf):
                continue
            v = vr * w + vc
            if done[v]:
                continue  # settled: no shorter way to it (every edge costs > 0)
            step = 1.4142135623730951 if (dr[k] != 0 and dc[k] != 0) else 1.0
            nd = dist[u] + step * 0.5 * (cu + cv)
            if nd < dist[v]:
                dist[v] = nd
                parent[v] = u
                key = nd
                if goal >= 0:
                    key += math.hypot(vr - gr, vc - gc)  # admissible: every cost >= 1
                if size < cap:
                    size = _heap_push(heap_key, heap_val, size, key, v)
    return dist


def shortest_costs(
    cost: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Path cost (in cell units) from start to every cell, or until goal is settled (then
    unsettled cells hold upper bounds or inf). Costs to many cells: costs_to_targets.

    A start cell of infinite cost is allowed (a robot inside the inflation zone can still leave).
    Returns (dist (H, W) float64, parent (H, W) int64 flat index or -1).
    """
    h, w = cost.shape
    if not (0 <= start_rc[0] < h and 0 <= start_rc[1] < w):
        raise ValueError(f"start {start_rc} outside the cost map {cost.shape}")
    goal = -1
    if goal_rc is not None:
        if not (0 <= goal_rc[0] < h and 0 <= goal_rc[1] < w):
            raise ValueError(f"goal {goal_rc} outside the cost map {cost.shape}")
        goal = goal_rc[0] * w + goal_rc[1]
    c = np.ascontiguousarray(cost, dtype=np.float64).copy()
    if not np.isfinite(c[start_rc]):
        c[start_rc] = 1.0
    dist = np.empty(h * w, dtype=np.float64)
    parent = np.empty(h * w, dtype=np.int64)
    _dijkstra(c, start_rc[0] * w + start_rc[1], goal, dist, parent)
    return dist.reshape(h, w), parent.reshape(h, w)


MAX_BUCKETS = 1 << 20  # costs_to_targets' bucket ring; traversal costs need a few dozen


def costs_to_targets(
    cost: np.ndarray, start_rc: tuple[int, int], targets: np.ndarray
) -> np.ndarray:
    """Path cost (in cell units) from start to every cell of the (H, W) bool mask targets:
    the same values as shortest_costs gives there, bit for bit, faster.

    Dial's buckets instead of a heap: every edge costs >= 1 (every finite cost is), so a cell
    whose cost lies in [b, b + 1) is final once every cell below b has been expanded, and the
    cells of one bucket need no order among them. Each cell's cost is the least over its
    neighbours of the same float expression as in _dijkstra, so any exact search order gives
    the same bits. Cells that are not targets hold upper bounds or inf; unreachable targets
    hold inf. A start cell of infinite cost is allowed.
    """
    h, w = cost.shape
    if not (0 <= start_rc[0] < h and 0 <= start_rc[1] < w):
        raise ValueError(f"start {start_rc} outside the cost map {cost.shape}")
    if targets.shape != cost.shape:
        raise ValueError(f"targets {targets.shape} and cost map {cost.shape} differ in shape")
    # A border of lethal cells: no neighbour needs a bounds check.
    padded = np.full((h + 2, w + 2), np.inf)
    padded[1:-1, 1:-1] = cost
    if not np.isfinite(padded[start_rc[0] + 1, start_rc[1] + 1]):
        padded[start_rc[0] + 1, start_rc[1] + 1] = 1.0
    finite = padded[np.isfinite(padded)]
    if finite.min() < 1.0:
        raise ValueError(f"costs_to_targets needs every finite cost >= 1, got {finite.min()}")
    flags = np.zeros((h + 2, w + 2), dtype=np.uint8)
    flags[1:-1, 1:-1] = targets
    # An edge costs at most sqrt(2) x the largest cost: that many buckets ahead, and one more,
    # rounded up to a power of two so a bucket's slot is a bit mask, not a division.
    n_buckets = 1 << (int(math.ceil(1.5 * finite.max())) + 2).bit_length()
    if n_buckets > MAX_BUCKETS:  # costs in the millions: the heap, with the same bits
        return shortest_costs(cost, start_rc)[0]
    dist = _dial(
        padded.ravel(),
        w + 2,
        (start_rc[0] + 1) * (w + 2) + start_rc[1] + 1,
        flags.ravel(),
        int(flags.sum()),
        n_buckets,
    )
    return dist.reshape(h + 2, w + 2)[1:-1, 1:-1].copy()


@njit(cache=True, nogil=True)  # nogil: the merger runs one search per robot side by side
def _dial(cost, w, start, targets, n_targets, n_buckets):
    """cost: flat, with a border of inf; w: its row length; n_buckets a power of two.
    Returns the flat costs."""
    n = cost.size
    dist = np.full(n, np.inf)
    head = np.full(n_buckets, -1, dtype=np.int64)  # bucket b & mask: its first entry
    mask = n_buckets - 1
    cap = 8 * n + 8
    entry_cell = np.empty(cap, dtype=np.int64)
    entry_key = np.empty(cap, dtype=np.float64)
    entry_next = np.empty(cap, dtype=np.int64)
    offsets = np.array((-w - 1, -w, -w + 1, -1, 1, w - 1, w, w + 1))
    # step * 0.5 of _dijkstra's expression, for the diagonal and the straight neighbours
    half_step = (
        np.array(
            (
                1.4142135623730951,
                1.0,
                1.4142135623730951,
                1.0,
                1.0,
                1.4142135623730951,
                1.0,
                1.4142135623730951,
            )
        )
        * 0.5
    )
    dist[start] = 0.0
    entry_cell[0], entry_key[0], entry_next[0] = start, 0.0, -1
    head[0] = 0
    entries = 1
    pending = 1
    b = 0
    while pending > 0:
        slot = b & mask
        while head[slot] >= 0:
            e = head[slot]
            head[slot] = entry_next[e]
            pending -= 1
            u = entry_cell[e]
            du = dist[u]
            if entry_key[e] != du:
                continue  # a stale entry of a cell whose cost fell since
            if targets[u]:
                n_targets -= 1
                if n_targets == 0:
                    return dist
            cu = cost[u]
            for k in range(8):
                v = u + offsets[k]
                cv = cost[v]
                if not (cv < np.inf):
                    continue
                nd = du + half_step[k] * (cu + cv)
                if nd < dist[v] and entries < cap:  # never true of an expanded cell
                    dist[v] = nd
                    s = int(nd) & mask  # int(nd) >= b + 1: never this bucket
                    entry_cell[entries], entry_key[entries] = v, nd
                    entry_next[entries] = head[s]
                    head[s] = entries
                    entries += 1
                    pending += 1
        b += 1
    return dist


def trace_path(parent: np.ndarray, goal_rc: tuple[int, int]) -> list[tuple[int, int]]:
    """Cells from the start to goal_rc following parents; empty when goal was not reached."""
    h, w = parent.shape
    flat = parent.ravel()
    u = goal_rc[0] * w + goal_rc[1]
    path = [u]
    while flat[u] >= 0:
        u = int(flat[u])
        path.append(u)
        if len(path) > h * w:
            raise RuntimeError("parent array holds a cycle")
    if len(path) == 1:
        return []
    return [(p // w, p % w) for p in reversed(path)]
