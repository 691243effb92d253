"""fleetmap's maps, poses, scans and markers as ROS 2 messages, built and serialised (CDR) by
rosbags' typestore: one place for the live topics (transport.ros2) and the bags
(experiments.bag), so both carry the same messages.

Frames: `map` is the merged map's frame and `world` the simulated world's (a sim's ground
truth; `map` is `world` itself with known starts, else the first robot's start). Each robot
has `<robot>/map`, its own map's frame (its start), placed in `map` by its merge;
`<robot>/base_link`, its body, placed in `<robot>/map` by its pose estimate, with the lidar at
its centre facing +x; and `<robot>/odom`, the frame of its raw odometry (on its odometry
topic, not in the TF tree: the estimate is). Stamps are sim time.

A ROS 2 OccupancyGrid has row 0 at the lowest y and `info.origin` at the lower-left corner of
its cell (0, 0), the layout of fleetmap's grids, so values go over unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from fleetmap.transport.settings import ROS2_DISTROS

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
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"

MAP_FRAME = "map"
WORLD_FRAME = "world"
FRONTIER_RGBA = (0.1, 0.6, 1.0, 1.0)
GOAL_RGBA = (1.0, 0.4, 0.0, 1.0)


def robot_map_frame(robot: str) -> str:
    """The frame of a robot's own map (its start): map -> <robot>/map is its merge."""
    return f"{robot}/map"


def odom_frame(robot: str) -> str:
    return f"{robot}/odom"


def base_frame(robot: str) -> str:
    return f"{robot}/base_link"


def typestore(distro: str):
    """rosbags' typestore of a distribution, with map_msgs' OccupancyGridUpdate added."""
    if distro not in ROS2_DISTROS:
        raise ValueError(f"ROS 2 distribution must be one of {', '.join(ROS2_DISTROS)}: {distro!r}")
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as e:
        raise ValueError("ROS 2 messages need rosbags: pip install 'fleetmap[ros2]'") from e
    store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(UPDATE_MSG, UPDATE_TYPE))
    return store


