"""Global alignment of two occupancy maps over x, y and rotation: branch and bound over
precomputed max grids (Cartographer's fast correlative matcher, applied map to map), on a coarse
pyramid level, with a work budget counted in point lookups so results are deterministic.

Points of the source map's occupied cells are placed into the target's smoothed occupancy field;
the score of a pose is the mean field value at the points (0..1), less a penalty for each point
on the target's open floor when one is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from fleetmap.gridmap.matching import gauss_newton, smooth_occupancy

# From this many rotation steps on (a source reaching about 65 m from its centroid at 0.2 m),
# rotations share the upper nodes of the search. Measured on segment maps of the shared logs
# (the first third against the second, corrected poses): a 240 x 272 m campus pair ran out of the
# 3e9-lookup budget in 32 s with a tree per rotation and finished in 18 s grouped; indoor pairs
# (intel, aces, freiburg-079) did 0.3-1.9x the lookups grouped, so they keep a tree each.
GROUPED_ROTATIONS = 2048

# The refinement's fields, coarse to fine [cells]. On one cell's blur alone Gauss-Newton
# stops short when it starts a coarse cell and a rotation step off (the search's precision):
# on the freiburg-campus replay's maps (corrected poses), from starts 0.2 m and 0.5 deg off,
# up to 1.0 m from the truth; the wider field first brings every start to one pose, 0.05 m
# from it. Every source cell counts: a large map's rotation is pinned by its far walls, and
# 3000 of its 16,000 cells left that pair 0.085 m off from the true pose itself.
REFINE_SIGMAS_CELLS = (2.0, 1.0)


@dataclass(frozen=True)
class Alignment:
    """T_target_source as (x [m], y [m], yaw [rad]) with its score and the best score of any
    hypothesis outside the exclusion zone around it (for the margin gate)."""

    T: tuple[float, float, float]
    score: float
    second_score: float | None  # None: nothing outside the zone came within min_margin
    work: int  # point lookups spent
    exhausted: bool  # the budget ran out before the search was complete


def max_pool(occupied: np.ndarray, factor: int) -> np.ndarray:
    """Coarsen a boolean occupancy raster: a coarse cell is occupied if any fine cell is."""
    h, w = occupied.shape
    H, W = -(-h // factor), -(-w // factor)
    pad = np.zeros((H * factor, W * factor), dtype=bool)
    pad[:h, :w] = occupied
    return pad.reshape(H, factor, W, factor).any(axis=(1, 3))


def precompute_max_grids(field: np.ndarray, levels: int) -> np.ndarray:
    """(levels, H + 2^(levels+1), W + 2^(levels+1)) stack: level h holds, at (r, c), the max of
    field over rows r - 2^h + 1 .. r and columns c - 2^h + 1 .. c (offset by the padding), so a
    node covering translations [x, x + 2^h) x [y, y + 2^h) is bounded by one lookup per point.

    The field is padded on both sides: a window that reaches past the field's far edge still
    sees the cells it overlaps (without the far padding such points counted 0 and the bound
    was no bound: true matches near the far edges were pruned)."""
    h, w = field.shape
    pad = 1 << levels
    out = np.zeros((levels + 1, h + 2 * pad, w + 2 * pad))
    base = np.zeros((h + 2 * pad, w + 2 * pad))
    base[pad : pad + h, pad : pad + w] = field
    out[0] = base
    for lv in range(1, levels + 1):
        s = 1 << (lv - 1)
        prev = out[lv - 1]
        a = prev.copy()
        a[:, s:] = np.maximum(prev[:, s:], prev[:, :-s])
        b = a.copy()
        b[s:, :] = np.maximum(a[s:, :], a[:-s, :])
        out[lv] = b
    return out


@njit(cache=True)
def _bound(grids, level, pr, pc, dy, dx, pad):
    """Mean over points of the level max grid at (point + offset + 2^level - 1)."""
    g = grids[level]
    H, W = g.shape
    span = (1 << level) - 1
    total = 0.0
    for k in range(pr.shape[0]):
        r = pr[k] + dy + span + pad
        c = pc[k] + dx + span + pad
        if 0 <= r < H and 0 <= c < W:
            total += g[r, c]
    return total / pr.shape[0]


def rotation_groups(
    rot_r: np.ndarray, rot_c: np.ndarray, max_spread: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotations in groups of 2^g consecutive steps, g = 0, 1, ... while no point's cell offsets
    spread over more than max_spread cells within a group: per group and point the smallest row
    and column offset over its rotations, and per group the largest spread (a point's cells over
    the group lie within spread + 1 cells of its smallest offsets). Level g's groups are rows
    first[g] .. first[g + 1] of the stacked arrays.

    rot_r, rot_c : (rotations, points) cell offsets of each point at each rotation.
    Returns (first (levels + 1,), min_r, min_c (groups, points), spread (groups,))."""
    min_r, min_c, spread = [rot_r], [rot_c], [np.zeros(rot_r.shape[0], np.int64)]
    max_r, max_c = rot_r, rot_c
    while min_r[-1].shape[0] > 1:
        n = min_r[-1].shape[0]
        pair = np.minimum(np.arange(1, n + 1, 2), n - 1)  # group k: groups 2k and 2k + 1 below
        lo_r = np.minimum(min_r[-1][::2], min_r[-1][pair])
        lo_c = np.minimum(min_c[-1][::2], min_c[-1][pair])
        hi_r = np.maximum(max_r[::2], max_r[pair])
        hi_c = np.maximum(max_c[::2], max_c[pair])
        wide = np.maximum(hi_r - lo_r, hi_c - lo_c).max(axis=1)
        if wide.max() > max_spread:
            break
        min_r.append(lo_r)
        min_c.append(lo_c)
        spread.append(wide)
        max_r, max_c = hi_r, hi_c
    first = np.concatenate([[0], np.cumsum([a.shape[0] for a in min_r])]).astype(np.int64)
    return first, np.concatenate(min_r), np.concatenate(min_c), np.concatenate(spread)


