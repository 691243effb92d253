"""PyBullet lidar against a raster reference, and motion as a checked swept disc."""

import math

import numpy as np
import pytest

from fleetmap.gridmap.scoring import TruthRaster
from fleetmap.gridmap.transform import compose, invert
from fleetmap.sim.config import SimConfig
from fleetmap.sim.motion import SweptDiscChecker, integrate
from fleetmap.sim.scene import Scene, merge_rectangles, raster_ranges
from fleetmap.sim.simulation import Simulation
from fleetmap.sim.worlds import World, depot_starts, load_world, make_office

pytestmark = pytest.mark.sim


def test_merged_rectangles_cover_exactly_the_occupied_cells():
    occ = np.random.default_rng(0).random((40, 50)) < 0.3
    cover = np.zeros(occ.shape, int)
    for r0, c0, r1, c1 in merge_rectangles(occ):
        cover[r0:r1, c0:c1] += 1
    np.testing.assert_array_equal(cover, occ.astype(int))


@pytest.mark.parametrize("world", ["office", "maze"])
def test_pybullet_lidar_agrees_with_the_truth_raster(world):
    w = load_world(world)
    starts = depot_starts(w.truth, 1, 3, 0.2)
    scene = Scene(w.truth, 1, 0.2)
    scene.place(starts)
    angles = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    ranges = scene.cast(starts, angles, 10.0, see_robots=False)[0]
    ref = raster_ranges(w.truth, starts[0], angles, 10.0)
    err = np.abs(ranges - ref)
    # Raster walls are cell-aligned boxes: a hit can differ by the step and grazing angles.
    assert np.median(err) < 0.01
    assert np.mean(err < 0.08) > 0.97
    scene.close()


