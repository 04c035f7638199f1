"""The versioned binary wire format of every zenoh payload (documented in ``docs/wire.md``).

Each payload is a 16-byte header followed by a fixed little-endian body and then flat arrays,
so that a C, C++ or Rust client can read it with a struct and a few pointer offsets:

``magic "E3RW" | version u16 | type u16 | body_size u32 | reserved u32 (0)``

Arrays start at 8-byte aligned offsets wherever their element size allows it. :func:`encode`
turns a message dataclass into bytes; :func:`decode` validates everything (magic, version,
type, sizes, bounds, finiteness, ordering) and raises :class:`~event3r_stream.errors.InputError`
naming the payload's source and the byte or field at fault.
"""

from __future__ import annotations

import enum
import json
import math
import struct
from dataclasses import dataclass, field, fields
from typing import Any, Callable, TypeVar

import numpy as np

from ..errors import InputError
from ..events import Events
from ..imu import ImuSamples

MAGIC = b"E3RW"
VERSION = 1
HEADER = struct.Struct("<4sHHII")
SCHEMA = f"event3r-stream/wire/{VERSION}"


class MessageType(enum.IntEnum):
    """The ``type`` field of the header."""

    EVENTS = 1
    POSE = 2
    KEYFRAME = 3
    MAP_DELTA = 4
    MAP = 5
    TRAJECTORY = 6
    STATUS = 7
    IMU = 8


EVENTS_END_OF_STREAM = 1
"""Flag bit of an event packet: the publisher sends no more packets after this one."""


@dataclass(frozen=True, eq=False)
class EventPacket:
    """A chunk of events with a per-publisher sequence number (gaps reveal lost packets)."""

    seq: int
    events: Events
    end_of_stream: bool = False


@dataclass(frozen=True, eq=False)
class ImuPacket:
    """IMU samples (t in the events' time base: any time offset already applied) with a
    per-publisher sequence number, and the camera-IMU extrinsic ``T_cam_imu`` they go with."""

    seq: int
    samples: ImuSamples
    T_cam_imu: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass(frozen=True, eq=False)
