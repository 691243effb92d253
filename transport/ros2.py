"""The merged map, and each robot's pose, as ROS 2 topics over Zenoh the way rmw_zenoh carries
them, so `ros2 topic echo /map` and RViz2 see them through an `rmw_zenohd` with no ROS
installed here (docs/ros2.md).

rmw_zenoh's wire, for the distributions named in DISTROS:

- key: `<domain>/<topic without its leading '/'>/<pkg>::msg::dds_::<Type>_/<type hash>`, the
  hash REP-2016's `RIHS01_<hex>` (Jazzy and later) or `TypeHashNotSupported` (Humble);
- payload: CDR (XCDR1, little endian) with its 4-byte encapsulation header, serialised by
  rosbags' typestore;
- attachment (rmw_zenoh drops samples without one): the 33-byte `int64 seq | int64 source
  timestamp [ns] | 16-byte publisher gid` of Jazzy 0.2.4 and later, or Humble's label/value
  pairs;
- `/map` latched (RELIABLE, TRANSIENT_LOCAL, depth 1): an advanced publisher whose cache holds
  the last map for late subscribers, as rmw_zenoh's own; `/map_updates` and the poses volatile;
- liveliness tokens of the node and of each publisher, so `ros2 topic list` shows them.

This is a separate session, a client of the ROS system's router (run.ros2_router), not of the
run's own bus: the run's router admits only the run's nodes, and a ROS graph has its own.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import zenoh
import zenoh.ext

from fleetmap.transport.settings import ROS2_DISTROS as DISTROS

NODE_NAME = "fleetmap_merger"
# RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1 in rmw_zenoh's QoS string (defaults left empty); and
# rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST 42), all fields left empty.
LATCHED_QOS = ":1:,1:,:,:,,"
VOLATILE_QOS = "::,:,:,:,,"
FULL_MAP_EVERY = 10  # map updates between whole /map messages (the rest go as /map_updates)

UPDATE_MSG = """std_msgs/Header header
int32 x
int32 y
uint32 width
uint32 height
int8[] data
"""
MAP_TYPE = "nav_msgs/msg/OccupancyGrid"
UPDATE_TYPE = "map_msgs/msg/OccupancyGridUpdate"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"


def _typestore(distro: str):
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as e:
        raise ValueError("run.ros2_router needs rosbags (pip install 'fleetmap[ros2]')") from e
    store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(UPDATE_MSG, UPDATE_TYPE))
    return store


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


class Ros2Bridge:
    """Publishes the merged map and the robots' poses as ROS 2 topics.

    Parameters
    ----------
    router : the ROS system's Zenoh router endpoint (an rmw_zenohd), e.g. "tcp/127.0.0.1:7447".
    domain : ROS_DOMAIN_ID.
    distro : one of DISTROS (the attachment and type hash formats).
    robots : the run's robots (a pose topic each, /<robot>/pose).
    frame_id : the frame of the merged map and the poses.
    """

    def __init__(
        self,
        router: str,
        domain: int,
        distro: str,
        robots: list[str],
        frame_id: str = "map",
    ):
        if distro not in DISTROS:
            raise ValueError(f"run.ros2_distro must be one of {', '.join(DISTROS)}, got {distro!r}")
        self.distro, self.domain, self.frame_id = distro, domain, frame_id
        self.store = _typestore(distro)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{router}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "true")  # an advanced publisher needs it
        self.session = zenoh.open(conf)
        zid = str(self.session.zid())
        self._tokens = [self._token(f"{zid}/0/0/NN/%/%/{NODE_NAME}")]
        self.map = self._topic("/map", MAP_TYPE, LATCHED_QOS, zid, 1, latched=True)
        self.updates = self._topic("/map_updates", UPDATE_TYPE, VOLATILE_QOS, zid, 2)
        self.poses = {
            r: self._topic(f"/{r}/pose", POSE_TYPE, VOLATILE_QOS, zid, 3 + k)
            for k, r in enumerate(robots)
        }
        self._published = 0
        self._window: tuple[int, int, int, int] | None = None
        self._last: np.ndarray | None = None  # the values last sent, whole or as updates

    def type_hash(self, typename: str) -> str:
        """The REP-2016 hash rmw_zenoh puts in keys (Humble: none)."""
        return (
            self.store.hash_rihs01(typename) if self.distro == "jazzy" else "TypeHashNotSupported"
        )

    def _token(self, rest: str):
        return self.session.liveliness().declare_token(f"@ros2_lv/{self.domain}/{rest}")

    def _topic(
        self, topic: str, typename: str, qos: str, zid: str, entity: int, latched: bool = False
    ) -> _Topic:
        h = self.type_hash(typename)
        key = topic_key(self.domain, topic, typename, h)
        mangled = topic.replace("/", "%")
        self._tokens.append(
            self._token(
                f"{zid}/0/{entity}/MP/%/%/{NODE_NAME}/{mangled}/{dds_type_name(typename)}/{h}/{qos}"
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
        payload = bytes(self.store.serialize_cdr(msg, topic.typename))
        topic.seq += 1
        topic.publisher.put(
            payload,
            encoding=zenoh.Encoding.APPLICATION_CDR,
            attachment=attachment(self.distro, topic.seq, stamp_ns, topic.gid),
        )

    def _header(self, stamp_ns: int):
        T = self.store.types
        stamp = T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=self.frame_id), stamp

    def publish_map(
        self,
        values: np.ndarray,
        i0: int,
        j0: int,
        resolution_m: float,
        time_s: float,
        whole: bool = False,
    ) -> None:
        """The merged map (int8 OccupancyGrid values, row 0 at the lowest y; cell (0, 0) is
        lattice (i0, j0)): a whole OccupancyGrid on /map when its window changed and every
        FULL_MAP_EVERY calls, else an OccupancyGridUpdate on /map_updates of the box that
        changed; whole: a whole one in any case (the run's last map, which stays latched)."""
        h, w = values.shape
        stamp_ns = round(time_s * 1e9)
        window = (i0, j0, w, h)
        whole = whole or window != self._window or self._published % FULL_MAP_EVERY == 0
        self._published += 1
        if whole or self._last is None:
            self._put(self.map, self._grid(values, i0, j0, resolution_m, stamp_ns), stamp_ns)
        else:
            changed = np.argwhere(values != self._last)
            if changed.size:
                (r0, c0), (r1, c1) = changed.min(axis=0), changed.max(axis=0) + 1
                header, _ = self._header(stamp_ns)
                update = self.store.types[UPDATE_TYPE](
                    header=header,
                    x=int(c0),
                    y=int(r0),
                    width=int(c1 - c0),
                    height=int(r1 - r0),
                    data=np.ascontiguousarray(values[r0:r1, c0:c1]).ravel(),
                )
                self._put(self.updates, update, stamp_ns)
        self._window, self._last = window, values

    def _grid(self, values: np.ndarray, i0: int, j0: int, res: float, stamp_ns: int):
        T = self.store.types
        header, stamp = self._header(stamp_ns)
        h, w = values.shape
        origin = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=i0 * res, y=j0 * res, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        info = T["nav_msgs/msg/MapMetaData"](
            map_load_time=stamp, resolution=res, width=w, height=h, origin=origin
        )
        return T[MAP_TYPE](header=header, info=info, data=values.ravel())

    def publish_pose(self, robot: str, pose_m_rad: tuple[float, float, float], time_s: float):
        """A robot's pose (x [m], y [m], yaw [rad]) in the map's frame on /<robot>/pose."""
        T = self.store.types
        stamp_ns = round(time_s * 1e9)
        header, _ = self._header(stamp_ns)
        x, y, yaw = pose_m_rad
        msg = T[POSE_TYPE](
            header=header,
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
                ),
            ),
        )
        self._put(self.poses[robot], msg, stamp_ns)

    def close(self) -> None:
        for t in (self.map, self.updates, *self.poses.values()):
            t.publisher.undeclare()
        for token in self._tokens:
            token.undeclare()
        self.session.close()
