"""The merged map, each robot's map, pose and path, the frontiers, the assignment and the
frames as ROS 2 topics over Zenoh the way rmw_zenoh carries them, so `ros2 topic echo /map`
and RViz2 see them through an `rmw_zenohd` with no ROS installed here (docs/ros2.md). The
messages are transport.ros2_messages'.

rmw_zenoh's wire, for the distributions named in DISTROS:

- key: `<domain>/<topic without its leading '/'>/<pkg>::msg::dds_::<Type>_/<type hash>`, the
  hash REP-2016's `RIHS01_<hex>` (Jazzy and later) or `TypeHashNotSupported` (Humble);
- payload: CDR (XCDR1, little endian) with its 4-byte encapsulation header, serialised by
  rosbags' typestore;
- attachment (rmw_zenoh drops samples without one): the 33-byte `int64 seq | int64 source
  timestamp [ns] | 16-byte publisher gid` of Jazzy 0.2.4 and later, or Humble's label/value
  pairs;
- `/map` and each `/<robot>/map` latched (RELIABLE, TRANSIENT_LOCAL, depth 1): an advanced
  publisher whose cache holds the last map for late subscribers, as rmw_zenoh's own; the rest
  volatile;
- liveliness tokens of the node and of each publisher, so `ros2 topic list` shows them.

This is a separate session, a client of the ROS system's router (run.ros2_router), not of the
run's own bus: the run's router admits only the run's nodes, and a ROS graph has its own.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import zenoh
import zenoh.ext

from fleetmap.transport.ros2_messages import (
    MAP_FRAME,
    MAP_TYPE,
    MARKERS_TYPE,
    PATH_TYPE,
    POSE_TYPE,
    TF_TYPE,
    UPDATE_TYPE,
    Ros2Messages,
    base_frame,
    robot_map_frame,
)
from fleetmap.transport.settings import ROS2_DISTROS as DISTROS

NODE_NAME = "fleetmap_merger"
# RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1 in rmw_zenoh's QoS string (defaults left empty); and
# rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST 42), all fields left empty.
LATCHED_QOS = ":1:,1:,:,:,,"
VOLATILE_QOS = "::,:,:,:,,"
FULL_MAP_EVERY = 10  # map updates between whole /map messages (the rest go as /map_updates)


def dds_type_name(typename: str) -> str:
    """nav_msgs/msg/OccupancyGrid -> nav_msgs::msg::dds_::OccupancyGrid_."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, typename: str, type_hash: str) -> str:
    """rmw_zenoh's key expression of a topic."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def attachment(distro: str, seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment of one sample."""
    seq_v, stamp_v = zenoh.ext.Int64(seq), zenoh.ext.Int64(stamp_ns)
    if distro == "jazzy":
        return zenoh.ext.z_serialize((seq_v, stamp_v, gid)).to_bytes()
    return zenoh.ext.z_serialize(
        ("sequence_number", seq_v, "source_timestamp", stamp_v, "source_gid", gid)
    ).to_bytes()


@dataclass
class _Topic:
    key: str
    typename: str
    gid: bytes
    publisher: object
    seq: int = 0


@dataclass
class RobotView:
    """What the bridge publishes of one robot each map update: its own map (int8
    OccupancyGrid values in its own frame, with its lowest cell's lattice index); once it is
    merged, its pose in the global frame and in its own map's frame, that frame's alignment
    into the global one, and its goal in the global frame (x [m], y [m], yaw [rad])."""

    own_map: tuple[np.ndarray, int, int] | None = None
    pose: tuple[float, float, float] | None = None
    local_pose: tuple[float, float, float] | None = None
    alignment: tuple[float, float, float] | None = None
    goal_xy: tuple[float, float] | None = None


@dataclass
class _RobotTopics:
    map: _Topic
    pose: _Topic
    path: _Topic
    path_poses: list = field(default_factory=list)
    path_stamps: list = field(default_factory=list)