@njit(cache=True)
def _grid_level(size: int) -> int:
    """The smallest level whose max windows (2^level cells) span size cells."""
    lv = 0
    while (1 << lv) < size:
        lv += 1
    return lv


@njit(cache=True)
def _node_bound(grids, first, min_r, min_c, spread, g, k, lv, dy, dx, pad):
    """Upper bound of the score over rotation group k of level g and offsets [dy, dy + 2^lv) x
    [dx, dx + 2^lv): each point's cells lie in a window of 2^lv + spread cells."""
    row = first[g] + k
    return _bound(grids, _grid_level((1 << lv) + spread[row]), min_r[row], min_c[row], dy, dx, pad)


@njit(cache=True)
def _branch_and_bound(
    grids,
    root_level,
    pad,
    first,
    min_r,
    min_c,
    spread,
    group_levels,
    n_rot,
    dy_lo,
    dy_hi,
    dx_lo,
    dx_hi,
    min_score,
    budget,
    ex_t,
    ex_dy,
    ex_dx,
    ex_cells,
    ex_rot,
):
    """Best leaf (rotation index, dy, dx, score) over all rotations and offsets.

    A node is a group of 2^g consecutive rotations and a block of 2^lv x 2^lv offsets; it is
    split in rotation while its points spread over more than half as many cells across the
    group as the block is wide, else in translation, down to one rotation and one offset (the
    exact score). Roots (groups of 2^group_levels rotations, blocks of 2^root_level) are taken best
    bound first, each searched depth first with children in bound order, so good leaves come
    early and prune the rest; rotations share the nodes where their differences are below the
    block size. Leaves within ex_cells and ex_rot rotation steps of (ex_t, ex_dy, ex_dx) are
    skipped when ex_t >= 0. Returns (t, dy, dx, score, work, complete).
    """
    n_pts = min_r.shape[1]
    n_groups = first[group_levels + 1] - first[group_levels]
    step = 1 << root_level
    ny = (dy_hi - dy_lo) // step + 1
    nx = (dx_hi - dx_lo) // step + 1
    n_roots = n_groups * ny * nx
    root_b = np.empty(n_roots)
    for k in range(n_groups):
        for a in range(ny):
            for b in range(nx):
                root_b[(k * ny + a) * nx + b] = _node_bound(
                    grids,
                    first,
                    min_r,
                    min_c,
                    spread,
                    group_levels,
                    k,
                    root_level,
                    dy_lo + a * step,
                    dx_lo + b * step,
                    pad,
                )
    work = n_roots * n_pts
    order = np.argsort(-root_b)
    best_t, best_dy, best_dx, best = -1, 0, 0, min_score
    cap = 4 * (root_level + group_levels + 2)
    st_g = np.empty(cap, np.int64)
    st_k = np.empty(cap, np.int64)
    st_y = np.empty(cap, np.int64)
    st_x = np.empty(cap, np.int64)
    st_l = np.empty(cap, np.int64)
    st_b = np.empty(cap, np.float64)
    cb = np.empty(4)
    cg = np.empty(4, np.int64)
    ck = np.empty(4, np.int64)
    cy = np.empty(4, np.int64)
    cx = np.empty(4, np.int64)
    for root in order:
        if root_b[root] <= best:
            break  # sorted: no later root can beat the best leaf
        if work > budget:
            return best_t, best_dy, best_dx, best, work, False
        st_g[0], st_k[0] = group_levels, root // (ny * nx)
        st_y[0], st_x[0] = dy_lo + ((root // nx) % ny) * step, dx_lo + (root % nx) * step
        st_l[0], st_b[0] = root_level, root_b[root]
        sp = 1
        while sp > 0:
            sp -= 1
            g, k, y, x, lv, bb = st_g[sp], st_k[sp], st_y[sp], st_x[sp], st_l[sp], st_b[sp]
            if bb <= best:
                continue
            if g == 0 and lv == 0:
                if ex_t >= 0:
                    dt = abs(k - ex_t)
                    dt = min(dt, n_rot - dt)
                    if dt <= ex_rot and (y - ex_dy) ** 2 + (x - ex_dx) ** 2 <= ex_cells * ex_cells:
                        continue
                best, best_t, best_dy, best_dx = bb, k, y, x
                continue
            n = 0
            if g > 0 and (lv == 0 or 2 * spread[first[g] + k] > (1 << lv)):
                for half in range(2):  # split the rotations
                    kk = 2 * k + half
                    if kk < first[g] - first[g - 1]:
                        cg[n], ck[n], cy[n], cx[n] = g - 1, kk, y, x
                        cb[n] = _node_bound(
                            grids, first, min_r, min_c, spread, g - 1, kk, lv, y, x, pad
                        )
                        n += 1
                nl = lv
            else:
                half = 1 << (lv - 1)
                for q in range(4):  # split the offsets
                    cg[n], ck[n], cy[n], cx[n] = g, k, y + (q // 2) * half, x + (q % 2) * half
                    cb[n] = _node_bound(
                        grids, first, min_r, min_c, spread, g, k, lv - 1, cy[n], cx[n], pad
                    )
                    n += 1
                nl = lv - 1
            work += n * n_pts
            idx = np.argsort(cb[:n])  # push the best last so it pops first
            for q in idx:
                if cb[q] > best and cy[q] <= dy_hi and cx[q] <= dx_hi:
                    st_g[sp], st_k[sp], st_y[sp], st_x[sp] = cg[q], ck[q], cy[q], cx[q]
                    st_l[sp], st_b[sp] = nl, cb[q]
                    sp += 1
    return best_t, best_dy, best_dx, best, work, True


def align(
    source_occ: np.ndarray,
    source_i0: int,
    source_j0: int,
    target_occ: np.ndarray,
    target_i0: int,
    target_j0: int,
    res_m: float,
    coarse_factor: int = 4,
    max_points: int = 800,
    rotation_step_rad: float | None = None,
    min_score: float = 0.2,
    min_margin: float = 0.1,
    budget: int = 4_000_000_000,
    exclusion_m: float = 1.0,
    exclusion_rad: float = math.radians(10.0),
    sigma_cells: float = 1.0,
    target_free: np.ndarray | None = None,
    free_penalty: float = 0.0,
) -> Alignment:
    """Search T_target_source over every rotation and every translation that overlaps.

    source_occ, target_occ : (H, W) bool occupied cells of each map, row 0 at the lowest y;
    array cell (0, 0) of each is lattice cell (i0, j0) of its own frame, at res_m.
    target_free, free_penalty : the target's cells firmly free (as target_occ); a source point
    on a coarse cell all of whose cells are, and beside no occupied coarse cell, scores
    -free_penalty instead of 0 (a wall drawn across the other map's open floor is evidence
    against the pose, not merely none for it).
    Returns the best pose at the coarse level's precision (one coarse cell, one rotation step).
    """
    if source_occ.sum() < 10 or target_occ.sum() < 10:
        raise ValueError("both maps need at least 10 occupied cells to align")
    cres = res_m * coarse_factor
    src = max_pool(source_occ, coarse_factor)
    tgt = max_pool(target_occ, coarse_factor)
    field = smooth_occupancy(tgt, sigma_cells)
    if target_free is not None and free_penalty > 0:
        if target_free.shape != target_occ.shape:
            raise ValueError(
                f"target_free of shape {target_free.shape}, not target_occ's {target_occ.shape}"
            )
        field = field - free_penalty * open_floor(target_free, tgt, coarse_factor)
    # Source points: coarse occupied cell centres in the source frame [m], evenly thinned.
    rr, cc = np.nonzero(src)
    keep = np.linspace(0, rr.size - 1, min(max_points, rr.size)).astype(np.int64)
    sx = (cc[keep] + 0.5) * cres + source_i0 * res_m
    sy = (rr[keep] + 0.5) * cres + source_j0 * res_m
    r_max = float(np.max(np.hypot(sx - sx.mean(), sy - sy.mean()))) + cres
    if rotation_step_rad is None:  # the far points move at most one coarse cell per step
        rotation_step_rad = math.acos(max(-1.0, 1 - cres * cres / (2 * r_max * r_max)))
    n_rot = int(math.ceil(2 * math.pi / rotation_step_rad))
    thetas = np.arange(n_rot) * (2 * math.pi / n_rot)
    # Rotate about the source centroid; offsets (dx, dy) put the centroid at target coarse cell
    # (dx, dy), so a point's target cell is floor(rotated relative point / cres) + offset.
    mx, my = sx.mean(), sy.mean()
    tx0, ty0 = target_i0 * res_m, target_j0 * res_m
    rot_r = np.empty((n_rot, keep.size), np.int64)
    rot_c = np.empty((n_rot, keep.size), np.int64)
    for t, th in enumerate(thetas):
        c, s = math.cos(th), math.sin(th)
        x = c * (sx - mx) - s * (sy - my)
        y = s * (sx - mx) + c * (sy - my)
        rot_c[t] = np.floor(x / cres).astype(np.int64)
        rot_r[t] = np.floor(y / cres).astype(np.int64)
    h, w = field.shape
    levels = max(1, int(math.ceil(math.log2(max(h, w)))) - 2)
    if n_rot >= GROUPED_ROTATIONS:
        # Roots are blocks of 2^(levels - 1) offsets over groups of rotations whose points
        # spread over at most as many cells: 2^levels-cell windows, the top grid, bound them.
        root_level = levels - 1
        first, min_r, min_c, spread = rotation_groups(rot_r, rot_c, 1 << root_level)
    else:  # each rotation a tree of its own, blocks of 2^levels at the roots
        root_level = levels
        first, min_r, min_c, spread = rotation_groups(rot_r, rot_c, 0)
    group_levels = first.size - 2
    grids = precompute_max_grids(field, levels)
    pad = 1 << levels
    # Offsets that put the cloud's centroid anywhere over the target.
    dy_lo, dy_hi, dx_lo, dx_hi = 0, h, 0, w
    ex_cells = exclusion_m / cres
    ex_rot = int(exclusion_rad / (2 * math.pi / n_rot))
    search = (
        grids,
        root_level,
        pad,
        first,
        min_r,
        min_c,
        spread,
        group_levels,
        n_rot,
        dy_lo,
        dy_hi,
        dx_lo,
        dx_hi,
    )
    t, dy, dx, best, work, done = _branch_and_bound(
        *search, min_score, budget, -1, 0, 0, ex_cells, ex_rot
    )
    if t < 0:
        return Alignment((0.0, 0.0, 0.0), 0.0, 0.0, int(work), not done)
    T = _source_pose(thetas[t], dy, dx, cres, tx0, ty0, mx, my)
    if not done:  # out of budget: the attempt fails whatever the runner-up; spare its search
        return Alignment(T, float(best), 0.0, int(work), True)
    # The runner-up only matters if it comes within min_margin of the best: search above that.
    t2, _, _, second, work2, done2 = _branch_and_bound(
        *search, best - min_margin, budget, t, dy, dx, ex_cells, ex_rot
    )
    return Alignment(
        T, float(best), float(second) if t2 >= 0 else None, int(work + work2), not done2
    )


def open_floor(free: np.ndarray, coarse_occupied: np.ndarray, factor: int) -> np.ndarray:
    """1.0 on coarse cells whose every cell is free and that touch no occupied coarse cell,
    else 0.0 (on the coarse lattice of max_pool(., factor))."""
    from scipy import ndimage  # here: see window_maxima

    h, w = free.shape
    H, W = -(-h // factor), -(-w // factor)
    pad = np.zeros((H * factor, W * factor), dtype=bool)
    pad[:h, :w] = free
    all_free = pad.reshape(H, factor, W, factor).all(axis=(1, 3))
    near_wall = ndimage.binary_dilation(coarse_occupied, np.ones((3, 3), dtype=bool))
    return (all_free & ~near_wall).astype(np.float64)


def _source_pose(
    theta: float, dy: int, dx: int, cres: float, tx0: float, ty0: float, mx: float, my: float
) -> tuple[float, float, float]:
    """T_target_source of a leaf: the source centroid (mx, my), rotated by theta, lands at
    coarse cell (dx, dy) of the target (whose cell 0 is at (tx0, ty0)) [m]."""
    c, s = math.cos(theta), math.sin(theta)
    return (
        dx * cres + tx0 - (c * mx - s * my),
        dy * cres + ty0 - (s * mx + c * my),
        (theta + math.pi) % (2 * math.pi) - math.pi,
    )


def refine(
    T: tuple[float, float, float],
    source_occ: np.ndarray,
    source_i0: int,
    source_j0: int,
    target_occ: np.ndarray,
    target_i0: int,
    target_j0: int,
    res_m: float,
    sigmas_cells: tuple[float, ...] = REFINE_SIGMAS_CELLS,
    iterations: int = 30,
) -> tuple[float, float, float]:
    """Levenberg-Marquardt refinement of T_target_source at full resolution, over every
    occupied source cell, on the target's field blurred by each of sigmas_cells in turn."""
    rr, cc = np.nonzero(source_occ)
    px = (cc + 0.5 + source_i0).astype(np.float64)  # source frame, in cells
    py = (rr + 0.5 + source_j0).astype(np.float64)
    x = T[0] / res_m - target_i0
    y = T[1] / res_m - target_j0
    th = T[2]
    for sigma in sigmas_cells:
        field = smooth_occupancy(target_occ, sigma)
        x, y, th = gauss_newton(field, px, py, x, y, th, iterations)
    return (
        (x + target_i0) * res_m,
        (y + target_j0) * res_m,
        (th + math.pi) % (2 * math.pi) - math.pi,
    )


@dataclass(frozen=True)
class Ambiguity:
    """How well T and its best rival fit when each is scored only where it overlaps.

    score : mean target field at the source points that land on known target cells, at T.
    overlap : how many source points land there, at T.
    rival_score, rival_overlap, rival_pose : the same for the best pose outside the exclusion
        zone around T with at least min_overlap_share x overlap points on known cells (None
        when there is none).
    """

    score: float
    overlap: int
    rival_score: float | None
    rival_overlap: int
    rival_pose: tuple[float, float, float] | None


def overlap_ambiguity(
    T: tuple[float, float, float],
    source_occ: np.ndarray,
    source_i0: int,
    source_j0: int,
    target_occ: np.ndarray,
    target_known: np.ndarray,
    target_i0: int,
    target_j0: int,
    res_m: float,
    coarse_factor: int = 4,
    max_points: int = 800,
    rotation_steps: int = 2,
    exclusion_m: float = 1.0,
    exclusion_rad: float = math.radians(10.0),
    min_overlap_share: float = 0.5,
    sigma_cells: float = 1.0,
    dismissed: tuple[tuple[float, float, float], ...] = (),
) -> Ambiguity:
    """Score T and its rivals by the mean field over the source points that land on known
    target cells, not over all of them. The search's score (align) counts a point that falls
    outside the target's map as a miss, so of two poses that both fit, the one overlapping
    more wins: in a row of identical rooms a map placed one room along overlaps more and beats
    the true pose by a margin. Normalised by the overlap, both fit equally well, and the match
    is seen to be ambiguous.

    Rivals: every translation (by FFT correlation, on the coarse level) at rotations of T's
    and of its three quarter turns (buildings repeat along their axes), each within
    rotation_steps steps of the search's rotation step; none within the exclusion zone of T
    or of a dismissed pose (a rival the caller has already ruled out).
    """
    from scipy.signal import correlate  # here: only the merger's gate needs it

    cres = res_m * coarse_factor
    known = max_pool(target_known.astype(bool), coarse_factor).astype(np.float64)
    # The blurred field reaches past the known cells; a point there is counted in neither sum.
    field = smooth_occupancy(max_pool(target_occ, coarse_factor), sigma_cells) * known
    rr, cc = np.nonzero(max_pool(source_occ, coarse_factor))
    keep = np.linspace(0, rr.size - 1, min(max_points, rr.size)).astype(np.int64)
    sx = (cc[keep] + 0.5) * cres + source_i0 * res_m
    sy = (rr[keep] + 0.5) * cres + source_j0 * res_m
    tx0, ty0 = target_i0 * res_m, target_j0 * res_m

    def at_pose(x: float, y: float, th: float) -> tuple[float, int]:
        c, s = math.cos(th), math.sin(th)
        col = np.floor((c * sx - s * sy + x - tx0) / cres).astype(np.int64)
        row = np.floor((s * sx + c * sy + y - ty0) / cres).astype(np.int64)
        h, w = field.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        on = np.zeros(sx.size, bool)
        on[inside] = known[row[inside], col[inside]] > 0
        n = int(on.sum())
        return (float(field[row[on], col[on]].sum()) / n if n else 0.0), n

    score, overlap = at_pose(*T)
    mx, my = sx.mean(), sy.mean()
    r_max = float(np.max(np.hypot(sx - mx, sy - my))) + cres
    step = math.acos(max(-1.0, 1 - cres * cres / (2 * r_max * r_max)))
    best = (None, 0, None)
    for quarter in range(4):
        for k in range(-rotation_steps, rotation_steps + 1):
            th = T[2] + quarter * math.pi / 2 + k * step
            rival = _best_translation(
                th,
                sx - mx,
                sy - my,
                field,
                known,
                cres,
                tx0,
                ty0,
                mx,
                my,
                (T, *dismissed),
                exclusion_m,
                exclusion_rad,
                max(1, math.ceil(min_overlap_share * overlap)),
                correlate,
            )
            if rival is not None and (best[0] is None or rival[0] > best[0]):
                best = rival
    return Ambiguity(score, overlap, best[0], best[1], best[2])


def _best_translation(
    th,
    rel_x,
    rel_y,
    field,
    known,
    cres,
    tx0,
    ty0,
    mx,
    my,
    excluded,
    exclusion_m,
    exclusion_rad,
    min_overlap,
    correlate,
):
    """(score, overlap, pose) of the best overlap-normalised translation at rotation th, outside
    the exclusion zones around the excluded poses; None when no translation overlaps
    min_overlap points."""
    c, s = math.cos(th), math.sin(th)
    pc = np.floor((c * rel_x - s * rel_y) / cres).astype(np.int64)
    pr = np.floor((s * rel_x + c * rel_y) / cres).astype(np.int64)
    r0, c0 = int(pr.min()), int(pc.min())
    image = np.zeros((int(pr.max()) - r0 + 1, int(pc.max()) - c0 + 1))
    np.add.at(image, (pr - r0, pc - c0), 1.0)
    num = correlate(field, image, mode="full", method="fft")
    den = np.rint(correlate(known, image, mode="full", method="fft"))
    # Entry (a, b) puts image cell (0, 0) on target cell (a - H + 1, b - W + 1), a point of
    # image cell (pr - r0, pc - c0) on that plus it: the centroid's coarse offset (align's dy,
    # dx, a point landing on floor(rotated / cres) + offset) is that less (r0, c0).
    dy = np.arange(num.shape[0])[:, None] - (image.shape[0] - 1) - r0
    dx = np.arange(num.shape[1])[None, :] - (image.shape[1] - 1) - c0
    x = dx * cres + tx0 - (c * mx - s * my)
    y = dy * cres + ty0 - (s * mx + c * my)
    ok = den >= min_overlap
    for T in excluded:
        dth = abs((th - T[2] + math.pi) % (2 * math.pi) - math.pi)
        if dth <= exclusion_rad:
            ok &= np.hypot(x - T[0], y - T[1]) > exclusion_m
    if not ok.any():
        return None
    norm = np.where(ok, num / np.maximum(den, 1.0), -1.0)
    a, b = np.unravel_index(int(np.argmax(norm)), norm.shape)
    pose = (float(x[0, b]), float(y[a, 0]), (th + math.pi) % (2 * math.pi) - math.pi)
    return float(norm[a, b]), int(den[a, b]), pose
