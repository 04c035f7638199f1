"""ROS 2 interop: CDR payloads that rosbags reads back, rmw_zenoh / bridge keys, delivery over zenoh."""

import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from zenoh.ext import Int64, z_serialize

from event3r_stream.errors import InputError
from event3r_stream.io import ros2
from event3r_stream.io.transport import RunPublisher
from zenoh_loopback import MapStore, client, endpoint, hub, publish_changes, wait_until  # noqa: F401


def test_pointcloud2_reads_back_with_rosbags():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(7, 3)).astype(np.float32)
    conf = rng.uniform(1, 3, 7).astype(np.float32)
    data = ros2.pointcloud2_cdr(pts, conf, 1.5e9 + 0.25, "world")
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian header
    msg = ros2.typestore().deserialize_cdr(data, ros2.POINTCLOUD2)
    assert (msg.height, msg.width, msg.point_step, msg.row_step, msg.is_bigendian) == (1, 7, 16, 112, False)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        (n, 4 * i, 7, 1) for i, n in enumerate(ros2.CLOUD_FIELDS)  # 7 = PointField.FLOAT32
    ]
    cloud = np.frombuffer(msg.data.tobytes(), "<f4").reshape(7, 4)
    np.testing.assert_array_equal(cloud[:, :3], pts)
    np.testing.assert_array_equal(cloud[:, 3], conf)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_500_000_000, 250_000_000, "world")


def test_pose_stamped_reads_back_with_rosbags():
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    T = np.eye(4)
    T[:3, :3] = 2.5 * R.as_matrix()  # a Sim(3) pose: the message carries the rotation only
    T[:3, 3] = [1.0, -2.0, 0.5]
    msg = ros2.typestore().deserialize_cdr(ros2.pose_stamped_cdr(12.000001, T), ros2.POSE_STAMPED)
    p, q = msg.pose.position, msg.pose.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], T[:3, 3])
    q_expected = R.as_quat()
    assert abs(abs(np.dot([q.x, q.y, q.z, q.w], q_expected)) - 1) < 1e-12
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 1000, "map")


def test_keys_and_attachment_follow_rmw_zenoh_and_the_bridge():
    key = ros2.data_key("/event3r/default/cloud", ros2.POINTCLOUD2, "rmw_zenoh", domain_id=3)
    prefix = "3/event3r/default/cloud/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_"
    assert key.startswith(prefix) and len(key) == len(prefix) + 64
    assert ros2.data_key("/event3r/default/cloud", ros2.POINTCLOUD2, "bridge") == "event3r/default/cloud"
    with pytest.raises(InputError, match=r"unknown ROS 2 key layout 'dds'"):
        ros2.data_key("/a", ros2.POSE_STAMPED, "dds")
    assert ros2.ros_name("my-run.1") == "my_run_1" and ros2.ros_name("7") == "run_7"

    gid = bytes(range(16))
    att = ros2.rmw_attachment(5, 1_700_000_000_123_456_789, gid)
    assert len(att) == 33 and struct.unpack("<qqB16s", att) == (5, 1_700_000_000_123_456_789, 16, gid)
    # the zenoh serialization format that rmw_zenoh's serializer writes
    assert att == z_serialize((Int64(5), Int64(1_700_000_000_123_456_789), gid)).to_bytes()


def test_run_publisher_sends_ros_messages_over_zenoh(hub, client):
    got: dict[str, list] = {"pose": [], "cloud": []}
    subs = [
        client.declare_subscriber("0/event3r/rt/camera_pose/**", lambda s: got["pose"].append(
            (s.payload.to_bytes(), s.attachment.to_bytes()))),
        client.declare_subscriber("0/event3r/rt/cloud/**", lambda s: got["cloud"].append(s.payload.to_bytes())),
    ]
    store = MapStore()
    pub = RunPublisher(hub, "rt", ros2=ros2.Ros2Publisher(hub, "rt", map_period_s=0.0))
    pub.serve(map_provider=store.provider)
    # both topics see the subscribers before anything is sent (ROS 2 topics drop under congestion)
    assert wait_until(lambda: all(t.pub.matching_status.matching for t in (pub._ros2.pose_topic, pub._ros2.cloud_topic)))
    T = np.eye(4)
    T[:3, 3] = [4, 5, 6]
    pub.pose(3.5, T)
    publish_changes(pub, store, 2)
    assert wait_until(lambda: got["pose"] and len(got["cloud"]) == 2)
    payload, attachment = got["pose"][0]
    msg = ros2.typestore().deserialize_cdr(payload, ros2.POSE_STAMPED)
    assert (msg.pose.position.x, msg.pose.position.z, msg.header.stamp.sec) == (4, 6, 3)
    assert struct.unpack("<qqB16s", attachment)[0] == 1
    cloud = ros2.typestore().deserialize_cdr(got["cloud"][-1], ros2.POINTCLOUD2)
    assert cloud.width == len(store.points)
    pub.close()
    for s in subs:
        s.undeclare()
