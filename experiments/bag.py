"""A ROS 2 bag of a run, as one MCAP file (`fleetmap export RUN --mcap OUT.mcap`, or
run.record_mcap for OUT/run.mcap): Foxglove opens it and `ros2 bag play OUT.mcap` plays it.

It is written from the run's folder after the run, from what a recording run keeps besides its
usual outputs: every scan the sim sent (nodes/scans.npz, sim.record_scans) and the merger's map
stream (nodes/map_stream.bin). Topics, in sim time (messages of transport.ros2_messages):

    /map                  OccupancyGrid, the merged map at every map update (once a sim second)
    /frontiers            MarkerArray, its frontier cells then
    /goals                MarkerArray, an arrow from each robot to its goal (known starts only:
                          the merger logs goals in its clusters' frames)
    /tf                   map -> <robot>/map (its merge) and <robot>/map -> <robot>/base_link
                          (its own pose estimate), every tick
    /tf_static            world -> map
    /<robot>/scan         LaserScan, every scan (+inf: no return)
    /<robot>/odom         Odometry, the raw odometry of every scan, in <robot>/odom
    /<robot>/ground_truth Odometry, the sim's true pose of every scan, in world
    /<robot>/pose         PoseStamped, its estimate every tick, in map
    /<robot>/path         Path, its estimates so far every PATH_EVERY_S (one pose per
                          PATH_STEP_S) and at the end
    /<robot>/map          OccupancyGrid, its own map at the end, in <robot>/map

A robot's estimates are placed in the map frame by the merger's final alignment of its map (as
the rerun recording places them); a robot never merged has no pose, path or TF link.
"""

from __future__ import annotations

import csv
import heapq
import json
import math
import shutil
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleetmap.experiments.config import RunConfig, load_config
from fleetmap.experiments.monitor import StreamedMap
from fleetmap.gridmap.cells import classify
from fleetmap.gridmap.frontiers import cell_centres_m, extract_frontiers
from fleetmap.gridmap.mapio import load_cells, load_npz, ros_occupancy
from fleetmap.gridmap.transform import apply, compose
from fleetmap.sim.scan_log import SCANS_FILE
from fleetmap.transport.messages import DecodeError, MapUpdate
from fleetmap.transport.ros2_messages import (
    MAP_FRAME,
    WORLD_FRAME,
    Ros2Messages,
    base_frame,
    odom_frame,
    robot_map_frame,
)

MAP_STREAM_FILE = "map_stream.bin"
MAX_RECORD_BYTES = 1 << 28  # one map update of the stream (a 2^26-cell box at 4 B a cell)
PATH_EVERY_S = 10.0
PATH_STEP_S = 0.5
BAG_FILE = "run.mcap"


class MapStreamLog:
    """The merger's map updates as the orchestrator reads them, appended to
    nodes/map_stream.bin: each a 4-byte little-endian length and the update's bytes."""

    def __init__(self, nodes: Path):
        nodes.mkdir(parents=True, exist_ok=True)
        self._file = open(nodes / MAP_STREAM_FILE, "wb")  # noqa: SIM115  (open for the run)

    def add(self, update: MapUpdate) -> None:
        payload = update.encode()
        self._file.write(struct.pack("<I", len(payload)) + payload)

    def close(self) -> None:
        self._file.close()


def read_map_stream(path: Path) -> Iterator[MapUpdate]:
    """The updates of a map stream file; ValueError naming the file and the record that is
    cut short, too large or does not decode."""
    with open(path, "rb") as f:
        for n in range(1 << 62):
            head = f.read(4)
            if not head:
                return
            size = struct.unpack("<I", head)[0] if len(head) == 4 else -1
            if not 0 < size <= MAX_RECORD_BYTES:
                raise ValueError(f"{path}: record {n}: bad length")
            payload = f.read(size)
            if len(payload) != size:
                raise ValueError(f"{path}: record {n} is cut short")
            try:
                yield MapUpdate.decode(payload)
            except DecodeError as e:
                raise ValueError(f"{path}: record {n}: {e}") from e


@dataclass(frozen=True)
class _Run:
    """What a bag is made of, read from a run folder."""

    out: Path
    config: RunConfig
    end_s: float
    alignments: dict  # robot -> global-from-robot pose (merged robots)
    T_world_global: tuple

    @property
    def nodes(self) -> Path:
        return self.out / "nodes"

    @property
    def tick_s(self) -> float:
        return self.config.sim.tick_s


