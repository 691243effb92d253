"""The merged map and the robots' poses as ROS 2 topics over Zenoh, as rmw_zenoh carries them
(transport.ros2): a plain Zenoh router stands for rmw_zenohd, and a plain Zenoh subscriber
with rosbags decodes what a `ros2 topic echo /map` would get."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zenoh
import zenoh.ext

from fleetmap.experiments.api import run
from fleetmap.gridmap.cells import FREE, OCCUPIED, classify
from fleetmap.gridmap.mapio import load_npz, read_ros_map
from fleetmap.transport.bus import free_tcp_port

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.sim]

rosbags = pytest.importorskip(
    "rosbags", reason="the ROS 2 topics need rosbags: pip install '.[ros2]'"
)
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from fleetmap.transport.ros2_messages import UPDATE_MSG, UPDATE_TYPE  # noqa: E402

# rmw_zenoh's documented key parts (docs/ros2.md): type names and REP-2016 hashes.
MAP_KEY_JAZZY = (
    "0/map/nav_msgs::msg::dds_::OccupancyGrid_/"
    "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
)
UPDATE_HASH = "RIHS01_c4095b0be2e4363f8978a1570e0293ee093436f1e1c61d99b48502ac317025e8"


class RosSide:
    """A Zenoh router (rmw_zenohd's stand-in) and a client subscribed to every key, keeping
    each sample's key, payload and attachment."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.router = zenoh.open(conf)
        client = zenoh.Config()
        client.insert_json5("mode", '"client"')
        client.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        client.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(client)
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.tokens: set[str] = set()
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("**", self._keep)
        self._tokens = self.session.liveliness().declare_subscriber("@ros2_lv/**", self._token)

    def _keep(self, s: zenoh.Sample) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        with self._lock:
            self.samples.append((str(s.key_expr), s.payload.to_bytes(), att))

    def _token(self, s: zenoh.Sample) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            self.tokens.add(str(s.key_expr))

    def on(self, key: str) -> list[tuple[bytes, bytes | None]]:
        with self._lock:
            return [(p, a) for k, p, a in self.samples if k == key]

    def close(self) -> None:
        self._sub.undeclare()
        self._tokens.undeclare()
        self.session.close()
        self.router.close()


@pytest.fixture
def ros_side():
    side = RosSide()
    yield side
    side.close()


def _run(tmp_path, ros_side, distro: str):
    return run(
        None,
        run={
            "robots": ["r0", "r1"],
            "seed": 1,
            "out_dir": str(tmp_path / distro),
            "ros2_router": ros_side.endpoint,
            "ros2_distro": distro,
        },
        sim={"world_size_m": [14.0, 10.0], "max_sim_time_s": 25.0},
    )


def _typestore(store):
    ts = get_typestore(store)
    ts.register(get_types_from_msg(UPDATE_MSG, UPDATE_TYPE))
    return ts


def test_the_merged_map_is_an_occupancy_grid_on_the_rmw_zenoh_map_topic(tmp_path, ros_side):
    result = _run(tmp_path, ros_side, "jazzy")
    ts = _typestore(Stores.ROS2_JAZZY)
    assert ts.hash_rihs01("nav_msgs/msg/OccupancyGrid") in MAP_KEY_JAZZY
    assert ts.hash_rihs01(UPDATE_TYPE) == UPDATE_HASH
    maps = ros_side.on(MAP_KEY_JAZZY)
    assert len(maps) >= 2
    # CDR with its encapsulation header, and the 33-byte attachment: seq, stamp, gid.
    seqs = []
    for payload, att in maps:
        assert payload[:4] == b"\x00\x01\x00\x00"
        assert att is not None and len(att) == 33
        seq, stamp_ns, gid = _jazzy_attachment(att)
        seqs.append(seq)
        assert len(gid) == 16
    assert seqs == list(range(1, len(seqs) + 1))
    grid = ts.deserialize_cdr(maps[-1][0], "nav_msgs/msg/OccupancyGrid")
    # The last /map is the run's final merged map, cell for cell (100 / 0 / -1).
    m = load_npz(result.out_dir / "map.npz")
    classes = classify(m["logodds"], m["known"])
    h, w = classes.shape
    res = float(m["resolution_m"])
    assert (grid.info.width, grid.info.height) == (w, h)
    assert grid.info.resolution == pytest.approx(res)
    assert grid.header.frame_id == "map"
    data = np.asarray(grid.data, np.int8).reshape(h, w)
    expected = np.full((h, w), -1, np.int8)
    expected[classes == FREE], expected[classes == OCCUPIED] = 0, 100
    assert np.array_equal(data, expected)
    # Row 0 at the bottom, origin at the lower-left cell's corner: occupied cells land on
    # the walls of the (asymmetric) truth in the world frame.
    ox, oy = grid.info.origin.position.x, grid.info.origin.position.y
    assert (ox, oy) == pytest.approx((int(m["i0"]) * res, int(m["j0"]) * res))
    truth = read_ros_map(result.out_dir / "truth.yaml")
    rows, cols = np.nonzero(data == 100)
    x, y = ox + (cols + 0.5) * res, oy + (rows + 0.5) * res
    ti = np.floor((x - truth.origin[0]) / truth.resolution_m).astype(int)
    tj = np.floor((y - truth.origin[1]) / truth.resolution_m).astype(int)
    inside = (
        (ti >= 1)
        & (tj >= 1)
        & (ti < truth.classes.shape[1] - 1)
        & (tj < truth.classes.shape[0] - 1)
    )
    near = np.zeros(inside.sum(), bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            near |= truth.classes[tj[inside] + dj, ti[inside] + di] == OCCUPIED
    assert near.mean() > 0.9
    flipped = truth.classes[::-1]
    assert (flipped[tj[inside], ti[inside]] == OCCUPIED).mean() < 0.5 * near.mean()
    # Updates between whole maps, and each robot's pose, with their graph tokens.
    update_key = f"0/map_updates/map_msgs::msg::dds_::OccupancyGridUpdate_/{UPDATE_HASH}"
    assert ros_side.on(update_key)
    pose_hash = ts.hash_rihs01("geometry_msgs/msg/PoseStamped")
    poses = ros_side.on(f"0/r0/pose/geometry_msgs::msg::dds_::PoseStamped_/{pose_hash}")
    assert len(poses) >= 10
    last = ts.deserialize_cdr(poses[-1][0], "geometry_msgs/msg/PoseStamped")
    assert last.header.frame_id == "map"
    tokens = " ".join(ros_side.tokens)
    assert "/NN/%/%/fleetmap_merger" in tokens
    assert "/MP/%/%/fleetmap_merger/%map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d34" in tokens
    assert ":1:,1:,:,:,," in tokens  # latched: reliable, transient local, depth 1
    _check_robot_topics(ros_side, ts, result.out_dir, len(poses))


def _check_robot_topics(ros_side, ts, out_dir, n_poses: int) -> None:
    """Each robot's own map, path and frames, the frontiers and the goals."""

    def messages(topic: str, typename: str) -> list:
        pkg, kind, name = typename.split("/")
        key = f"0/{topic}/{pkg}::{kind}::dds_::{name}_/{ts.hash_rihs01(typename)}"
        return [ts.deserialize_cdr(p, typename) for p, _ in ros_side.on(key)]

    # r0's own map, in its own frame: its last one is the merger's layer of it, cell for cell.
    own = messages("r0/map", "nav_msgs/msg/OccupancyGrid")
    assert own and own[-1].header.frame_id == "r0/map"
    with np.load(out_dir / "nodes" / "layers.npz") as z:
        classes = classify(z["r0/value"], z["r0/known"])
        i0, j0 = (int(v) for v in z["r0/origin"])
    res = own[-1].info.resolution
    assert (own[-1].info.height, own[-1].info.width) == classes.shape
    assert (own[-1].info.origin.position.x, own[-1].info.origin.position.y) == pytest.approx(
        (i0 * res, j0 * res)
    )
    data = np.asarray(own[-1].data, np.int8).reshape(classes.shape)
    assert np.array_equal(data == 100, classes == OCCUPIED)
    assert np.array_equal(data == 0, classes == FREE)
    # The path holds every pose published, in order.
    paths = messages("r0/path", "nav_msgs/msg/Path")
    assert len(paths) == n_poses and len(paths[-1].poses) == n_poses
    stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in paths[-1].poses]
    assert stamps == sorted(stamps) and stamps[-1] > stamps[0]
    # TF: map -> r1/map is r1's merge, as map.npz holds it at the end.
    links = {
        (t.header.frame_id, t.child_frame_id): t.transform
        for msg in messages("tf", "tf2_msgs/msg/TFMessage")
        for t in msg.transforms
    }
    assert ("r0/map", "r0/base_link") in links
    merge = links[("map", "r1/map")]
    x, y, _ = load_npz(out_dir / "map.npz")["alignments"]["r1"]
    assert (merge.translation.x, merge.translation.y) == pytest.approx((x, y), abs=1e-6)
    # Frontier cells while exploring, and arrows from robots to their goals.
    fronts = messages("frontiers", "visualization_msgs/msg/MarkerArray")
    assert max(len(m.markers[0].points) for m in fronts) >= 5
    goals = messages("goals", "visualization_msgs/msg/MarkerArray")
    arrows = [mk for m in goals for mk in m.markers if mk.type == 0 and mk.action == 0]
    assert arrows and all(len(mk.points) == 2 for mk in arrows)


def _jazzy_attachment(att: bytes) -> tuple[int, int, bytes]:
    """int64 seq, int64 stamp (little endian), 0x10 (a 16-byte sequence), 16 bytes of gid."""
    assert att[16] == 16
    return (
        int.from_bytes(att[:8], "little", signed=True),
        int.from_bytes(att[8:16], "little", signed=True),
        att[17:],
    )


def test_humble_has_no_type_hashes_and_label_value_attachments(tmp_path, ros_side):
    _run(tmp_path, ros_side, "humble")
    key = "0/map/nav_msgs::msg::dds_::OccupancyGrid_/TypeHashNotSupported"
    maps = ros_side.on(key)
    assert maps
    for _, att in maps:
        assert att is not None and b"sequence_number" in att and b"source_gid" in att
    grid = _typestore(Stores.ROS2_HUMBLE).deserialize_cdr(maps[-1][0], "nav_msgs/msg/OccupancyGrid")
    assert grid.info.width > 0
