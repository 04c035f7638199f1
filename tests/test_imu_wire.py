"""IMU on the wire: the IMU packet's layout and checks, publisher -> subscriber on loopback, publish-events."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from zenoh_loopback import client, endpoint, hub, wait_until  # noqa: F401

from event3r_stream import cli
from event3r_stream.camera import Camera
from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.imu import GRAVITY, ImuCalibration, ImuSamples
from event3r_stream.io import wire
from event3r_stream.io.imu_transport import ImuPublisher, ImuSubscriber
from event3r_stream.io.project_h5 import write_project_h5
from event3r_stream.io.transport import EventSubscriber


def _samples(n: int = 50, t0: int = 0, step: int = 1000) -> ImuSamples:
    k = np.arange(n)
    acc = np.stack([np.sin(k / 3), np.cos(k / 4), GRAVITY + 0.01 * k], axis=1)
    gyro = np.stack([0.1 * np.sin(k / 5), 0.02 * k, -0.3 + 0 * k], axis=1)
    return ImuSamples(t0 + step * k.astype(np.int64), acc, gyro)


def _T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.01, -0.02, 0.03]
    return T


def test_imu_packet_round_trip_and_documented_layout():
    s = _samples()
    data = wire.encode(wire.ImuPacket(7, s, _T()))
    magic, version, mtype, size, _ = struct.unpack_from("<4sHHII", data)
    assert (magic, version, mtype, size) == (b"E3RW", 1, 8, len(data) - 16)
    seq, n, _ = struct.unpack_from("<QII", data, 16)
    assert (seq, n) == (7, 50)
    np.testing.assert_array_equal(np.frombuffer(data, "<f8", 16, 32).reshape(4, 4), _T())
    np.testing.assert_array_equal(np.frombuffer(data, "<i8", n, 160), s.t)  # t at byte 160, then acc, gyro
    np.testing.assert_array_equal(np.frombuffer(data, "<f8", 3 * n, 160 + 8 * n).reshape(n, 3), s.acc)
    back = wire.decode(data, "k", wire.ImuPacket)
    assert back.seq == 7
    np.testing.assert_array_equal(back.T_cam_imu, _T())
    for f in ("t", "acc", "gyro"):
        np.testing.assert_array_equal(getattr(back.samples, f), getattr(s, f))


@pytest.mark.parametrize("damage, message", [
    ("nan", "not finite"), ("unsorted", "not increasing"), ("truncated", "truncated"), ("row", "last row"),
])
def test_bad_imu_packet_is_one_line_naming_the_place(damage, message):
    s, T = _samples(), _T()
    if damage == "nan":
        s.gyro[3, 0] = np.nan
    elif damage == "unsorted":
        s.t[10] = s.t[8]
    elif damage == "row":
        T[3, 0] = 1.0
    data = wire.encode(wire.ImuPacket(1, s, T))
    if damage == "truncated":
        data = data[:16] + data[16:-8]
        data = data[:8] + struct.pack("<I", len(data) - 16) + data[12:]
    with pytest.raises(InputError) as err:
        wire.decode(data, "event3r/x/imu")
    assert message in str(err.value) and "\n" not in str(err.value)
    assert str(err.value).startswith("event3r/x/imu")


def test_subscriber_hands_samples_out_in_time_order(hub, client):  # noqa: F811
    sub = ImuSubscriber(hub, "imu_run", offset_us=-5)
    pub = ImuPublisher(client, "imu_run", T_cam_imu=_T())
    s = _samples(300)
    assert wait_until(lambda: bool(pub._pub.matching_status.matching))
    for a in range(0, 300, 40):
        pub.publish(s[a:a + 40])
    assert wait_until(lambda: sub.stats()["samples"] == 300)
    first = sub.until(100_000)
    np.testing.assert_array_equal(first.t, s.t[:101] - 5)  # t - 5 < 100000
    again = sub.until(100_000)
    assert len(again) == 0
    rest = sub.until(10**9)
    np.testing.assert_array_equal(rest.t, s.t[101:] - 5)
    np.testing.assert_array_equal(sub.T_cam_imu, _T())
    pub.publish(_samples(5, t0=1000))  # older than what was handed out: too late
    assert wait_until(lambda: sub.stats()["late"] == 5)
    stats = sub.stats()
    assert stats["lost"] == 0 and stats["malformed"] == 0 and stats["queued"] == 0
    pub.close()
    sub.close()


def test_publish_events_sends_the_imu_before_each_event_packet(tmp_path, hub, endpoint, capsys):  # noqa: F811
    rng = np.random.default_rng(4)
    n = 3000
    t = np.sort(rng.integers(0, 200_000, n))
    events = Events.from_arrays(rng.integers(0, 64, n), rng.integers(0, 48, n), t, rng.choice([-1, 1], n), 64, 48)
    imu = _samples(250, t0=-20_000)  # from before the first event to after the last
    path = write_project_h5(tmp_path / "rec.h5", events, Camera.pinhole(50, 50, 32, 24, 64, 48), imu=imu,
                            imu_calibration=ImuCalibration(_T(), time_offset_us=300))
    order: list[tuple[str, int]] = []
    hub.declare_subscriber("event3r/imu_replay/**", lambda s: order.append((
        str(s.key_expr).rsplit("/", 1)[-1], len(s.payload.to_bytes()))))
    ev_sub = EventSubscriber(hub, "imu_replay", max_packets=10_000)
    imu_sub = ImuSubscriber(hub, "imu_replay")
    assert cli.main(["publish-events", str(path), "--run", "imu_replay", "--zenoh-connect", endpoint,
                     "--speed", "0", "--packet-ms", "20"]) == 0
    assert ev_sub.ended.wait(5) and wait_until(lambda: imu_sub.stats()["samples"] == 250)
    got = imu_sub.until(10**9)
    np.testing.assert_array_equal(got.t, imu.t + 300)  # in the events' time base
    np.testing.assert_allclose(got.acc, imu.acc, rtol=1e-6)
    np.testing.assert_array_equal(imu_sub.T_cam_imu, _T())
    assert wait_until(lambda: len(order) >= 22)  # this wildcard subscriber may hear the last ones later
    kinds = [k for k, _ in order]
    assert kinds == ["imu", "events"] * 11  # each 20 ms window's IMU just before its events; the rest before the end
    assert "published 250 IMU samples" in capsys.readouterr().out
    ev_sub.close()
    imu_sub.close()


def test_live_feeds_the_imu_packets_to_the_reconstruction(tmp_path, hub, client, monkeypatch):  # noqa: F811
    import argparse

    from event3r_stream.commands import live

    args = argparse.Namespace(run="imu_live", imu_key=None, imu_time_offset_us=0, imu_extrinsic=None)
    monkeypatch.setattr(live, "IMU_GRACE_S", 0.2)
    quiet = ImuSubscriber(hub, "imu_live")
    assert live._imu_input(quiet, args) is None  # no IMU packet: the run goes on without IMU
    sub = ImuSubscriber(hub, "imu_live")
    pub = ImuPublisher(client, "imu_live", T_cam_imu=_T())
    assert wait_until(lambda: bool(pub._pub.matching_status.matching))
    pub.publish(_samples(100))
    feed = live._imu_input(sub, args)
    np.testing.assert_array_equal(feed.calibration.T_cam_imu, _T())
    assert wait_until(lambda: sub.stats()["samples"] == 100)
    np.testing.assert_array_equal(feed.until(50_000).t, _samples(100).t[:50])
    (tmp_path / "T.txt").write_text(" ".join(map(str, np.eye(4).ravel())))
    args.imu_extrinsic = tmp_path / "T.txt"
    np.testing.assert_array_equal(live._imu_input(sub, args).calibration.T_cam_imu, np.eye(4))  # the flag wins
    pub.close()
    sub.close()
    quiet.close()
