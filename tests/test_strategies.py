"""Assignment strategies on real frontier problems and on exact small cases."""

import itertools
import math
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.gain import GainMap, sees_over_free, view_coverage
from fleetmap.gridmap.rooms import RoomMap, frontier_rooms
from fleetmap.merger.assignment import AssignmentProblem, Candidate, frontier_candidates
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.strategies import (
    ENTRY_POINT_GROUP,
    Greedy,
    Strategy,
    available_strategies,
    make_strategy,
    register_strategy,
)

CONFIG = MergerConfig()


def problem(candidates, frontier_xy, classes=None, current=None, res=0.05):
    """Frontiers of one cell each, at frontier_xy; an open plane unless classes are given."""
    classes = np.zeros((10, 10), np.uint8) if classes is None else classes
    cells = [
        (np.array([math.floor(y / res)]), np.array([math.floor(x / res)])) for x, y in frontier_xy
    ]
    return AssignmentProblem(
        candidates, frontier_xy, [1] * len(frontier_xy), current or {}, classes, 0, 0, res, cells
    )


def test_nearest_takes_the_cheapest_frontier_without_coordination():
    cands = {
        "a": [Candidate(0, (1.0, 0.0), 1.0), Candidate(1, (9.0, 0.0), 9.0)],
        "b": [Candidate(0, (1.0, 0.0), 2.0), Candidate(1, (9.0, 0.0), 7.5)],
    }
    chosen = make_strategy("nearest", CONFIG).assign(problem(cands, [(1, 0), (9, 0)]))
    assert chosen["a"].frontier == 0 and chosen["b"].frontier == 0


def test_greedy_discounts_frontiers_near_an_assigned_target():
    # Both robots are nearest to frontier 0; frontier 1 is 2 m from it, frontier 2 far away.
    cands = {
        r: [
            Candidate(0, (0.0, 0.0), 1.0),
            Candidate(1, (2.0, 0.0), 2.0),
            Candidate(2, (20.0, 0.0), 6.0),
        ]
        for r in ("a", "b")
    }
    chosen = make_strategy("greedy", CONFIG).assign(problem(cands, [(0, 0), (2, 0), (20, 0)]))
    assert chosen["a"].frontier == 0  # first pick: best score, sorted robot order on ties
    # frontier 1's utility is discounted to 2/4 = 0.5: 0.5 * 12 - 2 = 4 < 12 - 6 = 6
    assert chosen["b"].frontier == 2


def test_greedy_does_not_discount_a_frontier_behind_a_wall():
    """Frontiers 1 and 2 are both 2 m from frontier 0, robot a's pick; frontier 1 in its room,
    frontier 2 behind a wall. With the wall b goes to frontier 2 although frontier 1 is cheaper
    for it; on an open plane both are discounted alike and b takes the cheaper one."""
    res = 0.1
    open_plane = np.full((60, 60), FREE, np.uint8)
    walled = open_plane.copy()
    walled[30, :] = OCCUPIED  # y = 3 m
    xy = [(1.0, 2.0), (3.0, 2.0), (1.0, 4.0)]
    cands = {
        "a": [Candidate(0, xy[0], 1.0), Candidate(1, xy[1], 3.0), Candidate(2, xy[2], 5.0)],
        "b": [Candidate(0, xy[0], 1.5), Candidate(1, xy[1], 2.0), Candidate(2, xy[2], 2.5)],
    }
    greedy = make_strategy("greedy", CONFIG)
    walls = greedy.assign(problem(cands, xy, classes=walled, res=res))
    assert walls["a"].frontier == 0
    # frontier 1 keeps 1 - 2/4 of its worth: 0.5 * 12 - 2.0 = 4 < 12 - 2.5 = 9.5
    assert walls["b"].frontier == 2
    plane = greedy.assign(problem(cands, xy, classes=open_plane, res=res))
    assert plane["a"].frontier == 0 and plane["b"].frontier == 1  # 4 > 0.5 * 12 - 2.5


