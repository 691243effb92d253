"""Replaying real logs: segments, raw odometry, and a whole replay through the nodes."""

import math
import re

import numpy as np
import pytest

from fleetmap.agents.config import AgentConfig, matcher_for_step
from fleetmap.agents.local_slam import LocalSlam
from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.replay import _placements, _segment_pairs, replay, segment_overlaps
from fleetmap.experiments.studies.replay_logs import _overlap_columns
from fleetmap.gridmap.cells import FREE, UNKNOWN
from fleetmap.sim.carmen import flaser_angles, no_return_code, read_carmen
from fleetmap.sim.log_player import (
    LaserLog,
    LogPlayer,
    Segment,
    carmen_laser_log,
    load_laser_log,
    split_log,
)
from fleetmap.transport.messages import Scan


@pytest.fixture(scope="module")
def intel_path(data_dir):
    return data_dir / "laser" / "intel" / "intel-corrected.log.gz"


def test_segments_start_at_their_own_origin_and_cover_the_log(intel_path):
    log = read_carmen(intel_path)
    segs = split_log(log, 3, "corrected")
    assert sum(len(s.ranges) for s in segs) == len(log.scans)
    for s in segs:
        assert s.local[0] == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_odometry_mode_poses_differ_from_the_corrected_poses(intel_path):
    log = read_carmen(intel_path)
    corrected = split_log(log, 3, "corrected")
    odometry = split_log(log, 3, "odometry")
    gaps = [
        math.dist(c[:2], o[:2])
        for sc, so in zip(corrected, odometry, strict=True)
        for c, o in zip(sc.local, so.local, strict=True)
    ]
    assert max(gaps) > 0.5  # raw odometry drifts from the SLAM-corrected trajectory
    assert gaps[0] == pytest.approx(0.0, abs=1e-9)


def test_auto_matcher_names_the_map_matcher_for_dense_scans_only(intel_path):
    assert matcher_for_step("auto", 0.05) == "map"  # a sim's scans: 0.05 m at most per tick
    assert matcher_for_step("auto", 0.7) == "recent_scans"
    assert matcher_for_step("map", 0.7) == "map"  # a matcher named is kept
    assert AgentConfig().scan_matcher == "map"
    step_m = load_laser_log(intel_path, 3, "odometry").median_step_m()
    assert step_m == pytest.approx(0.68, abs=0.02)


def test_segment_overlap_is_the_share_of_its_known_cells_another_knows():
    angles = np.linspace(-math.pi / 2, math.pi / 2, 181)
    ranges = np.full(181, 4.0)  # a half disc of 4 m, a wall at its rim

    def seg(*poses):
        return Segment([ranges] * len(poses), list(poses), list(poses))

    here, half_on, far = (0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (50.0, 0.0, 0.0)
    log = LaserLog([seg(here), seg(here, half_on), seg(far)], angles, None)
    first, second, third = segment_overlaps(log, 30.0, 0.0)
    assert first[0] == 0.0 and first[2] == 0.0
    assert first[1] == pytest.approx(1.0, abs=1e-3)  # the second saw all of it
    assert 0.4 < second[0] < 0.6  # the first saw about the half of the second's at its own pose
    assert third == [0.0, 0.0, 0.0]


def test_segments_merged_with_each_other_but_not_the_first_are_scored_as_a_pair():
    """r1 and r2 overlap each other and merged with each other, not with r0, which overlaps
    neither by 30 %: each pair is scored in its own cluster, and none is left unmerged."""
    starts = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (10.0, 5.0, math.pi / 2)]
    segments = [Segment([], [s], [s]) for s in starts]
    robots = ["r0", "r1", "r2"]
    # r2's start in r1's frame, 0.05 m and 0.5 deg off the truth (0, 5, pi / 2).
    facts = {
        "cluster_start_alignments": {
            "r0": {"r0": [0.0, 0.0, 0.0]},
            "r1": {"r1": [0.0, 0.0, 0.0], "r2": [0.0, 5.05, math.pi / 2 + math.radians(0.5)]},
        }
    }
    overlaps = [[0.0, 0.2, 0.0], [0.25, 0.0, 0.4], [0.0, 0.5, 0.0]]
    placed = _placements(facts, robots, {})
    pairs = {r: _segment_pairs(k, robots, segments, placed, overlaps) for k, r in enumerate(robots)}
    assert not pairs["r0"]["r1"]["merged"] and pairs["r0"]["r1"]["error_m"] is None
    r1_r2, r2_r1 = pairs["r1"]["r2"], pairs["r2"]["r1"]
    assert r1_r2["merged"] and r1_r2["overlap"] == 0.4
    assert r1_r2["error_m"] == pytest.approx(0.05, abs=1e-4)
    assert r1_r2["error_deg"] == pytest.approx(0.5, abs=1e-4)
    # Seen from r2, r1's start is off by the 0.5 deg turn's lever of 5 m too (0.044 m).
    assert r2_r1["error_m"] == pytest.approx(math.hypot(0.05, 5 * math.radians(0.5)), abs=2e-3)
    segs = {r: {"overlap": max(overlaps[k]), "pairs": pairs[r]} for k, r in enumerate(robots)}
    columns = _overlap_columns(segs)
    assert columns["unmerged_overlapping"] == 0
    assert columns["merged_max_error_m"] == pytest.approx(0.05, abs=1e-3)
    # Had r0 overlapped r1 by 30 %, r0 and r1 would be unmerged segments that must merge.
    overlaps[0][1] = overlaps[1][0] = 0.3
    pairs = {r: _segment_pairs(k, robots, segments, placed, overlaps) for k, r in enumerate(robots)}
    segs = {r: {"overlap": max(overlaps[k]), "pairs": pairs[r]} for k, r in enumerate(robots)}
    assert _overlap_columns(segs)["unmerged_overlapping"] == 2


