"""The offline local-SLAM study on the real laser logs (experiments.studies.slam_logs)."""

import numpy as np
import pytest

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.outputs import pose_errors
from fleetmap.experiments.studies.slam_logs import (
    config_with,
    drifting_odometry,
    log_path,
    run_log,
    summarise,
    summary,
)
from fleetmap.sim.log_player import load_laser_log
from fleetmap.sim.odometry import Odometry

SCANS = 200  # Intel's first 200 scans: about 110 m of path, its first loops


def test_the_oracle_front_end_holds_each_scan_at_its_corrected_pose_until_a_loop_closes(
    data_dir,
):
    run = run_log(RunConfig(), "intel", "corrected", SCANS)
    first_loop = run.slam.loop_ticks[0]
    assert first_loop > 30  # loops are searched against submaps 30 nodes old and older
    assert np.abs(run.online[:first_loop] - run.truth[:first_loop]).max() < 1e-9
    row = summarise("intel", run)
    assert row["step_error_m_p50"] < 1e-9 and row["step_error_deg_p50"] < 1e-6
    assert row["loops_trusted"] >= 10 and row["loops_wrong"] == 0


def test_matching_keeps_intel_far_nearer_the_corrected_poses_than_its_odometry(data_dir):
    run = run_log(RunConfig(), "intel", "matched", SCANS)
    odometry = np.asarray(load_laser_log(log_path("intel"), 1, "odometry").segments[0].local)
    own = pose_errors(odometry[:SCANS], run.truth)["ate_rmse_m"]
    row = summarise("intel", run)
    assert row["scans"] == SCANS and row["matcher"] == "recent_scans"
    assert row["ate_odometry_m"] == round(own, 3)  # the baseline the row starts from
    assert row["ate_online_m"] < 0.5 * own  # in its start frame it is 1.2 m off by then
    assert row["ate_graph_aligned_m"] < row["ate_online_m"]
    assert row["loops_trusted"] >= 10 and row["loops_wrong"] == 0


def test_settings_are_table_dot_key_and_checked():
    assert config_with(["agent.submap_nodes=20"]).agent.submap_nodes == 20
    with pytest.raises(ValueError, match="TABLE.KEY=VALUE"):
        config_with(["submap_nodes=20"])
    with pytest.raises(ValueError, match="unknown key 'agent.nope'"):
        config_with(["agent.nope=1"])


def test_the_summary_counts_the_logs_within_the_mark():
    rows = [
        {"log": "a", "ate_graph_m": 0.05, "ate_graph_aligned_m": 0.04},
        {"log": "b", "ate_graph_m": 0.30, "ate_graph_aligned_m": 0.09},
        {"log": "c"},  # no graph: not counted
    ]
    line = summary(rows)
    assert line.startswith("3 logs")
    assert "ate_graph_m median 0.175, 1 within 0.1 m" in line
    assert "ate_graph_aligned_m median 0.065, 2 within 0.1 m" in line


def test_a_run_needs_two_scans_and_a_known_front_end():
    with pytest.raises(ValueError, match="at least 2"):
        run_log(RunConfig(), "intel", "matched", 1)
    with pytest.raises(ValueError, match="front end must be one of"):
        run_log(RunConfig(), "intel", "exact")


def test_scans_are_matched_unless_the_settings_say_otherwise():
    assert config_with([]).agent.scan_matching
    assert not config_with(["agent.scan_matching=false"]).agent.scan_matching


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
