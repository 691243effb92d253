"""A run as a ROS 2 bag (experiments.bag): written at the run's end (run.record_mcap) and by
`fleetmap export --mcap`, read back with the mcap reader and with rosbags, and replayed through
the merger (`fleetmap replay BAG.mcap`) to the run's map."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from fleetmap.experiments.api import run
from fleetmap.experiments.cli import main as cli
from fleetmap.experiments.config import RunConfig
from fleetmap.experiments.replay import agreement, replay
from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.export import to_world
from fleetmap.gridmap.mapio import load_npz

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.sim]

mcap_reader = pytest.importorskip("mcap.reader", reason="the bag checks read with mcap")
pytest.importorskip("rosbags", reason="bags need rosbags: pip install '.[ros2]'")
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROBOTS = ["r0", "r1"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("bag") / "run"
    result = run(
        None,
        run={"robots": ROBOTS, "seed": 1, "out_dir": str(out), "record_mcap": True},
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 25.0},
    )
    return result


def _messages(path):
    """(topic, schema name, log time, message bytes) of every message, in file order."""
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        assert reader.get_header().profile == "ros2"
        return [
            (ch.topic, schema.name, msg.log_time, msg.data)
            for schema, ch, msg in reader.iter_messages(log_time_order=False)
        ]


def test_the_bag_holds_every_topic_with_its_counts_and_sim_time_stamps(recorded):
    out = recorded.out_dir
    bag = out / "run.mcap"
    msgs = _messages(bag)
    counts = Counter(t for t, *_ in msgs)
    sim = json.loads((out / "nodes" / "sim.json").read_text())
    tick_s = 0.1
    ticks = sim["ticks"] + round(sim["drain_time_s"] / tick_s)
    timeline_rows = len((out / "timeline.csv").read_text().splitlines()) - 1
    expected = {"/map": timeline_rows, "/frontiers": timeline_rows, "/tf_static": 1}
    for r in ROBOTS:
        estimates = len(np.load(out / "nodes" / f"{r}_trajectory.npy"))
        expected |= {
            f"/{r}/scan": ticks + 1,  # tick 0's scans to the last tick's
            f"/{r}/odom": ticks + 1,
            f"/{r}/ground_truth": ticks + 1,
            f"/{r}/pose": estimates,
            f"/{r}/map": 1,
        }
    for topic, n in expected.items():
        assert counts[topic] == n, topic
    assert counts["/tf"] == counts["/r0/pose"] + counts["/r1/pose"]
    assert counts["/r0/path"] >= 3 and counts["/goals"] >= 2
    # Every stamp is the message's log time: sim time, from 0 to the end of the run.
    ts = get_typestore(Stores.ROS2_JAZZY)
    per_topic: dict[str, list[int]] = {}
    for topic, typename, log_time, data in msgs:
        msg = ts.deserialize_cdr(data, typename)
        header = msg.transforms[0].header if topic.startswith("/tf") else _header(msg)
        if header is None:
            continue
        stamp = header.stamp.sec * 10**9 + header.stamp.nanosec
        assert stamp == log_time, topic
        per_topic.setdefault(topic, []).append(stamp)
    scans = per_topic["/r0/scan"]
    assert scans == [round(k * tick_s * 1e9) for k in range(ticks + 1)]
    assert max(per_topic["/map"]) == pytest.approx(sim["sim_time_s"] * 1e9, abs=1.1e9)
    for stamps in per_topic.values():
        assert stamps == sorted(stamps)


def _header(msg):
    if hasattr(msg, "header"):
        return msg.header
    if hasattr(msg, "markers"):
        return msg.markers[0].header if msg.markers else None
    return None


def test_rosbags_reads_the_scans_maps_and_truth_of_the_run(recorded):
    out = recorded.out_dir
    with np.load(out / "nodes" / "scans.npz") as z:
        ranges, truth = z["r1/ranges"], z["r1/truth"]
    with Reader(out / "run.mcap") as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/r1/scan"].msgtype == "sensor_msgs/msg/LaserScan"
        ts = get_typestore(Stores.ROS2_JAZZY)
        got = {
            topic: [ts.deserialize_cdr(raw, conns[topic].msgtype) for _, _, raw in msgs]
            for topic in ("/r1/scan", "/r1/ground_truth", "/map")
            for msgs in [list(reader.messages(connections=[conns[topic]]))]
        }
    # Scan 10 beam for beam (+inf where the sim's lidar saw nothing within its range).
    scan = got["/r1/scan"][10]
    expected = np.where(ranges[10] >= scan.range_max, np.inf, ranges[10])
    assert np.array_equal(scan.ranges, expected.astype(np.float32))
    assert scan.header.frame_id == "r1/base_link"
    gt = got["/r1/ground_truth"][10].pose.pose.position
    assert (gt.x, gt.y) == pytest.approx(tuple(truth[10, :2]))
    # The last /map is the run's final merged map.
    grid = got["/map"][-1]
    m = load_npz(out / "map.npz")
    classes = classify(m["logodds"], m["known"])
    data = np.asarray(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
    res = grid.info.resolution
    gi0 = round(grid.info.origin.position.x / res)
    gj0 = round(grid.info.origin.position.y / res)
    ros_classes = np.select([data == 100, data == 0], [OCCUPIED, FREE], 0).astype(np.uint8)
    on_map = _placed(ros_classes, gi0, gj0, classes.shape, int(m["i0"]), int(m["j0"]))
    assert np.array_equal(on_map, classes)


def _placed(classes, i0: int, j0: int, shape, ti0: int, tj0: int) -> np.ndarray:
    """A class map whose cell (0, 0) is lattice (i0, j0) on the window of the given shape whose
    cell (0, 0) is lattice (ti0, tj0) (unknown where it does not reach)."""
    out = np.zeros(shape, np.uint8)
    h, w = classes.shape
    r0, c0 = j0 - tj0, i0 - ti0
    rs, re = max(r0, 0), min(r0 + h, shape[0])
    cs, ce = max(c0, 0), min(c0 + w, shape[1])
    if rs < re and cs < ce:
        out[rs:re, cs:ce] = classes[rs - r0 : re - r0, cs - c0 : ce - c0]
    return out


def test_export_writes_the_same_bag_and_a_replay_of_it_gives_the_runs_map(recorded, tmp_path):
    out = recorded.out_dir
    again = tmp_path / "again.mcap"
    assert cli(["export", str(out), "--mcap", str(again)]) == 0
    first, second = _messages(out / "run.mcap"), _messages(again)
    assert Counter(t for t, *_ in first) == Counter(t for t, *_ in second)
    assert cli(["export", str(out), "--mcap", str(again)]) == 2  # never overwritten
    # The bag's scans and odometry through agents and merger again: the same map.
    result = replay(
        RunConfig().replace(run={"out_dir": str(tmp_path / "replay")}), again, None, "odometry"
    )
    assert result.metrics["robots"] == ROBOTS and result.metrics["all_merged"]
    replayed = load_npz(result.out_dir / "map.npz")
    res = float(replayed["resolution_m"])
    with np.load(out / "nodes" / "scans.npz") as z:
        T_world_replay = tuple(z["r0/truth"][0])  # a replay's frame: robot 0's first pose
    values, known, i0, j0 = to_world(
        replayed["logodds"],
        replayed["known"],
        res,
        int(replayed["i0"]),
        int(replayed["j0"]),
        T_world_replay,
    )
    m = load_npz(out / "map.npz")
    run_cls = classify(m["logodds"], m["known"])
    replay_cls = _placed(classify(values, known), i0, j0, run_cls.shape, int(m["i0"]), int(m["j0"]))
    agree = agreement(replay_cls, run_cls)
    assert agree["occupied_agreement"] >= 0.95
    assert agree["free_agreement"] >= 0.95
    assert agree["reference_covered"] >= 0.95