def write_bag(run_dir: str | Path, out_path: str | Path, distro: str = "jazzy") -> dict[str, int]:
    """Write run_dir's bag to out_path (a new .mcap file); returns {topic: messages}."""
    run_dir, out_path = Path(run_dir), Path(out_path)
    if out_path.suffix != ".mcap":
        raise ValueError(f"--mcap writes an MCAP file: {out_path} is no .mcap")
    if out_path.exists():
        raise ValueError(f"{out_path} exists already")
    run = _read_run(run_dir)
    msgs = Ros2Messages(distro)
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_path.parent) as tmp:
        bag = Path(tmp) / out_path.stem
        writer = Writer(bag, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        counts: dict[str, int] = {}
        with writer:
            connections = {}
            streams = [s for s in _streams(run, msgs) if s is not None]
            merged = heapq.merge(*streams, key=lambda item: item[0])
            for stamp_ns, topic, msg in merged:
                if topic not in connections:
                    connections[topic] = writer.add_connection(
                        topic, msg.__msgtype__, typestore=msgs.store
                    )
                writer.write(connections[topic], stamp_ns, msgs.serialize(msg))
                counts[topic] = counts.get(topic, 0) + 1
        shutil.move(bag / f"{bag.name}.mcap", out_path)
    return counts


def _read_run(run_dir: Path) -> _Run:
    if not (run_dir / "metrics.json").is_file():
        raise ValueError(f"{run_dir} is no finished run folder: no metrics.json")
    config = load_config(run_dir / "config.toml")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    if "log" in metrics:
        raise ValueError(f"{run_dir} is a replay: a bag is made of a simulated run")
    alignments = {
        r: tuple(float(v) for v in T)
        for r, T in load_npz(run_dir / "map.npz")["alignments"].items()
        if np.isfinite(T).all()
    }
    T_world_global = (0.0, 0.0, 0.0) if config.run.known_starts else tuple(config.run.starts[0])
    return _Run(run_dir, config, float(metrics["sim_time_s"]), alignments, T_world_global)


def _streams(run: _Run, msgs: Ros2Messages) -> list[Iterator | None]:
    """One time-ordered stream of (stamp [ns], topic, message) per source."""
    streams: list[Iterator | None] = [
        iter(
            [(0, "/tf_static", msgs.transforms([(WORLD_FRAME, MAP_FRAME, run.T_world_global)], 0))]
        ),
        _maps(run, msgs),
        _own_maps(run, msgs),
    ]
    if run.config.run.known_starts:
        streams.append(_goals(run, msgs))
    scans = run.nodes / SCANS_FILE
    if scans.is_file():
        with np.load(scans) as z:
            data = {k: z[k] for k in z.files}
        for r in run.config.run.robots:
            streams.append(_scans(r, data, msgs))
    for r in run.config.run.robots:
        estimate = _estimate(run, r)
        if estimate is not None and r in run.alignments:
            streams.append(_poses(r, estimate, run, msgs))
    return streams


def _ns(time_s: float) -> int:
    return round(time_s * 1e9)


def _maps(run: _Run, msgs: Ros2Messages) -> Iterator | None:
    path = run.nodes / MAP_STREAM_FILE
    if not path.is_file():
        return None
    c = run.config.merger
    mirror = StreamedMap(c.resolution_m)

    def stream():
        for update in read_map_stream(path):
            mirror.apply(update)
            g = mirror.grid
            if not (g.shape[0] and g.shape[1]):
                continue
            stamp = _ns(update.tick * run.tick_s)
            classes = mirror.classes()
            grid = msgs.occupancy_grid(ros_occupancy(classes), g.i0, g.j0, c.resolution_m, stamp)
            yield stamp, "/map", grid
            centres = cell_centres_m(
                extract_frontiers(classes, c.frontier_min_cells), g.i0, g.j0, c.resolution_m
            )
            yield stamp, "/frontiers", msgs.frontier_markers(centres, c.resolution_m, stamp)

    return stream()


def _own_maps(run: _Run, msgs: Ros2Messages) -> Iterator:
    """Each robot's own map at the end (the merger's layer of it), in its own frame."""
    stamp = _ns(run.end_s)
    layers = run.nodes / "layers.npz"
    res = run.config.merger.resolution_m
    for r in run.config.run.robots:
        cells = load_cells(layers, r)
        i0, j0 = cells["origin"]
        values = ros_occupancy(classify(cells["value"], cells["known"]))
        yield (
            stamp,
            f"/{r}/map",
            msgs.occupancy_grid(values, i0, j0, res, stamp, robot_map_frame(r)),
        )


def _scans(robot: str, data: dict, msgs: Ros2Messages) -> Iterator:
    ticks, ranges, odom = data[f"{robot}/tick"], data[f"{robot}/ranges"], data[f"{robot}/odom"]
    truth = data.get(f"{robot}/truth")
    tick_s, rmax = float(data["tick_s"]), float(data["max_range_m"])
    amin, ainc = float(data["angle_min_rad"]), float(data["angle_increment_rad"])
    for n, tick in enumerate(ticks):
        stamp = _ns(int(tick) * tick_s)
        beams = np.where(ranges[n] >= rmax, np.inf, ranges[n])  # the sim's max range: no return
        yield (
            stamp,
            f"/{robot}/scan",
            msgs.laser_scan(robot, beams, amin, ainc, rmax, stamp, tick_s),
        )
        yield (
            stamp,
            f"/{robot}/odom",
            msgs.odometry(tuple(odom[n]), stamp, odom_frame(robot), base_frame(robot)),
        )
        if truth is not None:
            yield (
                stamp,
                f"/{robot}/ground_truth",
                msgs.odometry(tuple(truth[n]), stamp, WORLD_FRAME, base_frame(robot)),
            )


def _estimate(run: _Run, robot: str) -> np.ndarray | None:
    """The robot's pose estimates (tick, x, y, yaw in its own frame), a crashed agent's first."""
    parts = [run.nodes / f"{robot}_trajectory_crashed.npy", run.nodes / f"{robot}_trajectory.npy"]
    found = [np.load(p) for p in parts if p.is_file()]
    found = [a for a in found if a.size]
    return np.concatenate(found) if found else None


def _poses(robot: str, estimate: np.ndarray, run: _Run, msgs: Ros2Messages) -> Iterator:
    T = run.alignments[robot]
    step = max(1, round(PATH_STEP_S / run.tick_s))
    every = max(1, round(PATH_EVERY_S / run.tick_s))
    path_poses: list[tuple] = []
    path_stamps: list[int] = []
    last = len(estimate) - 1
    for n, (tick, x, y, yaw) in enumerate(estimate):
        stamp = _ns(int(tick) * run.tick_s)
        local = (float(x), float(y), float(yaw))
        pose = compose(T, local)
        yield stamp, f"/{robot}/pose", msgs.pose_stamped(pose, stamp)
        links = [
            (MAP_FRAME, robot_map_frame(robot), T),
            (robot_map_frame(robot), base_frame(robot), local),
        ]
        yield stamp, "/tf", msgs.transforms(links, stamp)
        if n % step == 0 or n == last:
            path_poses.append(pose)
            path_stamps.append(stamp)
        if n % every == 0 or n == last:
            yield (
                stamp,
                f"/{robot}/path",
                msgs.path(np.asarray(path_poses), np.asarray(path_stamps), stamp),
            )


def _goals(run: _Run, msgs: Ros2Messages) -> Iterator:
    """The assignment after each goal event: arrows from the robots' estimated positions then
    to their goals."""
    path = run.nodes / "goals.csv"
    if not path.is_file():
        return
    estimates = {r: _estimate(run, r) for r in run.alignments}
    current: dict[str, tuple[float, float]] = {}
    with open(path, newline="") as f:
        events = list(csv.DictReader(f))
    for event in events:
        robot, t_s = event["robot"], float(event["t_s"])
        if event["event"] == "sent":
            current[robot] = (float(event["x_m"]), float(event["y_m"]))
        else:
            current.pop(robot, None)
        arrows = {}
        for r, goal in current.items():
            at = _position_at(estimates.get(r), run.alignments.get(r), t_s / run.tick_s)
            if at is not None and all(math.isfinite(v) for v in goal):
                arrows[r] = (at, goal)
        stamp = _ns(t_s)
        yield stamp, "/goals", msgs.goal_markers(arrows, stamp)


def _position_at(estimate: np.ndarray | None, T, tick: float) -> tuple[float, float] | None:
    """The estimated position in the global frame at the last estimate at or before tick."""
    if estimate is None or T is None:
        return None
    k = int(np.searchsorted(estimate[:, 0], tick, side="right")) - 1
    if k < 0:
        return None
    x, y = apply(T, float(estimate[k, 1]), float(estimate[k, 2]))
    return float(x), float(y)