class Ros2Bridge:
    """Publishes the merged map, the robots, the frontiers and the goals as ROS 2 topics.

    Topics: /map (OccupancyGrid, latched), /map_updates (OccupancyGridUpdate), /frontiers and
    /goals (MarkerArray), /tf (map -> <robot>/map, the merge; <robot>/map -> <robot>/base_link,
    the robot's pose), and per robot /<robot>/map (its own map in its own frame, latched),
    /<robot>/pose (PoseStamped) and /<robot>/path (Path), in the global frame once merged.

    Parameters
    ----------
    router : the ROS system's Zenoh router endpoint (an rmw_zenohd), e.g. "tcp/127.0.0.1:7447".
    domain : ROS_DOMAIN_ID.
    distro : one of DISTROS (the attachment and type hash formats).
    robots : the run's robots.
    """

    def __init__(self, router: str, domain: int, distro: str, robots: list[str]):
        if distro not in DISTROS:
            raise ValueError(f"run.ros2_distro must be one of {', '.join(DISTROS)}, got {distro!r}")
        self.distro, self.domain = distro, domain
        self.msgs = Ros2Messages(distro)
        self.store = self.msgs.store
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{router}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "true")  # an advanced publisher needs it
        self.session = zenoh.open(conf)
        self._zid = str(self.session.zid())
        self._entities = 0
        self._tokens = [self._token(f"{self._zid}/0/0/NN/%/%/{NODE_NAME}")]
        self.map = self._topic("/map", MAP_TYPE, latched=True)
        self.updates = self._topic("/map_updates", UPDATE_TYPE)
        self.frontiers = self._topic("/frontiers", MARKERS_TYPE)
        self.goals = self._topic("/goals", MARKERS_TYPE)
        self.tf = self._topic("/tf", TF_TYPE)
        self.robots = {
            r: _RobotTopics(
                self._topic(f"/{r}/map", MAP_TYPE, latched=True),
                self._topic(f"/{r}/pose", POSE_TYPE),
                self._topic(f"/{r}/path", PATH_TYPE),
            )
            for r in robots
        }
        self._published = 0
        self._window: tuple[int, int, int, int] | None = None
        self._last: np.ndarray | None = None  # the values last sent, whole or as updates

    def type_hash(self, typename: str) -> str:
        """The REP-2016 hash rmw_zenoh puts in keys (Humble: none)."""
        return self.msgs.type_hash(typename)

    def _token(self, rest: str):
        return self.session.liveliness().declare_token(f"@ros2_lv/{self.domain}/{rest}")

    def _topic(self, topic: str, typename: str, latched: bool = False) -> _Topic:
        h = self.type_hash(typename)
        key = topic_key(self.domain, topic, typename, h)
        mangled = topic.replace("/", "%")
        qos = LATCHED_QOS if latched else VOLATILE_QOS
        self._entities += 1
        self._tokens.append(
            self._token(
                f"{self._zid}/0/{self._entities}/MP/%/%/{NODE_NAME}/{mangled}/"
                f"{dds_type_name(typename)}/{h}/{qos}"
            )
        )
        if latched:
            pub = zenoh.ext.declare_advanced_publisher(
                self.session,
                key,
                cache=zenoh.ext.CacheConfig(max_samples=1),
                publisher_detection=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        else:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        gid = hashlib.blake2b(key.encode(), digest_size=16).digest()
        return _Topic(key, typename, gid, pub)

    def _put(self, topic: _Topic, msg, stamp_ns: int) -> None:
        topic.seq += 1
        topic.publisher.put(
            self.msgs.serialize(msg),
            encoding=zenoh.Encoding.APPLICATION_CDR,
            attachment=attachment(self.distro, topic.seq, stamp_ns, topic.gid),
        )

    def publish(
        self,
        values: np.ndarray,
        i0: int,
        j0: int,
        resolution_m: float,
        time_s: float,
        robots: dict[str, RobotView],
        frontier_xy_m: np.ndarray,
        last: bool = False,
    ) -> None:
        """One map update: the merged map (see publish_map), the frontiers' cells (N, 2) [m],
        and every robot of robots; each robot's own map only with the whole map (every
        FULL_MAP_EVERY updates and the last)."""
        stamp_ns = round(time_s * 1e9)
        whole = self.publish_map(values, i0, j0, resolution_m, time_s, whole=last)
        self._put(
            self.frontiers,
            self.msgs.frontier_markers(frontier_xy_m, resolution_m, stamp_ns),
            stamp_ns,
        )
        arrows, links = {}, []
        for r, view in robots.items():
            topics = self.robots[r]
            if whole and view.own_map is not None:
                own, oi, oj = view.own_map
                grid = self.msgs.occupancy_grid(
                    own, oi, oj, resolution_m, stamp_ns, robot_map_frame(r)
                )
                self._put(topics.map, grid, stamp_ns)
            pose = view.pose
            if pose is None:
                continue
            links.append((MAP_FRAME, robot_map_frame(r), view.alignment))
            links.append((robot_map_frame(r), base_frame(r), view.local_pose))
            self._put(topics.pose, self.msgs.pose_stamped(pose, stamp_ns), stamp_ns)
            topics.path_poses.append(pose)
            topics.path_stamps.append(stamp_ns)
            path = self.msgs.path(
                np.asarray(topics.path_poses), np.asarray(topics.path_stamps), stamp_ns
            )
            self._put(topics.path, path, stamp_ns)
            if view.goal_xy is not None:
                arrows[r] = (pose[:2], view.goal_xy)
        if links:
            self._put(self.tf, self.msgs.transforms(links, stamp_ns), stamp_ns)
        self._put(self.goals, self.msgs.goal_markers(arrows, stamp_ns), stamp_ns)

    def publish_map(
        self,
        values: np.ndarray,
        i0: int,
        j0: int,
        resolution_m: float,
        time_s: float,
        whole: bool = False,
    ) -> bool:
        """The merged map (int8 OccupancyGrid values, row 0 at the lowest y; cell (0, 0) is
        lattice (i0, j0)): a whole OccupancyGrid on /map when its window changed and every
        FULL_MAP_EVERY calls, else an OccupancyGridUpdate on /map_updates of the box that
        changed; whole: a whole one in any case (the run's last map, which stays latched).
        Returns whether it went whole."""
        h, w = values.shape
        stamp_ns = round(time_s * 1e9)
        window = (i0, j0, w, h)
        whole = whole or window != self._window or self._published % FULL_MAP_EVERY == 0
        self._published += 1
        if whole or self._last is None:
            grid = self.msgs.occupancy_grid(values, i0, j0, resolution_m, stamp_ns)
            self._put(self.map, grid, stamp_ns)
            whole = True
        else:
            changed = np.argwhere(values != self._last)
            if changed.size:
                (r0, c0), (r1, c1) = changed.min(axis=0), changed.max(axis=0) + 1
                update = self.msgs.grid_update(values[r0:r1, c0:c1], c0, r0, stamp_ns)
                self._put(self.updates, update, stamp_ns)
        self._window, self._last = window, values
        return whole

    def close(self) -> None:
        topics = [self.map, self.updates, self.frontiers, self.goals, self.tf]
        for t in self.robots.values():
            topics += [t.map, t.pose, t.path]
        for t in topics:
            t.publisher.undeclare()
        for token in self._tokens:
            token.undeclare()
        self.session.close()