def test_view_coverage_weighs_cells_by_distance_and_hides_them_behind_walls():
    classes = room_map()  # 5 cm cells; the closet lies behind the room's west wall
    view = (45, 70)  # in the room, south of the west door: the closet is out of its sight
    closet_rows, closet_cols = np.mgrid[64:68, 34:38]
    assert view_coverage(classes, view, closet_rows.ravel(), closet_cols.ravel(), 60) == 0.0
    # Cells in the open room 1 m (20 cells) east of the view: seen with chance 1 - 20 / 60.
    assert view_coverage(classes, view, np.array([45]), np.array([90]), 60) == pytest.approx(
        1 - 20 / 60
    )
    # Through the door the closet is in sight.
    assert view_coverage(classes, (80, 70), np.array([80]), np.array([50]), 60) == pytest.approx(
        1 - 20 / 60
    )
    # Beyond the radius nothing is counted; a set's coverage is the mean over its cells.
    assert view_coverage(
        classes, view, np.array([45, 45]), np.array([90, 140]), 60
    ) == pytest.approx((1 - 20 / 60) / 2)
    with pytest.raises(ValueError, match="radius"):
        view_coverage(classes, view, np.array([45]), np.array([90]), 0)


def test_hysteresis_keeps_a_robot_on_its_current_target():
    cands = {"a": [Candidate(0, (1.0, 0.0), 3.0), Candidate(1, (5.0, 0.0), 2.0)]}
    p = problem(cands, [(1, 0), (5, 0)], current={"a": (1.2, 0.0)})
    for name in ("nearest", "greedy", "hungarian", "gain", "rooms"):
        assert make_strategy(name, CONFIG).assign(p)["a"].frontier == 0, name


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 5), st.data())
def test_hungarian_is_the_optimal_one_to_one_assignment(n_robots, n_frontiers, data):
    costs = data.draw(
        st.lists(
            st.lists(st.floats(0.5, 50.0), min_size=n_frontiers, max_size=n_frontiers),
            min_size=n_robots,
            max_size=n_robots,
        )
    )
    robots = [f"r{k}" for k in range(n_robots)]
    cands = {
        r: [Candidate(f, (float(f), 0.0), costs[k][f]) for f in range(n_frontiers)]
        for k, r in enumerate(robots)
    }
    chosen = make_strategy("hungarian", CONFIG).assign(
        problem(cands, [(float(f), 0.0) for f in range(n_frontiers)])
    )
    assert set(chosen) == set(robots)  # everyone gets a target, doubling up if needed
    m = min(n_robots, n_frontiers)
    assert len({chosen[r].frontier for r in robots}) == m
    if n_robots <= n_frontiers:  # one-to-one: exactly the optimum of all assignments
        best = min(
            sum(costs[k][f] for k, f in enumerate(fs))
            for fs in itertools.permutations(range(n_frontiers), n_robots)
        )
        assert sum(chosen[r].cost_m for r in robots) == pytest.approx(best)


def room_map():
    """A 6 x 4 m room (5 cm cells), known and free, walls around, with two openings: west into
    a 1 m deep closet (unknown), east into a large unknown hall (no wall at all)."""
    classes = np.full((200, 300), UNKNOWN, np.uint8)
    classes[40:120, 60:180] = FREE  # the room
    classes[38:40, 58:182] = OCCUPIED
    classes[120:122, 58:182] = OCCUPIED
    classes[38:122, 58:60] = OCCUPIED
    classes[38:122, 180:182] = OCCUPIED
    classes[70:90, 180:182] = FREE  # east door to the unknown hall
    classes[70:90, 58:60] = FREE  # west door ...
    classes[60:100, 30:58] = OCCUPIED  # ... into a closet: walls around 1 m x 1 m unknown
    classes[62:98, 32:56] = UNKNOWN
    classes[70:90, 56:58] = FREE
    return classes


