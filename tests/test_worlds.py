"""World import: every shipped ROS map, HouseExpo and Stage plans, orientation, import rules."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.mapio import read_ros_map, write_ros_map
from fleetmap.gridmap.scoring import TruthRaster, drivable_regions
from fleetmap.sim.worlds import (
    depot_starts,
    load_world,
    make_maze,
    make_office,
    make_repeated_office,
    rasterize,
    spread_starts,
)


def _ros_maps(data_dir):
    return sorted((data_dir / "floorplans" / "ros_maps").glob("*/*.yaml"))


def test_every_shipped_ros_map_imports_sealed(data_dir):
    maps = [p for p in _ros_maps(data_dir) if not p.name.startswith("UPSTREAM")]
    assert len(maps) >= 8
    for path in maps:
        world = load_world(str(path))
        occ = world.truth.occupied
        assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all(), path
        assert (~occ).sum() > 100, path
        assert world.truth.resolution_m == 0.05


def test_upstream_yaml_with_absolute_image_path_is_a_clear_error(data_dir):
    folder = data_dir / "floorplans" / "ros_maps" / "turtlebot3_office_real"
    path = folder / "UPSTREAM_map_office.yaml"
    with pytest.raises(ValueError, match="cannot read image"):
        load_world(str(path))


def test_pgm_row_zero_is_the_top_of_the_map(tmp_path):
    # An asymmetric map: a free pixel block in the top-left corner of the image only.
    img = np.zeros((40, 60), np.uint8)
    img[2:10, 3:12] = 254
    Image.fromarray(img).save(tmp_path / "a.pgm")
    (tmp_path / "a.yaml").write_text(
        "# comment line\nimage: a.pgm\nresolution: 0.05\norigin: [1.0, -2.0, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    world = load_world(str(tmp_path / "a.yaml"))
    free_rc = np.argwhere(~world.truth.occupied)
    y = (free_rc[:, 0] + world.truth.j0 + 0.5) * 0.05
    x = (free_rc[:, 1] + world.truth.i0 + 0.5) * 0.05
    # image rows 2..9 of 40 are y in [-2 + 30*0.05, -2 + 38*0.05) = [-0.5, -0.1)
    assert y.min() == pytest.approx(-0.475) and y.max() == pytest.approx(-0.125)
    assert x.min() == pytest.approx(1.175) and x.max() == pytest.approx(1.575)


def test_willow_garage_orientation_matches_its_image(data_dir):
    path = data_dir / "floorplans" / "ros_maps" / "willow_garage" / "willow-full-0.05.yaml"
    m = read_ros_map(path)
    img = np.array(Image.open(path.parent / "willow-full-0.05.pgm"))
    np.testing.assert_array_equal(m.classes[0] == FREE, img[-1] > 0.804 * 255)


def test_unknown_pixels_are_obstacles_and_fine_walls_survive_downsampling():
    src = np.zeros((100, 100), bool)  # 1 cm pixels: a 1 cm wall inside free space
    src[:, 50] = True
    truth = rasterize(src, 0.01, (0.0, 0.0), 0.05)
    assert truth.occupied[1:-1, 11].all()  # x = 0.50..0.51 m lies in cell 10 -> column 11
    assert not truth.occupied[1:-1, 2:10].any()


def test_houseexpo_and_stage_plans_import(data_dir):
    he = sorted((data_dir / "floorplans" / "houseexpo" / "png_1cm").glob("*.png"))[:5]
    stage = sorted((data_dir / "floorplans" / "stage_bitmaps").glob("*.png"))
    assert he and stage
    for png in he + stage:
        world = load_world(str(png))
        assert (~world.truth.occupied).sum() > 200, png


def test_builtin_worlds_are_deterministic_in_the_seed():
    a, b, c = make_office((30, 20), 3), make_office((30, 20), 3), make_office((30, 20), 4)
    np.testing.assert_array_equal(a.occupied, b.occupied)
    assert (a.occupied != c.occupied).any()
    assert a.occupied.shape == (400, 600)
    m = make_maze((20, 20), 1)
    assert (~m.occupied).sum() > 0.5 * m.occupied.size


def test_depot_starts_have_room_and_spacing():
    truth = make_office((30, 20), 0)
    starts = depot_starts(truth, 4, seed=2, robot_radius_m=0.2)
    clear = truth.clearance_m()
    for x, y, _ in starts:
        r, c = truth.cell_of(x, y)
        assert clear[r, c] >= 0.35
    d = [np.hypot(a[0] - b[0], a[1] - b[1]) for i, a in enumerate(starts) for b in starts[i + 1 :]]
    assert min(d) >= 0.8


def _two_sealed_rooms(res_m: float = 0.05) -> TruthRaster:
    """A 6 x 6 m room and a 12 x 8 m room side by side, no door between them (0.1 m walls)."""
    occupied = np.ones((round(8.2 / res_m), round(18.3 / res_m)), dtype=bool)
    wall = round(0.1 / res_m)
    occupied[wall : round(6.1 / res_m), wall : round(6.1 / res_m)] = False
    occupied[wall : round(8.1 / res_m), round(6.2 / res_m) : round(18.2 / res_m)] = False
    return TruthRaster(occupied, res_m, 0, 0)


def _in_largest_region(truth: TruthRaster, starts, margin_m: float = 0.3) -> bool:
    labels, sizes = drivable_regions(truth, margin_m)
    return all(labels[truth.cell_of(x, y)] == np.argmax(sizes) for x, y, _ in starts)


def test_starts_lie_in_the_largest_drivable_region():
    # The small room holds about a fifth of the places a depot may go: drawn among all of them,
    # some of these 20 seeds would start the robots in a room they cannot leave.
    truth = _two_sealed_rooms()
    for seed in range(20):
        assert _in_largest_region(truth, depot_starts(truth, 3, seed, 0.2)), seed
        assert _in_largest_region(truth, spread_starts(truth, 2, seed, 0.2, 3.0)), seed


def test_starts_on_a_real_plan_with_closed_rooms_lie_in_the_building(data_dir):
    # Stage's autolab plan draws several rooms shut: 4 drivable regions of 155, 41, 32, 22 m2.
    world = load_world(str(data_dir / "floorplans" / "stage_bitmaps" / "autolab.yaml"))
    for seed in range(5):
        assert _in_largest_region(world.truth, depot_starts(world.truth, 4, seed, 0.2)), seed


def test_bad_world_inputs_are_named(tmp_path):
    with pytest.raises(ValueError, match="neither a built-in"):
        load_world("nowhere")
    (tmp_path / "b.yaml").write_text("image: b.pgm\nresolution: -1\norigin: [0, 0, 0]\n")
    with pytest.raises(ValueError, match="resolution"):
        load_world(str(tmp_path / "b.yaml"))
    (tmp_path / "c.yaml").write_text("image: c.pgm\nresolution: 0.05\n")
    with pytest.raises(ValueError, match="origin"):
        load_world(str(tmp_path / "c.yaml"))


def test_ros_map_round_trip_keeps_unknown_unknown(tmp_path):
    classes = np.random.default_rng(0).integers(0, 3, (20, 30)).astype(np.uint8)
    write_ros_map(tmp_path / "m.yaml", classes, 0.05, (-1.5, 2.0))
    m = read_ros_map(tmp_path / "m.yaml")
    np.testing.assert_array_equal(m.classes, classes)
    assert m.origin == (-1.5, 2.0, 0.0)
    meta = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert (
        meta["free_thresh"] == 0.196 and (classes == UNKNOWN).any() and (classes == OCCUPIED).any()
    )
    assert Path(tmp_path / meta["image"]).exists()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_repeated_office_rooms_are_copies_of_each_other_and_all_drivable(seed):
    truth = make_repeated_office((30, 20), seed)
    occ = truth.occupied
    h, w = occ.shape
    # The room walls of the upper side: columns walled over most of that side's height.
    upper = occ[int(0.75 * h) : h - 2]
    walls = np.flatnonzero(upper[:, 2 : w - 2].mean(axis=0) > 0.9) + 2
    starts = walls[np.r_[True, np.diff(walls) > 1]]
    pitches = np.diff(starts)
    assert len(pitches) >= 3 and (pitches == pitches[0]).all()  # one width throughout
    p = int(pitches[0])
    first, second = starts[0], starts[1]
    np.testing.assert_array_equal(occ[:, first : first + p], occ[:, second : second + p])
    labels, sizes = drivable_regions(truth, 0.2)
    free = ~occ
    main = labels == np.argmax(sizes)
    # Every room's middle lies in the one region a robot can drive.
    for c in starts[:-1] + p // 2:
        rows = np.flatnonzero(free[:, c] & main[:, c])
        assert rows.size > 0.5 * h