def _slam_along(log, config: AgentConfig, n_scans: int) -> LocalSlam:
    player = LogPlayer(log, 30.0)
    a = log.angles_rad
    slam = LocalSlam(config)
    for k in range(n_scans):
        ranges, odom = player.at(0, k)
        scan = Scan("r0", k, ranges, float(a[0]), float(a[1] - a[0]), 30.0, odom, None)
        slam.update(scan, odom)
    return slam


def _matched_share(log, config: AgentConfig, n_scans: int) -> float:
    return _slam_along(log, config, n_scans).scans_matched / (n_scans - 1)


def test_the_graph_trajectory_is_the_final_nodes_by_tick(intel_path):
    log = load_laser_log(intel_path, 1, "odometry")
    slam = _slam_along(log, AgentConfig(matcher="recent_scans"), 120)
    graph = slam.graph_trajectory()
    assert graph.shape == (len(slam.loop_closer.poses), 4)
    assert 100 <= len(graph) <= 120  # a node per scan that moved 0.2 m or turned 2 deg
    assert np.all(np.diff(graph[:, 0]) > 0)  # ticks, increasing
    np.testing.assert_allclose(graph[:, 1:], np.asarray(slam.loop_closer.poses))


def test_the_thinned_intel_scans_need_the_recent_scans_matcher(intel_path):
    """Scans 0.7 m apart: the map matcher's small window misses most of them; the matcher
    "auto" names for them finds nearly all."""
    log = load_laser_log(intel_path, 1, "odometry")
    chosen = matcher_for_step("auto", log.median_step_m())
    assert chosen == "recent_scans"
    map_share = _matched_share(log, AgentConfig(matcher="map", loop_closure=False), 150)
    chosen_share = _matched_share(log, AgentConfig(matcher=chosen, loop_closure=False), 150)
    assert map_share < 0.6
    assert chosen_share > 0.95


def test_no_return_codes_become_no_return_beams(intel_path):
    log = read_carmen(intel_path)
    assert no_return_code(log) == pytest.approx(81.83)  # the Intel log's SICK code
    player = LogPlayer(carmen_laser_log(log, 3, "corrected"), 30.0)
    ranges, pose = player.at(0, 0)
    raw = player.segments[0].ranges[0]
    assert np.array_equal(np.isinf(ranges), raw >= 81.82)
    assert np.isinf(ranges).sum() > 0  # the first Intel scan holds no-returns
    finite = ranges[np.isfinite(ranges)]
    assert finite.max() <= 30.0 and pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert player.at(0, player.n_ticks + 5) is None
    assert flaser_angles(181)[-1] == pytest.approx(math.pi / 2)
    assert flaser_angles(180)[-1] == pytest.approx(math.radians(89.0))


