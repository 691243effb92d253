"""The rerun recording of a run: read back from OUT/recording.rrd, it holds the monitor's map and
scores every sim second and every robot's true and estimated pose every tick, and recording
changes nothing of the run."""

import csv

import numpy as np
import pytest

from fleetmap.experiments.api import run
from fleetmap.experiments.outputs import WALL_CLOCK_KEYS
from fleetmap.experiments.recorder import world_to_pixels
from fleetmap.gridmap.cells import FREE, OCCUPIED, UNKNOWN
from fleetmap.gridmap.scoring import TruthRaster


def test_world_points_land_on_their_truth_pixels():
    occupied = np.zeros((4, 6), bool)  # rows are y from j0 up, image rows from the top down
    truth = TruthRaster(occupied, 0.5, i0=-2, j0=1)
    xy = world_to_pixels(truth, np.array([-1.0, 0.25, 1.9]), np.array([0.5, 1.25, 2.4]))
    # x = -1.0 m is lattice i = -2 -> image column 0; y = 0.5 m is j = 1 -> 4 rows from the top
    assert xy.tolist() == [[0.0, 4.0], [2.5, 2.5], [pytest.approx(5.8), pytest.approx(0.2)]]


def test_a_bad_mode_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="--rerun must be one of off, save, spawn"):
        run(None, rerun="video", run={"out_dir": str(tmp_path / "x")})
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.sim
def test_a_saved_recording_holds_the_run_and_changes_nothing(tmp_path, rrd_columns):
    # Exact odometry: the estimates must then lie on the true poses (checked below).
    settings = {
        "sim": {"world_size_m": [12.0, 8.0], "max_sim_time_s": 15.0, "perfect_odometry": True},
        "agent": {"scan_matching": False},
    }
    plain, recorded = (
        run(
            None,
            rerun=mode,
            run={"robots": ["r0", "r1"], "seed": 4, "out_dir": str(tmp_path / mode)},
            **settings,
        )
        for mode in ("off", "save")
    )
    strip = (
        {k: v for k, v in r.metrics.items() if k not in WALL_CLOCK_KEYS} for r in (plain, recorded)
    )
    assert next(strip) == next(strip)
    assert not (plain.out_dir / "recording.rrd").exists()

    rec = rrd_columns(recorded.out_dir / "recording.rrd")
    timeline = list(csv.DictReader(open(recorded.out_dir / "timeline.csv")))
    assert len(timeline) >= 14
    # The monitor's scores, second by second.
    coverage = [v[0] for v in rec["/metrics/coverage"]["Scalars:scalars"]]
    assert rec["/metrics/coverage"]["sim_time"] == [float(r["t_s"]) for r in timeline]
    assert coverage == [float(r["coverage"]) for r in timeline]
    # The merged map on the truth raster, once a second, known cells growing.
    maps = rec["/world/map"]["SegmentationImage:buffer"]
    fmt = rec["/world/map"]["SegmentationImage:format"][-1][0]
    truth = np.array(rec["/world/truth"]["SegmentationImage:buffer"][0][0], np.uint8)
    truth = truth.reshape(fmt["height"], fmt["width"])
    assert len(maps) == len(timeline)
    first, last = (np.array(m[0], np.uint8).reshape(truth.shape) for m in (maps[0], maps[-1]))
    assert set(np.unique(last)) <= {UNKNOWN, FREE, OCCUPIED}
    assert (last != UNKNOWN).sum() > 1.5 * (first != UNKNOWN).sum()
    assert (truth[last == FREE] == FREE).mean() > 0.99  # the images line up with the truth
    # Every robot's true pose every tick, at its truth pixel.
    metrics = recorded.metrics
    with np.load(recorded.out_dir / "nodes" / "trajectories.npz") as z:
        for robot in ("r0", "r1"):
            poses = z[robot]
            positions = rec[f"/world/robots/{robot}"]["Points2D:positions"]
            drained = round(metrics["link"]["drain_time_s"] / 0.1)  # the final flush's ticks
            assert len(positions) == metrics["ticks"] + drained + 1 == len(poses)
            assert positions[-1][0] == pytest.approx(
                world_to_pixels(_truth_of(recorded.out_dir), poses[-1, 0], poses[-1, 1]).tolist(),
                abs=1e-4,
            )
            # ... which is free in the truth image: robots and images line up.
            u, v = np.floor(np.array([p[0] for p in positions])).astype(int).T
            assert (truth[v, u] == FREE).all()
            # With exact odometry the robot's own estimate, placed by the merger's alignment,
            # lies on its true pose (estimate k is the pose before the move of tick k).
            estimate = np.array(
                [p[0] for p in rec[f"/world/robots/{robot}/estimate"]["Points2D:positions"]]
            )
            assert len(estimate) == metrics["ticks"] + drained
            assert np.abs(estimate - np.array([p[0] for p in positions[:-1]])).max() < 1e-3
    goals = list(csv.DictReader(open(recorded.out_dir / "nodes" / "goals.csv")))
    sent = [g for g in goals if g["robot"] == "r0" and g["event"] == "sent"]
    assert sent and len(rec["/world/robots/r0/goal"]["Points2D:positions"]) == len(sent)


def _truth_of(out):
    """The run's truth raster, built again from its config.toml as the orchestrator does."""
    from fleetmap.experiments.config import load_config
    from fleetmap.sim.worlds import load_world

    c = load_config(out / "config.toml")
    return load_world(c.sim.world, c.run.seed, c.sim.world_size_m, c.sim.resolution_m).truth
