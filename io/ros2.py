"""Optional ROS 2 interop: the map as ``sensor_msgs/PointCloud2``, the pose as ``geometry_msgs/PoseStamped``.

Messages are serialized to CDR with the pure-Python ``rosbags`` package (no ROS install; imported
only when this module is used: ``pip install event3r-stream[ros]``) and put on zenoh under one of
the two key layouts ROS 2 uses on zenoh:

- ``rmw_zenoh``: ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>`` with the 33-byte
  attachment rmw_zenoh requires (int64 sequence number, int64 source time in ns, a length byte
  16 and the 16-byte publisher GID, all little-endian);
- ``bridge`` (zenoh-bridge-ros2dds): the topic name without its leading ``/`` as key, raw CDR.

Topics are ``/event3r/<run>/cloud`` and ``/event3r/<run>/camera_pose`` (``<run>`` with every
character that ROS names do not allow replaced by ``_``), in frame ``map`` by default. No
liveliness (graph) tokens are declared, so ROS tools need the type spelled out, e.g.
``ros2 topic echo /event3r/default/camera_pose geometry_msgs/msg/PoseStamped``.
"""

from __future__ import annotations

import functools
import re
import secrets
import struct
import time
from typing import Any, Callable

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from ..errors import InputError

STYLES = ("rmw_zenoh", "bridge")
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
CLOUD_FIELDS = ("x", "y", "z", "confidence")
_ATTACHMENT = struct.Struct("<qqB16s")


@functools.cache
def typestore() -> Any:
    """The ROS 2 Jazzy message definitions of ``rosbags``."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("--ros2", "ROS 2 interop needs the rosbags package (pip install 'event3r-stream[ros]')") from None
    return get_typestore(Stores.ROS2_JAZZY)


def _header(stamp_s: float, frame_id: str) -> Any:
    types = typestore().types
    sec = int(np.floor(stamp_s))
    nanosec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def pointcloud2_cdr(points: np.ndarray, conf: np.ndarray, stamp_s: float, frame_id: str = "map") -> bytes:
    """CDR of an unorganized PointCloud2 with float32 fields ``x y z confidence`` (16-byte points)."""
    types = typestore().types
    field_type = types["sensor_msgs/msg/PointField"]
    cloud = np.empty((len(points), 4), "<f4")
    cloud[:, :3] = np.asarray(points, np.float32).reshape(-1, 3)
    cloud[:, 3] = np.asarray(conf, np.float32).reshape(-1)
    msg = types[POINTCLOUD2](
        header=_header(stamp_s, frame_id),
        height=1,
        width=len(cloud),
        fields=[field_type(name=n, offset=4 * i, datatype=field_type.FLOAT32, count=1) for i, n in enumerate(CLOUD_FIELDS)],
        is_bigendian=False,
        point_step=16,
        row_step=16 * len(cloud),
        data=cloud.view(np.uint8).reshape(-1),
        is_dense=True,
    )
    return bytes(typestore().serialize_cdr(msg, POINTCLOUD2))


def pose_stamped_cdr(t_s: float, T_wc: np.ndarray, frame_id: str = "map") -> bytes:
    """CDR of a PoseStamped: the camera-to-world pose (rotation of a Sim(3) without its scale)."""
    types = typestore().types
    T = np.asarray(T_wc, np.float64).reshape(4, 4)
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    x, y, z = T[:3, 3]
    msg = types[POSE_STAMPED](
        header=_header(t_s, frame_id),
        pose=types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return bytes(typestore().serialize_cdr(msg, POSE_STAMPED))


def ros_name(run: str) -> str:
    """``run`` as a valid ROS name token."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", run)
    return name if name[:1].isalpha() else f"run_{name}"


def data_key(topic: str, msg_type: str, style: str = "rmw_zenoh", domain_id: int = 0) -> str:
    """The zenoh key of a ROS 2 topic in ``style``'s layout."""
    bare = topic.strip("/")
    if style == "bridge":
        return bare
    if style != "rmw_zenoh":
        raise InputError("--ros2", f"unknown ROS 2 key layout {style!r} (known: {', '.join(STYLES)})")
    pkg, _, name = msg_type.split("/")
    return f"{domain_id}/{bare}/{pkg}::msg::dds_::{name}_/{typestore().hash_rihs01(msg_type)}"


def rmw_attachment(seq: int, time_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of an rmw_zenoh sample."""
    return _ATTACHMENT.pack(seq, time_ns, 16, gid)


class _Topic:
    def __init__(self, session: zenoh.Session, topic: str, msg_type: str, style: str, domain_id: int):
        self.topic = topic
        self.key = data_key(topic, msg_type, style, domain_id)
        self.gid = secrets.token_bytes(16) if style == "rmw_zenoh" else None
        self.seq = 0
        self.pub = session.declare_publisher(
            self.key, encoding=zenoh.Encoding.APPLICATION_CDR, congestion_control=zenoh.CongestionControl.DROP
        )

    def put(self, payload: bytes) -> None:
        self.seq += 1
        if self.gid is None:
            self.pub.put(payload)
        else:
            self.pub.put(payload, attachment=rmw_attachment(self.seq, time.time_ns(), self.gid))


class Ros2Publisher:
    """Publishes a run's pose and map as ROS 2 messages; used by :class:`~.transport.RunPublisher`.

    Its methods do the encoding and the put, so the run publisher calls them from its sender
    thread. The map is sent at most every ``map_period_s`` seconds (a whole PointCloud2 each time).
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str = "default",
        *,
        style: str = "rmw_zenoh",
        domain_id: int = 0,
        frame_id: str = "map",
        map_period_s: float = 1.0,
    ):
        prefix = f"/event3r/{ros_name(run)}"
        self.frame_id = frame_id
        self.map_period_s = map_period_s
        self._last_map = -np.inf
        self.pose_topic = _Topic(session, f"{prefix}/camera_pose", POSE_STAMPED, style, domain_id)
        self.cloud_topic = _Topic(session, f"{prefix}/cloud", POINTCLOUD2, style, domain_id)

    def pose(self, t_s: float, T_wc: np.ndarray) -> None:
        self.pose_topic.put(pose_stamped_cdr(t_s, T_wc, self.frame_id))

    def map(self, points: np.ndarray, conf: np.ndarray, stamp_s: float | None = None) -> None:
        self.cloud_topic.put(pointcloud2_cdr(points, conf, time.time() if stamp_s is None else stamp_s, self.frame_id))
        self._last_map = time.monotonic()

    def maybe_map(self, provider: Callable[[], tuple[int, np.ndarray, np.ndarray, np.ndarray]]) -> bool:
        """Send the provider's whole map if the last one is older than ``map_period_s``."""
        if time.monotonic() - self._last_map < self.map_period_s:
            return False
        _, _, points, conf = provider()
        self.map(points, conf)
        return True

    def close(self) -> None:
        self.pose_topic.pub.undeclare()
        self.cloud_topic.pub.undeclare()
