"""Global map alignment on real map pieces cut from the logs (branch and bound + refinement)."""

import math

import numpy as np
import pytest
from scipy import ndimage

from fleetmap.gridmap import alignment
from fleetmap.gridmap.alignment import align, precompute_max_grids, refine, rotation_groups
from fleetmap.gridmap.cells import OCCUPIED, classify
from fleetmap.gridmap.grid import Grid, GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.gridmap.transform import apply, compose, invert
from fleetmap.merger.clusters import gated_match
from fleetmap.merger.config import MergerConfig
from fleetmap.sim.carmen import flaser_angles, read_carmen
from fleetmap.sim.config import SimConfig
from fleetmap.sim.log_player import carmen_laser_log

CAP_M = 20.0


def _map(scans, T_frame_world):
    g = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    for s in scans:
        integ.integrate(
            g,
            *compose(T_frame_world, s.pose),
            np.minimum(s.ranges_m, CAP_M),
            flaser_angles(s.ranges_m.size),
            CAP_M,
        )
    return g, classify(g["value"], g["known"]) == OCCUPIED


@pytest.fixture(scope="module")
def intel(data_dir):
    return read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz").scans


@pytest.fixture(scope="module")
def aces(data_dir):
    return read_carmen(data_dir / "laser" / "aces" / "aces-corrected.log.gz").scans


def test_max_grids_bound_every_window_also_past_the_far_edges():
    field = np.random.default_rng(0).random((13, 17))
    grids = precompute_max_grids(field, 3)
    pad = 8
    for lv in range(4):
        w = 1 << lv
        for r in range(13 + w - 1):  # windows ending past the last row still see its cells
            for c in range(17 + w - 1):
                window = field[max(r - w + 1, 0) : r + 1, max(c - w + 1, 0) : c + 1]
                assert grids[lv, r + pad, c + pad] == window.max()