def test_a_largest_range_held_by_few_beams_is_a_return_not_a_code(intel_path):
    log = read_carmen(intel_path)
    log.scans[0].ranges_m[0] = 95.0  # one beam above the code
    assert no_return_code(log) is None


@pytest.mark.slow
@pytest.mark.network
def test_intel_replay_with_corrected_poses_merges_every_segment(
    intel_path, tmp_path, capsys, rrd_columns
):
    m = replay(
        RunConfig().replace(run={"out_dir": str(tmp_path)}),
        intel_path,
        3,
        "corrected",
        progress=True,
        rerun="save",
    ).metrics
    # The progress line counts sim time up to the end: the longest segment (910 scans in 3,
    # one per 0.1 s tick) and the 60 s drain.
    shown = re.findall(r"sim +([0-9.]+) s of ([0-9.]+) s", capsys.readouterr().out)
    assert shown and {end for _, end in shown} == {"90.4"}
    assert 0 <= float(shown[0][0]) < float(shown[-1][0]) <= 90.4
    assert m["all_merged"]
    for r, s in m["segments"].items():
        assert s["error_m"] < 0.10 and s["error_deg"] < 1.0, r
        # The agents take the corrected poses as they are: their trajectories are the truth.
        t = s["trajectory"]
        assert t["ate_rmse_m"] < 1e-6 and t["rpe_1m"]["translation_m"] < 1e-6, r
        assert t["rpe_10m"]["pairs"] > 100, r
        assert s["graph_trajectory"] is None, r  # no scan matching: no pose graph
        assert s["overlap"] > 0.5, r  # the thirds of the Intel log map the same building
        for other, pair in s["pairs"].items():  # every pair in the one cluster, each within
            assert pair["merged"] and pair["error_m"] < 0.10 and pair["error_deg"] < 1.0, other
    assert m["matcher"] is None
    assert m["occupied_agreement"] >= 0.90 and m["free_agreement"] >= 0.95
    assert m["reference_covered"] >= 0.80
    assert (tmp_path / "map.yaml").exists() and (tmp_path / "robots" / "r2.yaml").exists()
    _check_recording(rrd_columns(tmp_path / "recording.rrd"), tmp_path, m)


def _check_recording(rec, out, m):
    """The replay's recording: the merged map every sim second over the reference map, in the
    log's frame, and every robot's log pose and own estimate every tick."""
    assert rec["/world/map"]["sim_time"] == [float(t) for t in range(int(m["sim_time_s"]) + 1)]
    fmt = rec["/world/map"]["SegmentationImage:format"][-1][0]
    ref = np.array(rec["/world/truth"]["SegmentationImage:buffer"][0][0], np.uint8)
    ref = ref.reshape(fmt["height"], fmt["width"])
    first, last = (
        np.array(rec["/world/map"]["SegmentationImage:buffer"][k][0], np.uint8).reshape(ref.shape)
        for k in (0, -1)
    )
    assert (last != UNKNOWN).sum() > 10 * (first != UNKNOWN).sum()
    assert (ref[last == FREE] == FREE).mean() >= 0.95  # the images line up
    with np.load(out / "nodes" / "trajectories.npz") as z:
        for robot in m["robots"]:
            true_px = np.array([p[0] for p in rec[f"/world/robots/{robot}"]["Points2D:positions"]])
            assert len(true_px) == len(z[robot])
            assert (ref[true_px[:, 1].astype(int), true_px[:, 0].astype(int)] == FREE).mean() > 0.9
            # Corrected poses: the robot's estimate, placed by the merger's alignment of its
            # map, lies on its log pose within the alignment's error (0.10 m: 2 pixels).
            est_px = np.array(
                [p[0] for p in rec[f"/world/robots/{robot}/estimate"]["Points2D:positions"]]
            )
            assert np.abs(est_px[: len(true_px)] - true_px).max() < 2.0