def test_gain_counts_only_unknown_cells_a_sensor_could_see():
    g = GainMap(room_map(), radius_cells=60)
    west, east = g.gain((80, 57)), g.gain((80, 182))
    assert east > 0.35  # half the disc opens onto the hall
    assert west < 0.15  # the closet is small and walled
    inside = g.gain((80, 120))  # the room's middle sees walls, not beyond them
    assert inside < 0.02


def test_gain_claims_what_a_chosen_view_sees():
    g = GainMap(room_map(), radius_cells=60)
    before = g.gain((80, 185))
    g.claim((80, 182))
    assert g.gain((80, 185)) < 0.2 * before


def test_gain_strategy_prefers_the_view_into_the_large_unknown_and_spreads_robots():
    classes = room_map()
    res = 0.05
    robots_xy = {"a": (6.0, 4.0), "b": (6.2, 4.0)}  # in the room's middle
    frontiers, cands = frontier_candidates(classes, 0, 0, res, robots_xy, 8, 2, 0.2, 0.4, 2.0, 4.0)
    xy = [((f.centroid_rc[1] + 0.5) * res, (f.centroid_rc[0] + 0.5) * res) for f in frontiers]
    p = AssignmentProblem(
        cands,
        xy,
        [f.size for f in frontiers],
        {},
        classes,
        0,
        0,
        res,
        [(f.rows, f.cols) for f in frontiers],
    )
    chosen = make_strategy("gain", CONFIG).assign(p)
    east = [x for x in ("a", "b") if chosen[x].target_xy[0] > 6.0]
    assert len(east) == 1  # one robot into the hall; what it will see is claimed
    # nearest sends both to the west door, which is closer for both (3 m vs 3 m + 0.2)
    nearest = make_strategy("nearest", CONFIG).assign(p)
    assert {round(nearest[r].target_xy[0]) for r in ("a", "b")} != {
        round(chosen[r].target_xy[0]) for r in ("a", "b")
    }


def two_rooms(door_m=1.0, east_seen=False):
    """Two 4 x 5 m rooms (5 cm cells) side by side, walls around, a door of door_m in the wall
    between them at y = 2.5 m; the west room known and free with an unknown patch in its
    middle, the east one unknown unless east_seen."""
    classes = np.full((100, 182), UNKNOWN, np.uint8)
    classes[:, :80] = FREE
    classes[:, 82:] = FREE if east_seen else UNKNOWN
    classes[[0, 1, 98, 99], :] = OCCUPIED
    classes[:, [0, 1, 80, 81, 180, 181]] = OCCUPIED
    half = round(door_m / 0.05 / 2)
    classes[50 - half : 50 + half, 80:82] = FREE
    classes[70:80, 40:50] = UNKNOWN  # not seen yet: what the west room's frontier borders
    return classes


def test_rooms_are_cut_at_doors_and_a_door_to_an_unseen_room_is_a_room_of_its_own():
    assert RoomMap(two_rooms(1.0, east_seen=True), 0.05, 1.2).n_rooms == 2
    assert RoomMap(two_rooms(2.0, east_seen=True), 0.05, 1.2).n_rooms == 1  # no door: open
    rooms = RoomMap(two_rooms(1.0), 0.05, 1.2)
    assert rooms.n_rooms == 1
    patch = (np.array([69, 69, 69]), np.array([44, 45, 46]))  # free cells south of the patch
    door = (np.array([45, 50, 54]), np.array([81, 81, 81]))  # the doorway, unknown beyond
    assert frontier_rooms(rooms, [patch, door, patch]) == [1, 2, 1]
    assert rooms.in_passage(50, 81) and not rooms.in_passage(69, 45)
    with pytest.raises(ValueError, match="passage_width_m"):
        RoomMap(two_rooms(), 0.05, 0.0)