@pytest.mark.parametrize("overlap", [1.0, 0.3])
def test_pieces_whose_match_reaches_the_far_edges_are_found(data_dir, overlap):
    """Two pieces of the Intel map sharing their whole extent (or 30 % of it) in frames 135
    degrees apart: the true pose puts source points at the target's far edges, where a bound
    that ignored the far padding pruned the optimum (score 0, nothing found)."""
    from fleetmap.experiments.replay import reference_map
    from fleetmap.experiments.studies.align_vs_orb import pieces

    ref = reference_map(
        carmen_laser_log(
            read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz"), 1, "corrected"
        ),
        30.0,
        (0.0, 0.0, 0.0),
        30.0,
    )
    a, b, truth = pieces(ref, overlap, math.radians(135.0))
    occ_a = classify(a["value"], a["known"]) == OCCUPIED
    occ_b = classify(b["value"], b["known"]) == OCCUPIED
    found = align(occ_b, b.i0, b.j0, occ_a, a.i0, a.j0, 0.05, min_score=0.45)
    err = compose(invert(truth), found.T)
    assert found.score > 0.5
    assert math.hypot(err[0], err[1]) < 0.3 and abs(err[2]) < math.radians(3.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_known_transforms_of_real_map_pieces_are_recovered(intel, seed):
    rng = np.random.default_rng(seed)
    n = len(intel)
    T_true = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi))
    target, occ_t = _map(intel[: n // 2], (0.0, 0.0, 0.0))  # world frame
    source, occ_s = _map(intel[n // 3 :], invert(T_true))  # overlaps a sixth of the log
    a = align(occ_s, source.i0, source.j0, occ_t, target.i0, target.j0, 0.05)
    assert a.score >= 0.4 and a.second_score is None and not a.exhausted
    T = refine(a.T, occ_s, source.i0, source.j0, occ_t, target.i0, target.j0, 0.05)
    err = compose(invert(T_true), T)
    assert math.hypot(err[0], err[1]) < 0.05
    assert abs(err[2]) < math.radians(0.5)


@pytest.mark.slow
def test_maps_of_different_buildings_do_not_pass_the_gate(intel, aces):
    target, occ_t = _map(intel[:300], (0.0, 0.0, 0.0))
    source, occ_s = _map(aces[:200], (0.0, 0.0, 0.0))
    a = align(occ_s, source.i0, source.j0, occ_t, target.i0, target.j0, 0.05)
    # no clear winner: a runner-up far away scores within the margin, or nothing scores at all
    assert a.score < 0.4 or a.second_score is not None


def _as_layer(g):
    return Grid.of_arrays(g.spec, g.i0, g.j0, value=g["value"], known=g["known"])


@pytest.mark.slow
@pytest.mark.parametrize(("intel_part", "aces_part"), [(0, 0), (1, 0), (0, 1)])
def test_the_merge_gate_rejects_maps_of_different_buildings(intel, aces, intel_part, aces_part):
    """Thirds of the Intel and ACES logs (about as much as a robot maps before its first
    attempts) through the merger's own gate with its default settings."""
    ni, na = len(intel) // 3, len(aces) // 3
    target, _ = _map(intel[intel_part * ni : (intel_part + 1) * ni], (0.0, 0.0, 0.0))
    source, _ = _map(aces[aces_part * na : (aces_part + 1) * na], (0.0, 0.0, 0.0))
    match = gated_match(_as_layer(target), _as_layer(source), MergerConfig())
    assert match is not None and match.reason != ""


@pytest.mark.slow
@pytest.mark.parametrize("rotation_deg", [0.0, 90.0, 180.0])
def test_the_merge_gate_rejects_pieces_of_one_building_that_do_not_overlap(data_dir, rotation_deg):
    """Two disjoint pieces of the Intel map (the same kind of walls, doors and rooms, but no cell
    in common): similar structure is no match."""
    from fleetmap.experiments.replay import reference_map
    from fleetmap.experiments.studies.align_vs_orb import pieces

    ref = reference_map(
        carmen_laser_log(
            read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz"), 1, "corrected"
        ),
        30.0,
        (0.0, 0.0, 0.0),
        SimConfig().log_no_return_m,
    )
    a, b, _ = pieces(ref, 0.0, math.radians(rotation_deg))
    match = gated_match(a, b, MergerConfig())
    assert match is not None and match.reason != ""


def test_rotation_groups_hold_every_member_rotation_within_their_spread():
    rng = np.random.default_rng(4)
    n_rot, n_pts = 37, 50
    rot_r = np.cumsum(rng.integers(-1, 2, (n_rot, n_pts)), axis=0)
    rot_c = np.cumsum(rng.integers(-1, 2, (n_rot, n_pts)), axis=0)
    first, min_r, min_c, spread = rotation_groups(rot_r, rot_c, 8)
    assert first[1] == n_rot and spread.max() <= 8 and first.size > 3  # a few levels
    for g in range(first.size - 1):
        size = 1 << g
        for k in range(first[g + 1] - first[g]):
            members = slice(k * size, min((k + 1) * size, n_rot))
            row = first[g] + k
            assert (min_r[row] == rot_r[members].min(axis=0)).all()
            assert (min_c[row] == rot_c[members].min(axis=0)).all()
            assert spread[row] == max(
                (rot_r[members] - min_r[row]).max(), (rot_c[members] - min_c[row]).max()
            )


@pytest.mark.slow
def test_grouped_rotations_find_what_a_tree_per_rotation_finds(intel, monkeypatch):
    """The search sharing nodes among rotations (used for sources reaching far, on campus
    scales) is exact: on an Intel pair the same pose, score and runner-up, for a different
    number of lookups."""
    n = len(intel)
    T_true = (3.0, -2.0, 2.0)
    target, occ_t = _map(intel[: n // 2], (0.0, 0.0, 0.0))
    source, occ_s = _map(intel[n // 3 :], invert(T_true))
    args = (occ_s, source.i0, source.j0, occ_t, target.i0, target.j0, 0.05)
    per_rotation = align(*args, min_score=0.3, min_margin=0.4)
    monkeypatch.setattr(alignment, "GROUPED_ROTATIONS", 0)
    grouped = align(*args, min_score=0.3, min_margin=0.4)
    assert grouped.T == per_rotation.T and grouped.score == per_rotation.score
    assert per_rotation.second_score is not None  # the margin search found a runner-up
    assert grouped.second_score == per_rotation.second_score
    assert grouped.work != per_rotation.work


def _crop_known(truth, x0_m, x1_m):
    """Occupied cells of a truth raster, known only between x0_m and x1_m (a robot's map)."""
    res = truth.resolution_m
    occ = truth.occupied.copy()
    known = np.zeros(occ.shape, bool)
    known[:, round(x0_m / res) : round(x1_m / res)] = True
    return occ & known, known


@pytest.mark.parametrize("seed", [0, 1])
def test_one_room_along_in_identical_rooms_is_ambiguous_not_on_varied_rooms(seed):
    """Source: a map of the rooms between x = 8 and 16 m; target: a map of x 0-14 m, both
    in the world frame (true T = identity). In a row of identical rooms a pose some rooms
    along fits as well over its overlap as the truth over its own; in an office of varied
    rooms the truth stands out."""
    from fleetmap.gridmap.alignment import overlap_ambiguity
    from fleetmap.sim.worlds import make_office, make_repeated_office

    for make, ambiguous in ((make_repeated_office, True), (make_office, False)):
        truth = make((30.0, 20.0), seed)
        src, src_known = _crop_known(truth, 8.0, 16.0)
        tgt, tgt_known = _crop_known(truth, 0.0, 14.0)
        amb = overlap_ambiguity(
            (0.0, 0.0, 0.0), src, 0, 0, tgt, tgt_known, 0, 0, truth.resolution_m
        )
        assert amb.score > 0.8 and amb.rival_score is not None
        if ambiguous:
            assert amb.rival_score >= amb.score - 0.03
            # Along the corridor, by a whole number of rooms (3.5-5 m each).
            assert abs(amb.rival_pose[1]) < 0.3 and abs(amb.rival_pose[2]) < 0.05
            assert abs(amb.rival_pose[0]) > 3.0
        else:
            assert amb.rival_score < amb.score - 0.03


def _segment_map(log, k):
    """Segment k of a split log mapped at its corrected poses, in its own start frame."""
    from fleetmap.experiments.replay import integrate_scans

    g, seg = robot_grid(GridSpec(0.05)), log.segments[k]
    integrate_scans(g, ScanIntegrator(), log, seg.local, seg.ranges, 30.0, 0.0)
    return g


@pytest.mark.slow
def test_a_map_half_outside_the_other_is_found_by_the_coarse_search(data_dir):
    """The acapulco log's first and last thirds: 63 % of the last's known cells lie in the
    first's map, so over all its points the true pose scores 0.28, below align_min_score, and
    the search finds nothing; the coarse search finds it, and it passes the gate."""
    log = carmen_laser_log(
        read_carmen(data_dir / "laser" / "acapulco" / "acapulco-corrected.log.gz"), 3, "corrected"
    )
    target, source = _segment_map(log, 0), _segment_map(log, 2)
    truth = compose(invert(log.segments[0].start), log.segments[2].start)
    without = gated_match(target, source, MergerConfig(align_coarse_factor=0))
    assert without is not None and without.reason == "score"
    match = gated_match(target, source, MergerConfig())
    err = compose(invert(truth), match.T)
    assert match.reason == ""
    assert math.hypot(err[0], err[1]) < 0.10 and abs(err[2]) < math.radians(1.0)


def _drawn(cells: np.ndarray, i0: int, j0: int, segments: list, res: float = 0.05) -> None:
    """Mark the cells under straight segments ((x0, y0), (x1, y1)) [m] of a raster whose
    cell (0, 0) is lattice cell (i0, j0)."""
    for (x0, y0), (x1, y1) in segments:
        n = int(math.hypot(x1 - x0, y1 - y0) / (res / 4)) + 1
        x, y = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
        cells[np.floor(y / res).astype(int) - j0, np.floor(x / res).astype(int) - i0] = True


def _box(cx: float, cy: float, w: float, h: float) -> list:
    a, b, c, d = (
        (cx - w / 2, cy - h / 2),
        (cx + w / 2, cy - h / 2),
        (cx + w / 2, cy + h / 2),
        (cx - w / 2, cy + h / 2),
    )
    return [(a, b), (b, c), (c, d), (d, a)]


def test_walls_drawn_across_open_floor_count_against_a_pose():
    """The source map holds a box that the target holds too, and a 16 m wall that lies where
    the target knows nothing. Shifted 10 m, that wall fits the target's own long wall, which
    holds more points than the box: counted by walls alone, that shift wins. It also puts
    the box on floor the target saw open, and with that counted against it the true pose
    wins. (Walls run along the centres of the search's 0.2 m cells; the search places the
    source's centroid over the target's raster, which reaches where it knows nothing.)"""
    box = _box(10.1, 5.1, 4.0, 2.0)
    target = np.zeros((620, 440), dtype=bool)  # x -1..21 m, y -5..26 m
    _drawn(target, -20, -100, [((1.1, 0.1), (19.1, 0.1))] + box)
    free = np.zeros_like(target)
    free[110:600, 10:430] = True  # the floor the target saw, y 0.5..25 m
    free &= ~ndimage.binary_dilation(target, iterations=6)
    source = np.zeros((400, 440), dtype=bool)  # x -1..21 m, y -12..8 m
    _drawn(source, -20, -240, [((2.1, -9.9), (18.1, -9.9))] + box)
    maps = (source, -20, -240, target, -20, -100, 0.05)
    walls_only = align(*maps, min_score=0.15, min_margin=0.03)
    assert abs(walls_only.T[1] - 10.0) < 0.3  # the shift
    found = align(*maps, min_score=0.15, min_margin=0.03, target_free=free, free_penalty=1.0)
    assert math.hypot(found.T[0], found.T[1]) < 0.3 and abs(found.T[2]) < math.radians(2.0)
    assert found.score > 0.3 and found.second_score is None


@pytest.mark.slow
def test_a_small_overlap_in_a_building_of_look_alike_parts_is_found_and_passes(data_dir):
    """The orebro log's first and second thirds (corrected poses): over all its points the
    true pose scores below the first search's bound, and on coarse cells a pose 17 m off at
    90 deg scores as well as anything, so without the third search the attempt fails its
    margin (as when the maps have not grown since that search last failed); with it, the true
    pose passes every gate."""
    log = carmen_laser_log(
        read_carmen(data_dir / "laser" / "orebro" / "orebro-corrected.log.gz"), 3, "corrected"
    )
    target, source = _segment_map(log, 0), _segment_map(log, 1)
    truth = compose(invert(log.segments[0].start), log.segments[1].start)
    occupied = 10**9  # more than both maps hold: the third search waits for them to grow
    without = gated_match(target, source, MergerConfig(), open_floor_from=occupied)
    assert without is not None and without.reason == "margin" and not without.open_floor
    match = gated_match(target, source, MergerConfig())
    err = compose(invert(truth), match.T)
    assert match.open_floor and match.reason == ""
    assert math.hypot(err[0], err[1]) < 0.10 and abs(err[2]) < math.radians(1.0)


def test_refinement_converges_from_a_coarse_cell_off_among_small_obstacles():
    """A field of posts (trees, poles: one-cell obstacles), the source in a frame of its own,
    refined from starts a coarse cell (0.2 m) and a rotation step off, as the search leaves
    them: on one cell's blur alone a post a few cells from its twin pulls nothing, and some
    starts stop on a wrong post; the wider field first brings every one to the truth."""
    rng = np.random.default_rng(0)
    res = 0.05
    posts = rng.uniform(0.0, 40.0, size=(800, 2))

    def raster(x, y):
        i0, j0 = int(np.floor(x.min() / res)), int(np.floor(y.min() / res))
        c, r = np.floor(x / res).astype(int) - i0, np.floor(y / res).astype(int) - j0
        occ = np.zeros((r.max() + 1, c.max() + 1), bool)
        occ[r, c] = True
        return occ, i0, j0

    T_true = (5.0, 3.0, 0.4)
    occ_t, ti0, tj0 = raster(posts[:, 0], posts[:, 1])
    occ_s, si0, sj0 = raster(*apply(invert(T_true), posts[:, 0], posts[:, 1]))
    stuck = 0
    for _ in range(20):
        start = compose(
            T_true,
            (rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), math.radians(rng.uniform(-0.5, 0.5))),
        )
        args = (start, occ_s, si0, sj0, occ_t, ti0, tj0, res)
        err = compose(invert(T_true), refine(*args))
        assert math.hypot(err[0], err[1]) < 0.01 and abs(err[2]) < math.radians(0.02)
        one = compose(invert(T_true), refine(*args, sigmas_cells=(1.0,)))
        stuck += math.hypot(one[0], one[1]) > 0.05
    assert stuck > 0  # the single fine field leaves some (2 of these 20)


def _layer_of_truth(truth, x0_m, x1_m):
    """A robot's layer of a truth raster seen between x0_m and x1_m: walls and floor known,
    both firmly (as seen many times)."""
    occ, known = _crop_known(truth, x0_m, x1_m)
    value = np.where(occ, 60, -60).astype(np.int16) * known
    return Grid.of_arrays(
        GridSpec(truth.resolution_m), truth.i0, truth.j0, value=value, known=known.astype(np.uint8)
    )


def test_a_rival_whose_walls_cross_open_floor_leaves_the_match_unambiguous():
    """Target: the rooms from x = 6 m to the building's east end; source: the whole building
    (a robot that explored it all), true T the identity. Over their overlaps a pose some rooms
    along fits as well as the truth, but there the source's end walls cross the target's open
    floor: that rival is ruled out and the match passes at the truth; weighed blind to
    conflicts (an unreachable ratio) it is ambiguous. Maps of a few rooms each, whose found
    pose is two rooms off, stay ambiguous: the truth, their rival, crosses no floor either."""
    from fleetmap.sim.worlds import make_repeated_office

    truth = make_repeated_office((30.0, 20.0), 2)
    target, source = _layer_of_truth(truth, 6.0, 30.0), _layer_of_truth(truth, 0.0, 30.0)
    match = gated_match(target, source, MergerConfig())
    assert match is not None and match.reason == ""
    assert math.hypot(match.T[0], match.T[1]) < 0.10 and abs(match.T[2]) < math.radians(0.5)
    blind = gated_match(target, source, MergerConfig(align_rival_conflict_ratio=1e9))
    assert blind is not None and blind.reason == "ambiguous"
    parts = gated_match(
        _layer_of_truth(truth, 0.0, 24.0), _layer_of_truth(truth, 6.0, 30.0), MergerConfig()
    )
    assert parts is not None and parts.reason == "ambiguous"
    assert abs(parts.T[0]) > 3.0  # the search's pose is rooms along: the gate must refuse it