class Ros2Messages:
    """Builds ROS 2 messages of one distribution (a rosbags typestore's)."""

    def __init__(self, distro: str):
        self.distro = distro
        self.store = typestore(distro)
        self.T = self.store.types

    def serialize(self, msg) -> bytes:
        """CDR bytes with the encapsulation header, as rmw_zenoh and rosbag2 carry them."""
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    def type_hash(self, typename: str) -> str:
        """REP-2016's RIHS01 hash (Humble has none: rmw_zenoh's TypeHashNotSupported)."""
        if self.distro == "jazzy":
            return self.store.hash_rihs01(typename)
        return "TypeHashNotSupported"

    # Building blocks.

    def time(self, stamp_ns: int):
        return self.T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )

    def header(self, stamp_ns: int, frame_id: str = MAP_FRAME):
        return self.T["std_msgs/msg/Header"](stamp=self.time(stamp_ns), frame_id=frame_id)

    def pose(self, x_m: float, y_m: float, yaw_rad: float):
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x_m), y=float(y_m), z=0.0),
            orientation=self.quaternion(yaw_rad),
        )

    def quaternion(self, yaw_rad: float):
        return self.T["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw_rad / 2), w=math.cos(yaw_rad / 2)
        )

    # Maps.

    def occupancy_grid(
        self,
        values: np.ndarray,
        i0: int,
        j0: int,
        resolution_m: float,
        stamp_ns: int,
        frame_id: str = MAP_FRAME,
    ):
        """int8 values (100 / 0 / -1, row 0 at the lowest y) whose cell (0, 0) is lattice cell
        (i0, j0) of resolution_m."""
        T = self.T
        h, w = values.shape
        info = T["nav_msgs/msg/MapMetaData"](
            map_load_time=self.time(stamp_ns),
            resolution=float(resolution_m),
            width=w,
            height=h,
            origin=self.pose(i0 * resolution_m, j0 * resolution_m, 0.0),
        )
        data = np.ascontiguousarray(values, dtype=np.int8).ravel()
        return T[MAP_TYPE](header=self.header(stamp_ns, frame_id), info=info, data=data)

    def grid_update(self, box: np.ndarray, x: int, y: int, stamp_ns: int):
        """The values of the box of a grid whose lowest cell is column x, row y."""
        h, w = box.shape
        return self.T[UPDATE_TYPE](
            header=self.header(stamp_ns),
            x=int(x),
            y=int(y),
            width=w,
            height=h,
            data=np.ascontiguousarray(box, dtype=np.int8).ravel(),
        )

    # Poses and frames.

    def pose_stamped(self, pose_m_rad, stamp_ns: int, frame_id: str = MAP_FRAME):
        return self.T[POSE_TYPE](
            header=self.header(stamp_ns, frame_id), pose=self.pose(*pose_m_rad)
        )

    def path(self, poses: np.ndarray, stamps_ns: np.ndarray, stamp_ns: int):
        """A path of (N, 3) poses (x [m], y [m], yaw [rad]) in the map frame."""
        items = [self.pose_stamped(p, int(s)) for p, s in zip(poses, stamps_ns, strict=True)]
        return self.T[PATH_TYPE](header=self.header(stamp_ns), poses=items)

    def transforms(self, links: list[tuple[str, str, tuple]], stamp_ns: int):
        """A TFMessage of (parent, child, pose of child in parent) links."""
        T = self.T
        items = []
        for parent, child, (x, y, yaw) in links:
            items.append(
                T["geometry_msgs/msg/TransformStamped"](
                    header=self.header(stamp_ns, parent),
                    child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
                        rotation=self.quaternion(yaw),
                    ),
                )
            )
        return T[TF_TYPE](transforms=items)

    # Sensors.

    def laser_scan(
        self,
        robot: str,
        ranges_m: np.ndarray,
        angle_min_rad: float,
        angle_increment_rad: float,
        max_range_m: float,
        stamp_ns: int,
        scan_time_s: float,
    ):
        """A scan in the robot's base_link; a beam without a return is +inf (REP-117)."""
        n = ranges_m.size
        return self.T[SCAN_TYPE](
            header=self.header(stamp_ns, base_frame(robot)),
            angle_min=float(angle_min_rad),
            angle_max=float(angle_min_rad + (n - 1) * angle_increment_rad),
            angle_increment=float(angle_increment_rad),
            time_increment=0.0,
            scan_time=float(scan_time_s),
            range_min=0.0,
            range_max=float(max_range_m),
            ranges=np.asarray(ranges_m, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )

    def odometry(self, pose_m_rad, stamp_ns: int, frame_id: str, child_frame_id: str):
        """A pose (no twist, no covariance) of child_frame_id in frame_id."""
        T = self.T
        return T[ODOMETRY_TYPE](
            header=self.header(stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.pose(*pose_m_rad), covariance=np.zeros(36)
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.zeros(36),
            ),
        )

    # Markers.

    def frontier_markers(self, xy_m: np.ndarray, resolution_m: float, stamp_ns: int):
        """The frontier cells' centres (N, 2) [m] in the map frame as one POINTS marker that
        replaces the last (a first DELETEALL clears it when there are none)."""
        M = self.T["visualization_msgs/msg/Marker"]
        points = [self._point(x, y) for x, y in xy_m]
        if not points:
            return self.T[MARKERS_TYPE](
                markers=[self._marker("frontiers", 0, M.DELETEALL, stamp_ns)]
            )
        marker = self._marker(
            "frontiers",
            0,
            M.ADD,
            stamp_ns,
            kind=M.POINTS,
            scale=(resolution_m, resolution_m, 0.0),
            rgba=FRONTIER_RGBA,
            points=points,
        )
        return self.T[MARKERS_TYPE](markers=[marker])

    def goal_markers(self, arrows: dict[str, tuple[tuple, tuple]], stamp_ns: int):
        """The assignment: an ARROW per robot from its pose to its goal ((x, y), (x, y)) [m],
        after a DELETEALL, so robots without a goal show none."""
        M = self.T["visualization_msgs/msg/Marker"]
        markers = [self._marker("goals", 0, M.DELETEALL, stamp_ns)]
        for k, (robot, (start, goal)) in enumerate(sorted(arrows.items())):
            markers.append(
                self._marker(
                    f"goals/{robot}",
                    k + 1,
                    M.ADD,
                    stamp_ns,
                    kind=M.ARROW,
                    scale=(0.08, 0.2, 0.3),  # shaft and head diameters, head length [m]
                    rgba=GOAL_RGBA,
                    points=[self._point(*start), self._point(*goal)],
                )
            )
        return self.T[MARKERS_TYPE](markers=markers)

    def _point(self, x: float, y: float):
        return self.T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)

    def _marker(
        self,
        ns: str,
        marker_id: int,
        action: int,
        stamp_ns: int,
        kind: int = 0,
        scale=(1.0, 1.0, 1.0),
        rgba=(1.0, 1.0, 1.0, 1.0),
        points=(),
    ):
        T = self.T
        return T["visualization_msgs/msg/Marker"](
            header=self.header(stamp_ns),
            ns=ns,
            id=marker_id,
            type=kind,
            action=action,
            pose=self.pose(0.0, 0.0, 0.0),
            scale=T["geometry_msgs/msg/Vector3"](x=scale[0], y=scale[1], z=scale[2]),
            color=T["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
            lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            frame_locked=False,
            points=list(points),
            colors=[],
            texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](
                header=self.header(stamp_ns), format="", data=np.zeros(0, np.uint8)
            ),
            uv_coordinates=[],
            text="",
            mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False,
        )