def test_rooms_sends_a_second_robot_to_another_room_where_hungarian_keeps_both_in_one():
    """Frontiers 0 and 1 lie in the west room, frontier 2 in the door to the unseen east room.
    The cheapest one-to-one assignment on frontiers puts both robots in the west room (1 + 1.5);
    by room, b takes the door (1 + 4 < 5 + 1.2)."""
    xy = [(2.2, 3.45), (2.0, 1.0), (4.05, 2.5)]
    cands = {
        "a": [Candidate(0, xy[0], 1.0), Candidate(1, xy[1], 2.0), Candidate(2, xy[2], 5.0)],
        "b": [Candidate(0, xy[0], 1.2), Candidate(1, xy[1], 1.5), Candidate(2, xy[2], 4.0)],
    }
    p = problem(cands, xy, classes=two_rooms())
    hungarian = make_strategy("hungarian", CONFIG).assign(p)
    assert (hungarian["a"].frontier, hungarian["b"].frontier) == (0, 1)
    rooms = make_strategy("rooms", CONFIG).assign(p)
    assert (rooms["a"].frontier, rooms["b"].frontier) == (0, 2)
    # A third robot, c, is cheapest into the west room (0.5): b and c take the two rooms
    # (0.5 + 4), and a, matched again with the rooms reused, gets its cheapest, frontier 0.
    cands["c"] = [Candidate(0, xy[0], 3.0), Candidate(1, xy[1], 0.5), Candidate(2, xy[2], 6.0)]
    three = make_strategy("rooms", CONFIG).assign(problem(cands, xy, classes=two_rooms()))
    assert [three[r].frontier for r in "abc"] == [0, 2, 1]


def test_unknown_strategy_is_an_error_naming_the_known_ones():
    with pytest.raises(ValueError, match="greedy"):
        MergerConfig(strategy="bogus")
    with pytest.raises(ValueError, match="nearest"):
        make_strategy("bogus", CONFIG)


def test_a_strategy_registered_in_code_is_usable_by_name():
    @register_strategy
    class FirstListed(Strategy):
        name = "first-listed"

        def assign(self, problem):
            return {r: problem.candidates[r][0] for r in problem.robots()}

    assert MergerConfig(strategy="first-listed").strategy == "first-listed"
    cands = {"a": [Candidate(1, (3.0, 0.0), 3.0), Candidate(0, (1.0, 0.0), 1.0)]}
    assert (
        make_strategy("first-listed", CONFIG).assign(problem(cands, [(1, 0), (3, 0)]))["a"].frontier
        == 1
    )
    with pytest.raises(TypeError):
        register_strategy(int)


def test_entry_point_strategies_are_found_in_installed_packages(tmp_path, monkeypatch):
    """A package that declares [project.entry-points."fleetmap.strategies"] is found."""
    (tmp_path / "my_strategies.py").write_text(
        textwrap.dedent("""
        from fleetmap.merger.strategies import Greedy

        class Patient(Greedy):
            name = "patient"
    """)
    )
    info = tmp_path / "my_strategies-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-strategies\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\npatient = my_strategies:Patient\n"
    )
    with pytest.raises(ValueError, match="merger.strategy must be one of .*'patient'"):
        MergerConfig(strategy="patient")  # not installed yet
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "patient" in available_strategies()
    assert MergerConfig(strategy="patient").strategy == "patient"
    s = make_strategy("patient", CONFIG)
    assert isinstance(s, Greedy) and s.name == "patient"
    sys.modules.pop("my_strategies", None)


