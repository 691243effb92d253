"""The rerun recording of a run: read back from OUT/recording.rrd, it holds the monitor's map,
its frontiers and scores every sim second, every robot's true and estimated pose every tick, its
scans, the assignment and its own map, the merges and loop closures; recording changes nothing
of the run; a served recording answers on its ports."""

import csv
import json
import socket
import time
import urllib.request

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
    with pytest.raises(ValueError, match="--rerun must be one of off, save, spawn, connect, serve"):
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
    _check_views(rec, recorded, truth, timeline, sent)


def _check_views(rec, recorded, truth, timeline, sent) -> None:
    """The frontiers, scans, assignment and own maps against the truth and the run's files."""
    raster = _truth_of(recorded.out_dir)
    occupied_near = np.zeros_like(truth, bool)  # within a pixel of a wall
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            occupied_near |= np.roll(np.roll(truth == OCCUPIED, dr, 0), dc, 1)
    # Frontier cells every second, on the map's free cells (free in the truth).
    fronts = rec["/world/frontiers"]["Points2D:positions"]
    assert len(fronts) == len(timeline) and len(fronts[0]) > 20
    u, v = np.floor(np.array(fronts[0])).astype(int).T
    assert (truth[v, u] == FREE).mean() > 0.95
    # Every scan a line strip whose points lie on the truth's walls.
    drained = round(recorded.metrics["link"]["drain_time_s"] / 0.1)
    strips = rec["/world/robots/r1/scan"]["LineStrips2D:strips"]
    assert len(strips) == recorded.metrics["ticks"] + drained + 1
    points = np.concatenate([np.array(s[0]) for s in strips[::10]])
    pu, pv = np.floor(points).astype(int).T
    assert occupied_near[pv, pu].mean() > 0.9
    # The assignment: arrows ending at the goal sent, drawn while the robot drives to it.
    arrows = rec["/world/robots/r0/assignment"]
    ends = [
        np.array(o[0]) + np.array(v[0])
        for o, v in zip(arrows["Arrows2D:origins"], arrows["Arrows2D:vectors"], strict=True)
    ]
    first_goal = world_to_pixels(raster, float(sent[0]["x_m"]), float(sent[0]["y_m"]))
    assert np.abs(ends[0] - first_goal).max() < 1e-3
    # Each robot's own map, placed by its alignment: free where the truth is free.
    fmt = rec["/world/robots/r1/own_map"]["SegmentationImage:format"][0][0]
    own = np.array(rec["/world/robots/r1/own_map"]["SegmentationImage:buffer"][0][0], np.uint8)
    own = own.reshape(fmt["height"], fmt["width"])
    assert (own == FREE).sum() > 1000 and (truth[own == FREE] == FREE).mean() > 0.99


def test_merges_undone_merges_and_loop_closures_are_events(tmp_path, rrd_columns):
    """From the files a run leaves (merger.json, a robot's facts, its true path)."""
    from fleetmap.experiments.recorder import Recorder

    nodes = tmp_path / "nodes"
    nodes.mkdir()
    (nodes / "merger.json").write_text(
        json.dumps(
            {
                "merges": [
                    {"time_s": 12.0, "target": "r0", "source": "r1", "T": [0, 0, 0], "score": 0.8},
                    {
                        "time_s": 20.0,
                        "target": "r0",
                        "source": "r2",
                        "T": [1, 0, 0],
                        "score": 0.6,
                        "undone_at_s": 31.5,
                        "undone_conflicts": [0.2, 0.1],
                    },
                ]
            }
        )
    )
    (nodes / "r0.json").write_text(json.dumps({"loop_closure_ticks": [50, 120]}))
    path = np.array([[1.0 + 0.01 * k, 1.0, 0.0] for k in range(200)])
    np.savez(nodes / "trajectories.npz", r0=path)
    truth = TruthRaster(np.zeros((40, 60), bool), 0.05, i0=0, j0=0)
    recorder = Recorder("save", tmp_path, truth, "events-test", 0.2)
    recorder._log_events(tmp_path, 0.1)
    recorder.close()
    rec = rrd_columns(tmp_path / "recording.rrd")
    texts = [t[0] for t in rec["/events"]["TextLog:text"]]
    assert rec["/events"]["sim_time"] == pytest.approx([5.0, 12.0, 12.0, 20.0, 31.5])
    assert texts.count("loop closure: r0") == 2
    assert "merge: r1 into r0 (score 0.80)" in texts and "merge undone: r2 from r0" in texts
    times = dict(zip(texts, rec["/events"]["sim_time"], strict=True))
    assert times["merge undone: r2 from r0"] == pytest.approx(31.5)
    loops = rec["/world/robots/r0/loop_closures"]
    assert loops["sim_time"] == pytest.approx([5.0, 12.0])
    assert loops["Points2D:positions"][1][0] == pytest.approx(
        world_to_pixels(truth, 1.0 + 0.01 * 120, 1.0).tolist()
    )


def test_a_served_recording_answers_on_its_ports(tmp_path, monkeypatch):
    from fleetmap.experiments.recorder import Recorder
    from fleetmap.transport.bus import free_tcp_port

    grpc_port, web_port = free_tcp_port(), free_tcp_port()
    monkeypatch.setenv("RERUN_GRPC_PORT", str(grpc_port))
    monkeypatch.setenv("RERUN_WEB_PORT", str(web_port))
    truth = TruthRaster(np.zeros((20, 30), bool), 0.05, i0=0, j0=0)
    recorder = Recorder("serve", tmp_path, truth, "serve-test", 0.2)
    assert recorder.served is not None and str(grpc_port) in recorder.served
    status, page = None, b""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=2.0) as r:
                status, page = r.status, r.read()
            break
        except OSError:
            time.sleep(0.2)
    assert status == 200 and b"<html" in page.lower()
    with socket.create_connection(("127.0.0.1", grpc_port), timeout=2.0):
        pass  # the recording's gRPC server accepts viewers
    recorder.close()
    assert not (tmp_path / "recording.rrd").exists()


def _truth_of(out):
    """The run's truth raster, built again from its config.toml as the orchestrator does."""
    from fleetmap.experiments.config import load_config
    from fleetmap.sim.worlds import load_world

    c = load_config(out / "config.toml")
    return load_world(c.sim.world, c.run.seed, c.sim.world_size_m, c.sim.resolution_m).truth
