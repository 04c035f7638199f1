"""The wire format: round trips of every message, the documented byte layout, clear errors."""

import struct

import numpy as np
import pytest

from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.io import wire


def _pose_matrix(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = 1.7 * q
    T[:3, 3] = rng.normal(size=3)
    return T


def _events(n: int = 50, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    return Events.from_arrays(
        rng.integers(0, 346, n), rng.integers(0, 260, n), np.sort(rng.integers(0, 10**12, n)),
        rng.choice([-1, 1], n), 346, 260,
    )


def _map_arrays(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    ids = np.unique(rng.integers(0, 2**64 - 1, 2 * n, dtype=np.uint64, endpoint=True))[:n]
    rng.shuffle(ids)
    return ids, rng.normal(size=(n, 3)).astype(np.float32), rng.uniform(1, 9, n).astype(np.float32)


def test_every_message_round_trips():
    rng = np.random.default_rng(3)
    e = _events()
    packet = wire.decode(wire.encode(wire.EventPacket(2**40, e, end_of_stream=True)))
    assert packet.seq == 2**40 and packet.end_of_stream
    for f in "xytp":
        np.testing.assert_array_equal(getattr(packet.events, f), getattr(e, f))
    assert packet.events.sensor_size == (346, 260)

    T = _pose_matrix(rng)
    pose = wire.decode(wire.encode(wire.Pose(7, 1.5e9 + 0.025, T, 3, 0.25)))
    assert (pose.seq, pose.t_s, pose.keyframe_id, pose.quality) == (7, 1.5e9 + 0.025, 3, 0.25)
    np.testing.assert_array_equal(pose.T_wc, T)

    depth = rng.uniform(0.5, 5, (6, 8)).astype(np.float32)
    depth[0, 0] = np.nan  # unknown depth is allowed
    K = np.array([[200.0, 0, 4], [0, 200, 3], [0, 0, 1]])
    kf = wire.decode(wire.encode(wire.Keyframe(11, 0.5, T, K, depth, depth + 1)))
    assert (kf.id, kf.t_s) == (11, 0.5)
    np.testing.assert_array_equal(kf.K, K)
    np.testing.assert_array_equal(kf.depth, depth)
    np.testing.assert_array_equal(kf.conf, depth + 1)

    ids, pts, conf = _map_arrays(40)
    removed = np.array([5, 2**64 - 1], np.uint64)
    delta = wire.decode(wire.encode(wire.MapDelta(99, 12, 11, ids, pts, conf, removed)))
    assert (delta.epoch, delta.version, delta.base_version) == (99, 12, 11)
    for a, b in ((delta.ids, ids), (delta.points, pts), (delta.conf, conf), (delta.removed, removed)):
        np.testing.assert_array_equal(a, b)

    snap = wire.decode(wire.encode(wire.MapSnapshot(99, 12, ids, pts, conf)))
    assert (snap.epoch, snap.version, len(snap)) == (99, 12, 40)
    np.testing.assert_array_equal(snap.points, pts)
    assert len(wire.decode(wire.encode(wire.MapSnapshot.empty()))) == 0

    rows = rng.normal(size=(9, 8))
    np.testing.assert_array_equal(wire.decode(wire.encode(wire.Trajectory(rows))).rows, rows)

    status = wire.Status.from_dict(
        {"events": 10**10, "windows": 4, "realtime_factor": 1.25, "state": "finished", "device": "cpu", "lag": None,
         "latency_ms_p50": 20.0, "latency_ms_p95": 31.5}
    )
    back = wire.decode(wire.encode(status))
    assert back == status and back.extra == {"device": "cpu", "lag": None}
    assert back.to_dict()["events"] == 10**10
    assert np.isnan(wire.decode(wire.encode(wire.Status())).latency_ms_p50)  # unknown stays NaN


def test_layout_is_the_documented_one():
    """Offsets as docs/wire.md gives them, read with struct alone (what a C client does)."""
    T = np.arange(16, dtype=np.float64).reshape(4, 4)
    T[3] = [0, 0, 0, 1]
    data = wire.encode(wire.Pose(5, 2.5, T, -1, 0.5))
    assert struct.unpack_from("<4sHHII", data) == (b"E3RW", 1, 2, len(data) - 16, 0)
    assert struct.unpack_from("<Qdqd", data, 16) == (5, 2.5, -1, 0.5)
    assert struct.unpack_from("<16d", data, 48) == tuple(T.reshape(-1))

    e = _events(3)
    data = wire.encode(wire.EventPacket(1, e))
    assert struct.unpack_from("<QIHHII", data, 16) == (1, 3, 346, 260, 0, 0)
    assert struct.unpack_from("<3q", data, 40) == tuple(e.t)
    assert struct.unpack_from("<3H3H3b", data, 40 + 24) == (*e.x, *e.y, *e.p)

    ids, pts, conf = _map_arrays(2)
    data = wire.encode(wire.MapDelta(1, 3, 2, ids, pts, conf, np.array([9], np.uint64)))
    n = 2
    assert struct.unpack_from("<QQQII", data, 16) == (1, 3, 2, 2, 1)
    assert struct.unpack_from("<2Q", data, 48) == tuple(ids)
    assert struct.unpack_from("<6f", data, 48 + 8 * n) == tuple(pts.reshape(-1))
    assert struct.unpack_from("<Q", data, 48 + 24 * n) == (9,)

    data = wire.encode(wire.MapSnapshot(1, 3, ids, pts, conf))
    assert struct.unpack_from("<QQII2Q", data, 16) == (1, 3, 2, 0, *ids)
    assert struct.unpack_from("<2f", data, 40 + 20 * n) == tuple(conf)

    K = np.arange(9.0).reshape(3, 3)
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    data = wire.encode(wire.Keyframe(8, 1.0, T, K, depth, depth + 10))
    assert struct.unpack_from("<QdII", data, 16) == (8, 1.0, 2, 3)
    assert struct.unpack_from("<9d", data, 168) == tuple(K.reshape(-1))
    assert struct.unpack_from("<12f", data, 240) == (*depth.reshape(-1), *(depth + 10).reshape(-1))

    rows = np.arange(16.0).reshape(2, 8)
    assert struct.unpack_from("<II16d", wire.encode(wire.Trajectory(rows)), 16) == (2, 0, *rows.reshape(-1))

    data = wire.encode(wire.Status(seq=4, state="failed", events=8, stream_s=2.0, extra={"a": 1}))
    assert struct.unpack_from("<QII6Q5d", data, 16)[:4] == (4, 2, 8, 8)
    assert struct.unpack_from("<d", data, 80) == (2.0,) and data[120:] == b'{"a": 1}'
    data = wire.encode(wire.Status(seq=5, state="interrupted", windows=3))
    assert struct.unpack_from("<QII6Q", data, 16)[:5] == (5, 3, 0, 0, 3)


def test_interrupted_state_round_trips_and_an_unknown_state_is_rejected():
    status = wire.decode(wire.encode(wire.Status(seq=2, state="interrupted", windows=7)))
    assert status.state == "interrupted" and status.windows == 7
    data = bytearray(wire.encode(status))
    struct.pack_into("<I", data, 24, 4)
    with pytest.raises(InputError, match=r"byte 24: STATUS: unknown run state 4"):
        wire.decode(bytes(data), source="event3r/x/status")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b"XXXX" + b[4:], r"bad magic b'XXXX'.*not an event3r-stream payload"),
        (lambda b: b[:4] + struct.pack("<H", 2) + b[6:], r"byte 4: wire version 2 is not supported \(this build reads version 1\)"),
        (lambda b: b[:6] + struct.pack("<H", 77) + b[8:], r"byte 6: unknown message type 77"),
        (lambda b: b[:-3], r"byte 8: header says a \d+-byte body, the payload has \d+"),
        (lambda b: b[:10], r"shorter than the 16-byte header"),
        (lambda b: b + b"\0", r"header says"),
    ],
)
def test_damaged_header_is_a_clear_error(mutate, message):
    data = wire.encode(wire.Pose(1, 0.0, np.eye(4)))
    with pytest.raises(InputError, match=message):
        wire.decode(mutate(data), source="event3r/x/pose")