def test_every_builtin_strategy_gives_each_robot_a_reachable_frontier_on_a_real_map(willow):
    """On the real Willow Garage plan, known free where the truth is free within 6 m of three
    robots: each strategy returns one candidate per robot, from that robot's own list."""
    truth, starts = willow
    classes = np.full(truth.occupied.shape, UNKNOWN, np.uint8)
    rr, cc = np.mgrid[0 : classes.shape[0], 0 : classes.shape[1]]
    res = truth.resolution_m
    seen = np.zeros(classes.shape, bool)
    for x, y in starts:
        seen |= np.hypot(cc * res + truth.i0 * res - x, rr * res + truth.j0 * res - y) < 6.0
    classes[seen] = np.where(truth.occupied[seen], OCCUPIED, FREE)
    robots_xy = {f"r{k}": s for k, s in enumerate(starts)}
    frontiers, cands = frontier_candidates(
        classes, truth.i0, truth.j0, res, robots_xy, 8, 2, 0.2, 0.4, 2.0, 4.0
    )
    assert len(frontiers) >= 3 and all(cands.values())
    xy = [
        ((truth.i0 + f.centroid_rc[1] + 0.5) * res, (truth.j0 + f.centroid_rc[0] + 0.5) * res)
        for f in frontiers
    ]
    p = AssignmentProblem(
        cands,
        xy,
        [f.size for f in frontiers],
        {},
        classes,
        truth.i0,
        truth.j0,
        res,
        [(f.rows, f.cols) for f in frontiers],
    )
    for name in ("nearest", "greedy", "hungarian", "gain", "rooms"):
        chosen = make_strategy(name, CONFIG).assign(p)
        assert set(chosen) == set(robots_xy), name
        for r, c in chosen.items():
            assert c in cands[r], name
        if name == "hungarian":
            assert len({c.frontier for c in chosen.values()}) == 3
        assert all(math.isfinite(c.cost_m) for c in chosen.values())


def pocket_map(gap_cells: int) -> np.ndarray:
    """A 4 x 6 m room (5 cm cells) cut by a row of desks at y = 3 m with one gap of gap_cells;
    below it only a strip seen through the gap is known, the rest of the pocket is unknown."""
    classes = np.full((120, 80), FREE, dtype=np.uint8)
    classes[[0, -1], :] = OCCUPIED
    classes[:, [0, -1]] = OCCUPIED
    classes[58:62, :] = OCCUPIED
    gap = slice(40 - gap_cells // 2, 40 - gap_cells // 2 + gap_cells)
    classes[58:62, gap] = FREE
    classes[1:58, 1:-1] = UNKNOWN
    classes[35:58, 30:50] = FREE  # what rays through the gap showed
    return classes


def test_a_pocket_behind_a_gap_too_narrow_is_offered_where_it_can_be_seen_from():
    """The idle-robot-office cause: a room's floor behind desks is reached only through a gap
    narrower than the robot. Its frontier had no path, so it was never offered and the run
    ended "explored" with it unknown. It is offered at the cheapest reachable place from which
    it is seen through the gap."""
    classes = pocket_map(gap_cells=6)  # 0.3 m: no path for a 0.4 m robot
    robots_xy = {"r0": (0.5, 3.45)}  # beside the desks: they hide the pocket from here
    args = (classes, 0, 0, 0.05, robots_xy, 8, 2, 0.2, 0.4, 2.0)
    frontiers, cands = frontier_candidates(*args, 0.0)
    assert len(frontiers) >= 1 and cands == {"r0": []}  # no path, no view: nothing
    frontiers, cands = frontier_candidates(*args, 4.0)
    assert len(cands["r0"]) == len(frontiers)
    for cand in cands["r0"]:
        r, c = int(cand.target_xy[1] / 0.05), int(cand.target_xy[0] / 0.05)
        assert r >= 62 and classes[r, c] == FREE  # on the robot's side of the desks
        f = frontiers[cand.frontier]
        cells = list(zip(f.rows, f.cols, strict=True))
        assert any(sees_over_free(classes, (r, c), t) for t in cells)  # it sees the pocket
        assert not any(sees_over_free(classes, (69, 10), t) for t in cells)  # the start did not
        assert 0.0 < cand.cost_m < 4.0


def test_a_frontier_with_a_path_keeps_its_own_cell_as_target():
    classes = pocket_map(gap_cells=16)  # 0.8 m: a robot drives through
    frontiers, cands = frontier_candidates(
        classes, 0, 0, 0.05, {"r0": (2.0, 5.0)}, 8, 2, 0.2, 0.4, 2.0, 4.0
    )
    assert len(cands["r0"]) == len(frontiers) >= 1
    for cand in cands["r0"]:
        r, c = int(cand.target_xy[1] / 0.05), int(cand.target_xy[0] / 0.05)
        assert r < 58 and classes[r, c] == FREE  # past the desks: at the frontier itself
