"""The offline local-SLAM study on the real laser logs (experiments.studies.slam_logs)."""

import numpy as np
import pytest

from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.outputs import pose_errors
from fleetmap.experiments.studies.slam_logs import (
    config_with,
    log_path,
    run_log,
    summarise,
    summary,
)
from fleetmap.sim.log_player import load_laser_log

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