def test_truncated_body_with_consistent_header_names_the_array():
    data = bytearray(wire.encode(wire.EventPacket(1, _events(10))))
    struct.pack_into("<I", data, 16 + 8, 11)  # claims 11 events
    with pytest.raises(InputError, match=r"EVENTS: truncated: .* needs \d+ bytes"):
        wire.decode(bytes(data), source="k")
    data = bytearray(wire.encode(wire.EventPacket(1, _events(10))))
    struct.pack_into("<I", data, 16 + 8, 9)  # claims 9: bytes left over
    with pytest.raises(InputError, match=r"unexpected bytes after the message"):
        wire.decode(bytes(data), source="k")


def _events_payload(x, y, t, p, width=10, height=10) -> bytes:
    n = len(t)
    body = struct.pack("<QIHHII", 1, n, width, height, 0, 0)
    body += np.array(t, "<i8").tobytes() + np.array(x, "<u2").tobytes()
    body += np.array(y, "<u2").tobytes() + np.array(p, "<i1").tobytes()
    return struct.pack("<4sHHII", b"E3RW", 1, 1, len(body), 0) + body


@pytest.mark.parametrize(
    "fields, message",
    [
        (([1, 10], [0, 0], [1, 2], [1, 1]), r"x=10 outside the 10x10 sensor.*|event 1"),
        (([1, 1], [0, 0], [5, 2], [1, 1]), r"event 1: timestamps are not sorted"),
        (([1, 1], [0, 0], [1, 2], [1, 0]), r"polarity 0 is not -1/\+1 at event 1"),
    ],
)
def test_bad_events_are_rejected_with_the_event_index(fields, message):
    with pytest.raises(InputError, match=message):
        wire.decode(_events_payload(*fields), source="event3r/x/events")


