"""Odometry that drifts along a recorded trajectory (sim.odometry.drifting_odometry), and
replays that play it (fleetmap replay --poses drifting)."""

import math

import numpy as np
import pytest

from fleetmap.experiments.config import RunConfig
from fleetmap.sim.config import SimConfig
from fleetmap.sim.log_player import LaserLog, Segment, load_laser_log, with_drifting_odometry
from fleetmap.sim.odometry import Odometry, drifting_odometry

ALPHAS = RunConfig().sim.odometry_alphas


def _straight(steps: int, step_m: float) -> np.ndarray:
    return np.array([(k * step_m, 0.0, 0.0) for k in range(steps + 1)])


def test_drifting_odometry_without_noise_is_the_path_itself():
    path = np.array([(0, 0, 0), (0.5, 0.1, 0.3), (0.9, 0.6, 1.2), (0.9, 0.6, -2.9)], float)
    assert np.abs(drifting_odometry(path, (0.0, 0.0, 0.0, 0.0), 7) - path).max() < 1e-12


def test_drifting_odometry_is_seeded_and_its_heading_drifts_like_a_random_walk():
    path = _straight(100, 0.5)  # 50 m
    assert np.array_equal(drifting_odometry(path, ALPHAS, 3), drifting_odometry(path, ALPHAS, 3))
    runs = np.array([drifting_odometry(path, ALPHAS, seed)[:, 2] for seed in range(40)])
    # Independent noise per 5 cm step: the spread grows as the square root of the path.
    ratio = runs[:, 100].std() / runs[:, 10].std()
    assert 2.0 < ratio < 4.5  # sqrt(10) = 3.2


def test_a_sideways_step_does_not_turn_the_drifting_odometry():
    # A laser's corrected poses jitter sideways. Drawn on the first-rotation, translation,
    # second-rotation split (sim.odometry.Odometry), a 1 cm sideways step is a quarter turn
    # with its rotation noise; here the noise scales with the step alone.
    path = np.array([(0.0, 0.01 * (k % 2), 0.0) for k in range(200)])
    ours = np.array([drifting_odometry(path, ALPHAS, seed)[-1, 2] for seed in range(10)])
    split = []
    for seed in range(10):
        odometer = Odometry(ALPHAS, np.random.default_rng(seed))
        for before, after in zip(path[:-1], path[1:], strict=True):
            odometer.update(tuple(before), tuple(after))
        split.append(odometer.pose[2])
    assert ours.std() < 0.1 * np.std(split)
    assert np.abs(ours).max() < np.radians(5.0)


def test_a_drifting_replay_keeps_the_scans_and_corrected_poses_and_drifts_from_each_start(
    data_dir,
):
    path = data_dir / "laser" / "intel" / "intel-corrected.log.gz"
    corrected = load_laser_log(path, 3, "corrected")
    drifting = load_laser_log(path, 3, "drifting", ALPHAS, 5)
    assert drifting.has_reference
    for c, d in zip(corrected.segments, drifting.segments, strict=True):
        assert d.corrected == c.corrected
        assert all(np.array_equal(a, b) for a, b in zip(c.ranges, d.ranges, strict=True))
        assert d.local[0] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
        gaps = [math.dist(a[:2], b[:2]) for a, b in zip(c.local, d.local, strict=True)]
        assert gaps[1] < 0.1  # one scan on: a step's noise
        assert max(gaps) > 0.5  # a third of the Intel log on: metres (10 m over the whole)
    again = load_laser_log(path, 3, "drifting", ALPHAS, 5)
    other = load_laser_log(path, 3, "drifting", ALPHAS, 6)
    assert again.segments[1].local == drifting.segments[1].local
    assert other.segments[1].local != drifting.segments[1].local


def test_each_robot_of_a_drifting_replay_drifts_its_own_way():
    path = _straight(40, 0.5)
    poses = [tuple(p) for p in path.tolist()]
    twin = Segment([np.ones(3)] * len(poses), poses, poses)
    log = LaserLog([twin, twin], np.zeros(3), None)
    first, second = with_drifting_odometry(log, ALPHAS, 1).segments
    assert first.local != second.local
    assert first.local == [tuple(p) for p in drifting_odometry(path, ALPHAS, 1).tolist()]


def test_drifting_needs_a_reference_and_poses_are_named():
    with pytest.raises(ValueError, match="poses must be one of corrected, odometry, drifting"):
        load_laser_log("unused.log", 3, "wheel")
    with pytest.raises(ValueError, match="sim.log_poses must be one of"):
        SimConfig(log_poses="wheel")