class Pose:
    """The camera pose of one processed window at its centre-bin time ``t_s`` (seconds)."""

    seq: int
    t_s: float
    T_wc: np.ndarray
    keyframe_id: int = -1
    quality: float = math.nan


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A keyframe: pose, intrinsics of the depth grid, depth and confidence ``(H, W)``."""

    id: int
    t_s: float
    T_wc: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    conf: np.ndarray


@dataclass(frozen=True, eq=False)
class MapDelta:
    """Changes to the fused map that turn version ``base_version`` into ``version``.

    ``ids`` (N,) name points that are new or moved (``points`` (N,3), ``conf`` (N,)); ``removed``
    names points that are gone. ``epoch`` identifies one publisher's lifetime: a listener whose
    epoch or version does not match ``base_version`` has missed something and re-fetches the map.
    """

    epoch: int
    version: int
    base_version: int
    ids: np.ndarray
    points: np.ndarray
    conf: np.ndarray
    removed: np.ndarray


@dataclass(frozen=True, eq=False)
class MapSnapshot:
    """The whole fused map at ``version`` (the reply of the ``map`` queryable)."""

    epoch: int
    version: int
    ids: np.ndarray
    points: np.ndarray
    conf: np.ndarray

    @classmethod
    def empty(cls, epoch: int = 0) -> "MapSnapshot":
        return cls(epoch, 0, np.zeros(0, np.uint64), np.zeros((0, 3), np.float32), np.zeros(0, np.float32))

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """TUM rows ``t tx ty tz qx qy qz qw`` (N, 8), camera-to-world, t in seconds."""

    rows: np.ndarray


RUN_STATES = ("running", "finished", "failed", "interrupted")
"""STATUS ``state`` values by their number; "interrupted" (3): the run stopped on Ctrl-C or
SIGTERM, its outputs cover what it processed (added to version 1 as docs/wire.md allows)."""


@dataclass(frozen=True)
class Status:
    """The heartbeat: counts, latency and speed of a run; ``extra`` holds any other JSON values."""

    seq: int = 0
    state: str = "running"
    events: int = 0
    windows: int = 0
    keyframes: int = 0
    dropped_windows: int = 0
    map_points: int = 0
    map_version: int = 0
    stream_s: float = 0.0
    wall_s: float = 0.0
    realtime_factor: float = math.nan
    latency_ms_p50: float = math.nan
    latency_ms_p95: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.state not in RUN_STATES:
            raise ValueError(f"status state {self.state!r} is not one of {', '.join(RUN_STATES)}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], seq: int = 0) -> "Status":
        """Known keys fill the fixed fields; the rest goes to ``extra``."""
        names = {f.name for f in fields(cls)} - {"seq", "extra"}
        known = {k: v for k, v in values.items() if k in names}
        extra = dict(values.get("extra", {}))
        extra.update({k: v for k, v in values.items() if k not in names and k not in ("seq", "extra")})
        return cls(seq=seq, extra=extra, **known)

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        out.update(self.extra)
        return out


Message = EventPacket | ImuPacket | Pose | Keyframe | MapDelta | MapSnapshot | Trajectory | Status
M = TypeVar("M")

# Fixed parts of each body (after the header).
_EVENTS = struct.Struct("<QIHHII")  # seq, n, width, height, flags, reserved
_IMU = struct.Struct("<QII")  # seq, n, reserved  (+ T_cam_imu 16 f64, t n i64, acc 3n f64, gyro 3n f64)
_POSE = struct.Struct("<Qdqd")  # seq, t_s, keyframe_id, quality  (+ T_wc 16 f64)
_KEYFRAME = struct.Struct("<QdII")  # id, t_s, height, width  (+ T_wc 16 f64, K 9 f64)
_MAP_DELTA = struct.Struct("<QQQII")  # epoch, version, base_version, n, n_removed
_MAP = struct.Struct("<QQII")  # epoch, version, n, reserved
_TRAJECTORY = struct.Struct("<II")  # n, reserved
_STATUS = struct.Struct("<QII6Q5d")  # seq, state, json_size, 6 counts, 5 floats
_STATUS_COUNTS = ("events", "windows", "keyframes", "dropped_windows", "map_points", "map_version")
_STATUS_FLOATS = ("stream_s", "wall_s", "realtime_factor", "latency_ms_p50", "latency_ms_p95")


# ---------------------------------------------------------------- encoding


def encode(msg: Message) -> bytes:
    """The wire bytes of ``msg`` (header included)."""
    for cls, (mtype, body) in _ENCODERS.items():
        if isinstance(msg, cls):
            parts = body(msg)
            size = sum(len(p) for p in parts)
            return b"".join([HEADER.pack(MAGIC, VERSION, mtype, size, 0), *parts])
    raise TypeError(f"cannot encode {type(msg).__name__}")


def _le(a: np.ndarray, dtype: str, shape: tuple[int, ...] | None = None, name: str = "array") -> bytes:
    arr = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr.tobytes()


def _body_events(m: EventPacket) -> list[bytes]:
    e = m.events
    flags = EVENTS_END_OF_STREAM if m.end_of_stream else 0
    return [
        _EVENTS.pack(m.seq, len(e), e.width, e.height, flags, 0),
        _le(e.t, "i8"),
        _le(e.x, "u2"),
        _le(e.y, "u2"),
        _le(e.p, "i1"),
    ]


def _body_imu(m: ImuPacket) -> list[bytes]:
    s = m.samples
    n = len(s)
    return [
        _IMU.pack(m.seq, n, 0),
        _le(m.T_cam_imu, "f8", (4, 4), "T_cam_imu"),
        _le(s.t, "i8", (n,), "t"),
        _le(s.acc, "f8", (n, 3), "acc"),
        _le(s.gyro, "f8", (n, 3), "gyro"),
    ]


def _body_pose(m: Pose) -> list[bytes]:
    return [
        _POSE.pack(m.seq, m.t_s, m.keyframe_id, m.quality),
        _le(m.T_wc, "f8", (4, 4), "T_wc"),
    ]


def _body_keyframe(m: Keyframe) -> list[bytes]:
    depth = np.asarray(m.depth)
    if depth.ndim != 2:
        raise ValueError(f"depth has shape {depth.shape}, expected (H, W)")
    h, w = depth.shape
    return [
        _KEYFRAME.pack(m.id, m.t_s, h, w),
        _le(m.T_wc, "f8", (4, 4), "T_wc"),
        _le(m.K, "f8", (3, 3), "K"),
        _le(depth, "f4"),
        _le(m.conf, "f4", (h, w), "conf"),
    ]


def _points_parts(ids: np.ndarray, points: np.ndarray, conf: np.ndarray) -> list[bytes]:
    n = len(ids)
    return [_le(ids, "u8", (n,), "ids"), _le(points, "f4", (n, 3), "points"), _le(conf, "f4", (n,), "conf")]


def _body_map_delta(m: MapDelta) -> list[bytes]:
    removed = np.asarray(m.removed).reshape(-1)
    return [
        _MAP_DELTA.pack(m.epoch, m.version, m.base_version, len(m.ids), len(removed)),
        *_points_parts(m.ids, m.points, m.conf),
        _le(removed, "u8"),
    ]


def _body_map(m: MapSnapshot) -> list[bytes]:
    return [_MAP.pack(m.epoch, m.version, len(m.ids), 0), *_points_parts(m.ids, m.points, m.conf)]


def _body_trajectory(m: Trajectory) -> list[bytes]:
    rows = np.asarray(m.rows).reshape(-1, 8)
    return [_TRAJECTORY.pack(len(rows), 0), _le(rows, "f8")]


def _body_status(m: Status) -> list[bytes]:
    extra = json.dumps(_json_safe(m.extra), default=str, allow_nan=False).encode() if m.extra else b""
    counts = [int(getattr(m, k)) for k in _STATUS_COUNTS]
    floats = [float(getattr(m, k)) for k in _STATUS_FLOATS]
    return [_STATUS.pack(m.seq, RUN_STATES.index(m.state), len(extra), *counts, *floats), extra]


def _json_safe(values: dict[str, Any]) -> dict[str, Any]:
    """Non-finite floats become null: strict JSON, readable by any client."""
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in values.items()}


_ENCODERS: dict[type, tuple[MessageType, Callable[[Any], list[bytes]]]] = {
    EventPacket: (MessageType.EVENTS, _body_events),
    ImuPacket: (MessageType.IMU, _body_imu),
    Pose: (MessageType.POSE, _body_pose),
    Keyframe: (MessageType.KEYFRAME, _body_keyframe),
    MapDelta: (MessageType.MAP_DELTA, _body_map_delta),
    MapSnapshot: (MessageType.MAP, _body_map),
    Trajectory: (MessageType.TRAJECTORY, _body_trajectory),
    Status: (MessageType.STATUS, _body_status),
}


# ---------------------------------------------------------------- decoding


class _Reader:
    """Reads fixed structs and arrays from a payload, failing with the byte offset at fault."""

    def __init__(self, data: bytes, source: str, what: str):
        self.data, self.source, self.what, self.pos = data, source, what, HEADER.size

    def fail(self, problem: str, at: int | None = None) -> InputError:
        return InputError(self.source, f"{self.what}: {problem}", f"byte {self.pos if at is None else at}")

    def struct(self, s: struct.Struct) -> tuple:
        if self.pos + s.size > len(self.data):
            raise self.fail(f"truncated: fixed part needs {s.size} bytes, {len(self.data) - self.pos} left")
        out = s.unpack_from(self.data, self.pos)
        self.pos += s.size
        return out

    def array(self, dtype: str, count: int, name: str) -> np.ndarray:
        dt = np.dtype(dtype).newbyteorder("<")
        size = dt.itemsize * count
        if self.pos + size > len(self.data):
            raise self.fail(f"truncated: {name} needs {size} bytes, {len(self.data) - self.pos} left")
        out = np.frombuffer(self.data, dt, count, self.pos)
        self.pos += size
        return out

    def done(self) -> None:
        if self.pos != len(self.data):
            raise self.fail(f"{len(self.data) - self.pos} unexpected bytes after the message")

    def finite(self, a: np.ndarray, name: str) -> None:
        bad = ~np.isfinite(a)
        if bad.any():
            raise self.fail(f"{name} is not finite at index {int(np.argmax(bad.reshape(-1)))}")


def read_header(data: bytes, source: str = "payload") -> MessageType:
    """Check magic, version and size of a payload; return its message type."""
    if len(data) < HEADER.size:
        raise InputError(source, f"payload of {len(data)} bytes is shorter than the 16-byte header")
    magic, version, mtype, size, _ = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise InputError(source, f"bad magic {magic!r}, expected {MAGIC!r} (not an event3r-stream payload)", "byte 0")
    if version != VERSION:
        raise InputError(
            source, f"wire version {version} is not supported (this build reads version {VERSION})", "byte 4"
        )
    try:
        mtype = MessageType(mtype)
    except ValueError:
        raise InputError(source, f"unknown message type {mtype}", "byte 6") from None
    if size != len(data) - HEADER.size:
        raise InputError(
            source, f"header says a {size}-byte body, the payload has {len(data) - HEADER.size}", "byte 8"
        )
    return mtype


def decode(data: bytes | bytearray | memoryview, source: str = "payload", expect: type[M] | None = None) -> M:
    """Parse and validate one payload; ``expect`` (a message class) rejects other types."""
    data = bytes(data)
    mtype = read_header(data, source)
    cls, body = _DECODERS[mtype]
    if expect is not None and cls is not expect:
        raise InputError(source, f"got a {mtype.name} message, expected {_TYPE_OF[expect].name}", "byte 6")
    return body(_Reader(data, source, mtype.name))


def _decode_events(r: _Reader) -> EventPacket:
    seq, n, width, height, flags, _ = r.struct(_EVENTS)
    t = r.array("i8", n, "t")
    x = r.array("u2", n, "x")
    y = r.array("u2", n, "y")
    p = r.array("i1", n, "p")
    r.done()
    bad = (p != 1) & (p != -1)
    if bad.any():
        raise r.fail(f"polarity {p[np.argmax(bad)]} is not -1/+1 at event {int(np.argmax(bad))}")
    events = Events.from_arrays(x, y, t, p, width, height, source=f"{r.source}: EVENTS seq {seq}")
    return EventPacket(seq, events, bool(flags & EVENTS_END_OF_STREAM))


def _decode_imu(r: _Reader) -> ImuPacket:
    seq, n, _ = r.struct(_IMU)
    T = _pose_matrix(r, "T_cam_imu")
    t = r.array("i8", n, "t")
    acc = r.array("f8", 3 * n, "acc").reshape(n, 3)
    gyro = r.array("f8", 3 * n, "gyro").reshape(n, 3)
    r.done()
    return ImuPacket(seq, ImuSamples.checked(t, acc, gyro, f"{r.source}: IMU seq {seq}"), T)


def _pose_matrix(r: _Reader, name: str) -> np.ndarray:
    T = r.array("f8", 16, name).reshape(4, 4)
    r.finite(T, name)
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise r.fail(f"{name} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def _decode_pose(r: _Reader) -> Pose:
    seq, t_s, kf, quality = r.struct(_POSE)
    T = _pose_matrix(r, "T_wc")
    r.done()
    if not math.isfinite(t_s):
        raise r.fail("t_s is not finite", HEADER.size + 8)
    return Pose(seq, t_s, T, kf, quality)


def _decode_keyframe(r: _Reader) -> Keyframe:
    kid, t_s, h, w = r.struct(_KEYFRAME)
    T = _pose_matrix(r, "T_wc")
    K = r.array("f8", 9, "K").reshape(3, 3)
    r.finite(K, "K")
    depth = r.array("f4", h * w, "depth").reshape(h, w)
    conf = r.array("f4", h * w, "conf").reshape(h, w)
    r.done()
    if not math.isfinite(t_s):
        raise r.fail("t_s is not finite", HEADER.size + 8)
    return Keyframe(kid, t_s, T, K, depth, conf)


def _read_points(r: _Reader, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids = r.array("u8", n, "ids")
    points = r.array("f4", 3 * n, "points").reshape(n, 3)
    conf = r.array("f4", n, "conf")
    r.finite(points, "points")
    r.finite(conf, "conf")
    if n > 1 and len(np.unique(ids)) != n:
        raise r.fail("point ids are not unique")
    return ids, points, conf


def _decode_map_delta(r: _Reader) -> MapDelta:
    epoch, version, base, n, n_removed = r.struct(_MAP_DELTA)
    ids, points, conf = _read_points(r, n)
    removed = r.array("u8", n_removed, "removed")
    r.done()
    if version <= base:
        raise r.fail(f"version {version} is not after base version {base}", HEADER.size + 8)
    return MapDelta(epoch, version, base, ids, points, conf, removed)


def _decode_map(r: _Reader) -> MapSnapshot:
    epoch, version, n, _ = r.struct(_MAP)
    ids, points, conf = _read_points(r, n)
    r.done()
    return MapSnapshot(epoch, version, ids, points, conf)


def _decode_trajectory(r: _Reader) -> Trajectory:
    (n, _) = r.struct(_TRAJECTORY)
    rows = r.array("f8", 8 * n, "rows").reshape(n, 8)
    r.done()
    r.finite(rows, "rows")
    return Trajectory(rows)


def _decode_status(r: _Reader) -> Status:
    seq, state, json_size, *values = r.struct(_STATUS)
    raw = r.array("u1", json_size, "extra").tobytes()
    r.done()
    if state >= len(RUN_STATES):
        raise r.fail(f"unknown run state {state}", HEADER.size + 8)
    try:
        extra = json.loads(raw.decode()) if raw else {}
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise r.fail(f"extra is not valid JSON ({exc})", HEADER.size + _STATUS.size) from None
    if not isinstance(extra, dict):
        raise r.fail("extra is not a JSON object", HEADER.size + _STATUS.size)
    counts = dict(zip(_STATUS_COUNTS, values[: len(_STATUS_COUNTS)]))
    floats = dict(zip(_STATUS_FLOATS, values[len(_STATUS_COUNTS) :]))
    return Status(seq=seq, state=RUN_STATES[state], extra=extra, **counts, **floats)


_DECODERS: dict[MessageType, tuple[type, Callable[[_Reader], Any]]] = {
    MessageType.EVENTS: (EventPacket, _decode_events),
    MessageType.IMU: (ImuPacket, _decode_imu),
    MessageType.POSE: (Pose, _decode_pose),
    MessageType.KEYFRAME: (Keyframe, _decode_keyframe),
    MessageType.MAP_DELTA: (MapDelta, _decode_map_delta),
    MessageType.MAP: (MapSnapshot, _decode_map),
    MessageType.TRAJECTORY: (Trajectory, _decode_trajectory),
    MessageType.STATUS: (Status, _decode_status),
}
_TYPE_OF = {cls: mtype for mtype, (cls, _) in _DECODERS.items()}