def _empty_room(w_cells=100, h_cells=60):
    occ = np.zeros((h_cells, w_cells), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return World("room", TruthRaster(occ, 0.05, 0, 0))


def test_robots_see_each_other_unless_hidden():
    w = _empty_room()
    sim = Simulation(w, [(2.0, 2.5, 0.0), (3.0, 2.5, math.pi)], SimConfig(lidar_noise_m=0.0), 0)
    k = int(np.argmin(np.abs(sim.angles - 0.0)))
    assert sim.scans()[0, k] == pytest.approx(0.8, abs=0.01)  # 1 m apart, 0.2 m radius
    hidden = Simulation(
        w, [(2.0, 2.5, 0.0), (3.0, 2.5, math.pi)], SimConfig(lidar_noise_m=0.0, see_robots=False), 0
    )
    assert hidden.scans()[0, k] > 1.0
    sim.close()
    hidden.close()


def test_a_fast_robot_never_passes_through_a_thin_wall():
    occ = np.zeros((60, 100), bool)
    occ[:, 50] = True  # one 5 cm cell thick wall at x = 2.5 m
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    checker = SweptDiscChecker(TruthRaster(occ, 0.05, 0, 0), 0.2)
    pose = (2.0, 1.5, 0.0)
    for _ in range(50):
        pose, _ = checker.move(pose, 0.5, 0.0, 0.1, [])
    assert pose[0] < 2.5 - 0.2
    assert pose[0] > 2.5 - 0.2 - 0.08  # it got to the wall and stopped there


def test_a_robot_fits_through_a_gap_wider_than_its_body_and_not_a_narrower_one():
    """The body is checked against the wall cells' squares, not their centres' clearance: a
    0.4 m robot drives through a 0.45 m gap (0.025 m each side) and stops at a 0.35 m one."""
    for gap_cells, passes in ((9, True), (7, False)):
        occ = np.zeros((60, 100), bool)
        occ[:, 50] = True  # a wall at x = 2.5 m with a gap of gap_cells cells
        occ[30 - gap_cells // 2 : 30 - gap_cells // 2 + gap_cells, 50] = False
        occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
        checker = SweptDiscChecker(TruthRaster(occ, 0.05, 0, 0), 0.2)
        centre_y = (30 - gap_cells // 2 + gap_cells / 2) * 0.05
        pose = (1.5, centre_y, 0.0)
        for _ in range(40):
            pose, _ = checker.move(pose, 0.5, 0.0, 0.1, [])
        assert (pose[0] > 3.0) == passes
        if not passes:  # into the gap's mouth until the disc meets its corners
            assert 2.5 - math.sqrt(0.2**2 - 0.175**2) - 0.03 < pose[0] < 2.404


def test_the_body_check_is_the_disc_against_every_wall_square():
    rng = np.random.default_rng(3)
    occ = rng.random((40, 40)) < 0.01
    truth = TruthRaster(occ, 0.05, 0, 0)
    checker = SweptDiscChecker(truth, 0.2)
    rows, cols = np.nonzero(occ)
    differing = clear = 0
    for x, y in rng.uniform(0.3, 1.7, (400, 2)):
        dx = np.maximum(np.maximum(cols * 0.05 - x, x - (cols + 1) * 0.05), 0.0)
        dy = np.maximum(np.maximum(rows * 0.05 - y, y - (rows + 1) * 0.05), 0.0)
        want = bool((np.hypot(dx, dy) >= 0.2).all())
        differing += checker.disc_free(x, y, []) != want
        clear += want
    assert differing == 0
    assert 20 < clear < 380  # both answers were asked for


def test_robots_block_each_other():
    occ = np.zeros((60, 100), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    checker = SweptDiscChecker(TruthRaster(occ, 0.05, 0, 0), 0.2)
    pose, collided = checker.move((1.0, 1.5, 0.0), 0.5, 0.0, 1.0, [(1.6, 1.5)])
    assert collided and 1.6 - pose[0] >= 0.4 and 1.6 - pose[0] < 0.45


def test_odometry_is_the_pose_in_the_start_frame():
    w = World("office", make_office((12, 10), 1))
    starts = depot_starts(w.truth, 1, 0, 0.2)
    sim = Simulation(w, starts, SimConfig(perfect_odometry=True), 0)
    for _ in range(10):
        sim.move([(0.3, 0.4)])
    expected = compose(invert(starts[0]), sim.poses[0])
    assert sim.odometry(0) == pytest.approx(expected)
    assert sim.poses[0] == pytest.approx(integrate(starts[0], 0.3, 0.4, 1.0), abs=1e-9)
    sim.close()


def test_commands_are_clipped_to_the_drive_limits():
    w = World("office", make_office((12, 10), 1))
    starts = depot_starts(w.truth, 1, 0, 0.2)
    sim = Simulation(w, starts, SimConfig(), 0)
    sim.move([(5.0, 0.0)])
    assert math.dist(sim.poses[0][:2], starts[0][:2]) == pytest.approx(0.05)
    sim.move([(0.0, -9.0)])
    assert abs(sim.poses[0][2] - sim.trajectory[0][-2][2]) == pytest.approx(0.15)
    sim.close()


def test_mesh_walls_and_box_walls_give_the_same_ranges(monkeypatch):
    import fleetmap.sim.scene as scene_module

    w = load_world("office")
    starts = depot_starts(w.truth, 1, 5, 0.2)
    angles = np.linspace(-math.pi, math.pi, 120, endpoint=False)
    boxes = Scene(w.truth, 1, 0.2)
    monkeypatch.setattr(scene_module, "MAX_BOX_BODIES", 0)
    mesh = Scene(w.truth, 1, 0.2)
    assert len(boxes.walls) == boxes.n_rectangles and len(mesh.walls) == 1
    for s in (boxes, mesh):
        s.place(starts)
    a = boxes.cast(starts, angles, 10.0)[0]
    b = mesh.cast(starts, angles, 10.0)[0]
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_noisy_odometry_drifts_by_the_model_and_is_seeded():
    import numpy as np

    from fleetmap.sim.odometry import Odometry

    def drive(seed, alphas):
        odo = Odometry(alphas, np.random.default_rng(seed))
        pose = (0.0, 0.0, 0.0)
        for _ in range(500):  # 25 m straight at 5 cm per tick
            nxt = integrate(pose, 0.5, 0.0, 0.1)
            odo.update(pose, nxt)
            pose = nxt
        return odo.pose, pose

    exact, truth = drive(0, (0.0, 0.0, 0.0, 0.0))
    assert exact == pytest.approx(truth, abs=1e-9)
    finals = [drive(s, (0.0, 0.0, 0.05, 0.0))[0][0] for s in range(200)]
    # translation-only noise: each step's length has sd sqrt(a3) * 5 cm, so after 500 steps the
    # travelled distance has sd sqrt(0.05 * 500) * 0.05 m = 0.25 m around 25 m
    assert np.mean(finals) == pytest.approx(25.0, abs=0.1)
    assert np.std(finals) == pytest.approx(0.25, rel=0.15)
    assert drive(7, (0.05, 0.01, 0.05, 0.01)) == drive(7, (0.05, 0.01, 0.05, 0.01))


@pytest.mark.parametrize("plan", ["office", "willow"])
def test_rays_cast_to_the_raster_wall_give_the_full_length_ranges(plan, request):
    """Cast only a little past the truth raster's wall (Scene.cast), every range is the one of
    the ray cast at full length to within 1 mm (a 50th of a cell), and nearly all to float32
    (the scan's type), robots in view included (Bullet's results differ by up to about 0.3 mm;
    about 1 float32 range in 120,000 is not the same)."""
    if plan == "willow":
        truth, starts = request.getfixturevalue("willow")  # one wall mesh (> 600 rectangles)
        poses = [(x, y, 0.7 * k) for k, (x, y) in enumerate(starts)]
    else:
        truth = load_world("office").truth
        poses = depot_starts(truth, 4, 0, 0.2)
    scene = Scene(truth, len(poses), 0.2)
    scene.place(poses)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    ranges = scene.cast(poses, angles, 10.0)
    start_r = 0.205
    centre, direction = scene._rays(poses, angles)
    full = start_r + scene._fractions(centre, direction, start_r, np.full(ranges.size, 10.0), True)[
        0
    ] * (10.0 - start_r)
    hits = ranges < 10.0
    assert 0.5 < hits.mean() and ranges[hits].mean() < 6.0  # mostly walls well short of 10 m
    full = full.reshape(ranges.shape)
    np.testing.assert_allclose(ranges, full, rtol=0.0, atol=1e-3)
    # About 8 in a million differ in float32: among these 1440 rays, at most one may.
    assert (ranges.astype(np.float32) != full.astype(np.float32)).sum() <= 1
    scene.close()