def test_bad_values_are_rejected():
    ids, pts, conf = _map_arrays(3)
    bad = pts.copy()
    bad[1, 2] = np.nan
    with pytest.raises(InputError, match=r"points is not finite at index 5"):
        wire.decode(wire.encode(wire.MapSnapshot(1, 1, ids, bad, conf)))
    with pytest.raises(InputError, match=r"point ids are not unique"):
        wire.decode(wire.encode(wire.MapSnapshot(1, 1, np.array([4, 5, 4], np.uint64), pts, conf)))
    with pytest.raises(InputError, match=r"version 3 is not after base version 3"):
        wire.decode(wire.encode(wire.MapDelta(1, 3, 3, ids, pts, conf, np.zeros(0, np.uint64))))
    T = np.eye(4)
    T[3, 0] = 1.0
    with pytest.raises(InputError, match=r"T_wc last row is \[1.0, 0.0, 0.0, 1.0\]"):
        wire.decode(wire.encode(wire.Pose(1, 0.0, T)))
    with pytest.raises(InputError, match=r"got a POSE message, expected MAP"):
        wire.decode(wire.encode(wire.Pose(1, 0.0, np.eye(4))), expect=wire.MapSnapshot)
    data = bytearray(wire.encode(wire.Status(extra={"a": 1})))
    data[-2:] = b"!!"
    with pytest.raises(InputError, match=r"extra is not valid JSON"):
        wire.decode(bytes(data))


def test_encoder_rejects_wrong_values():
    with pytest.raises(ValueError, match=r"status state 'paused' is not one of running, finished, failed, interrupted"):
        wire.Status.from_dict({"state": "paused"})
    with pytest.raises(ValueError, match=r"T_wc has shape \(3, 3\), expected \(4, 4\)"):
        wire.encode(wire.Pose(1, 0.0, np.eye(3)))
    ids, pts, conf = _map_arrays(3)
    with pytest.raises(ValueError, match=r"conf has shape \(2,\)"):
        wire.encode(wire.MapSnapshot(1, 1, ids, pts, conf[:2]))
