"""ROS 1 bags and ROS 2 bags (a bag folder, a ``.db3`` or an ``.mcap`` file), read through ``rosbags``.

Topics read: event arrays (``dvs_msgs/EventArray`` of rpg_dvs_ros, ``prophesee_event_msgs/EventArray``
of the Prophesee driver), ``sensor_msgs/Imu``, ``sensor_msgs/CameraInfo`` (the calibration) and
``geometry_msgs/PoseStamped`` (ground truth, camera-to-world). The event messages' definitions are
kept here as text and registered with ``rosbags``, so no ROS install is needed; a bag that embeds
another layout under the same name is refused. Each kind's topic is chosen by an option
(``events_topic``, ...; CLI ``--events-topic``, ...) or found when the bag has one of that kind.

Event arrays are decoded from their serialized bytes with numpy (``rosbags``' generic
deserializer builds one Python object per event, about 0.2 M events/s), message after message, in
blocks of bounded size: the bag is never loaded whole. Event times are the events' own stamps
(microseconds), not the bag's record times; seeking decodes from the start.
"""

from __future__ import annotations

import argparse
import heapq
import struct
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, ClassVar, Iterable, Iterator

import numpy as np

from ..camera import Camera
from ..errors import InputError, first_line
from ..events import Events
from ..imu import ImuSamples
from .recording import GroundTruth, StreamedRecording

EVENT_ARRAYS = ("dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray")
IMU = "sensor_msgs/msg/Imu"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE = "geometry_msgs/msg/PoseStamped"
KINDS: dict[str, tuple[str, ...]] = {  # option -> the message types it accepts
    "events_topic": EVENT_ARRAYS, "imu_topic": (IMU,), "camera_info_topic": (CAMERA_INFO,), "pose_topic": (POSE,),
}
READ_AS = {"events_topic": "events", "imu_topic": "IMU", "camera_info_topic": "calibration", "pose_topic": "ground truth"}
BLOCK_EVENTS = 1 << 18  # events decoded at once (a few MB of message bytes)

# rpg_dvs_ros dvs_msgs and prophesee_ros_wrapper prophesee_event_msgs (the same layout, comments dropped)
_EVENT_MSG = {1: "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
              2: "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n"}
_EVENT_ARRAY_MSG = "std_msgs/Header header\nuint32 height\nuint32 width\n{pkg}/Event[] events\n"

_MAGIC_ROS1 = b"#ROSBAG V2.0\n"
_MAGIC_MCAP = b"\x89MCAP0\r\n"
_MAGIC_SQLITE = b"SQLite format 3\x00"

# one event: ROS 1 packs 13 bytes; CDR aligns the stamp to 4, so an event is 16 bytes from the
# second one on (the first, at a 4-aligned offset, is 13 bytes and padded into this layout)
_ROS1_EVENT = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("p", "u1")])
_CDR_EVENT = {
    end: np.dtype({"names": ["x", "y", "sec", "nsec", "p"], "formats": [f"{end}u2", f"{end}u2", f"{end}i4", f"{end}u4", "u1"],
                   "offsets": [0, 2, 6, 10, 14], "itemsize": 16})
    for end in "<>"
}


@dataclass(frozen=True)
class Topic:
    """One topic of a bag: its name, message type, message count and what this reader uses it for."""

    name: str
    msgtype: str
    count: int
    use: str | None = None  # what it is read as (READ_AS), or None (not read)


def add_topic_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--events-topic`` ... flags of commands that open recordings (ROS bags only)."""
    for option, types in KINDS.items():
        flag = "--" + option.replace("_", "-")
        p.add_argument(flag, metavar="TOPIC", dest=option,
                       help=f"ROS bags: the {' or '.join(t.replace('/msg/', '/') for t in types)} topic "
                            "(default: the bag's only one)")


def topic_options(args: argparse.Namespace) -> dict[str, str]:
    """The topic flags given on the command line, as ``open_recording`` options."""
    return {k: getattr(args, k) for k in KINDS if getattr(args, k, None) is not None}


@cache
def typestore(ros: int) -> Any:
    """The standard messages of ROS 1 Noetic or ROS 2 Humble plus the event arrays (text kept above)."""
    rosbags = _rosbags()
    store = rosbags.typesys.get_typestore(rosbags.typesys.Stores.ROS1_NOETIC if ros == 1 else rosbags.typesys.Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for msgtype in EVENT_ARRAYS:
        pkg = msgtype.split("/")[0]
        types.update(rosbags.typesys.get_types_from_msg(_EVENT_MSG[ros], f"{pkg}/msg/Event"))
        types.update(rosbags.typesys.get_types_from_msg(_EVENT_ARRAY_MSG.format(pkg=pkg), msgtype))
    store.register(types)
    return store


def _rosbags() -> Any:  # imported lazily: an optional dependency (the ``ros`` extra)
    try:
        import rosbags.highlevel
        import rosbags.typesys
    except ImportError:  # pragma: no cover - depends on the environment
        raise InputError("rosbags", "ROS bags need the rosbags package: pip install 'event3r-stream[ros]'") from None
    return rosbags


class RosbagRecording(StreamedRecording):
    """A ROS 1 or ROS 2 bag holding event arrays (and optionally IMU, camera info and poses)."""

    format = "rosbag"
    suffixes = (".bag", ".db3", ".mcap")
    options: ClassVar[tuple[str, ...]] = tuple(KINDS)

    def __init__(self, path: str | Path, events_topic: str | None = None, imu_topic: str | None = None,
                 camera_info_topic: str | None = None, pose_topic: str | None = None):
        super().__init__(path)
        self._reader = _open_reader(self.path)
        try:
            self.ros = 2 if self._reader.is2 else 1
            self._event_conn = None
            self._event_conn = self._choose("events_topic", events_topic)  # first: its namespace picks the others
            found = {"events_topic": self._event_conn, "imu_topic": self._choose("imu_topic", imu_topic),
                     "camera_info_topic": self._choose("camera_info_topic", camera_info_topic),
                     "pose_topic": self._choose("pose_topic", pose_topic)}
            self.topics: list[Topic] = [
                Topic(name, info.msgtype or "?", info.msgcount,
                      next((READ_AS[o] for o, c in found.items() if c is not None and c.topic == name), None))
                for name, info in sorted(self._reader.topics.items())]
            self._imu_conn = found["imu_topic"]
            self._check_event_layout()
            if found["camera_info_topic"] is not None:
                self.camera = self._camera(found["camera_info_topic"])
            if found["pose_topic"] is not None:
                self.groundtruth = GroundTruth(poses=self._poses(found["pose_topic"]))
            self._size = self._sensor_size()
        except BaseException:
            self.close()
            raise

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if path.is_dir():
            meta = path / "metadata.yaml"
            return meta.is_file() and b"rosbag2_bagfile_information" in meta.read_bytes()[:4096]
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(16)
        return (head.startswith(_MAGIC_ROS1) or head.startswith(_MAGIC_MCAP)
                or (head.startswith(_MAGIC_SQLITE) and path.suffix == ".db3"))

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size

    def close(self) -> None:
        if getattr(self, "_reader", None) is not None:
            self._reader.close()
            self._reader = None

    # --- topics ----------------------------------------------------------------------------

    def _listing(self) -> str:
        return ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(self._reader.topics.items())) or "none"

    def _choose(self, option: str, name: str | None) -> Any:
        """The connection of the topic ``option`` names, or the bag's only topic of its kind."""
        types = KINDS[option]
        flag = f"{option}= (CLI: --{option.replace('_', '-')})"
        topics = self._reader.topics
        if name is not None:
            if name not in topics:
                raise InputError(self.path, f"no topic {name!r}; the bag has: {self._listing()}")
            if topics[name].msgtype not in types:
                raise InputError(self.path, f"topic {name} holds {topics[name].msgtype}, not {' or '.join(types)}; "
                                            f"the bag has: {self._listing()}")
            return _one_connection(self.path, name, topics[name])
        candidates = sorted(t for t, info in topics.items() if info.msgtype in types)
        if option == "events_topic" and not candidates:
            raise InputError(self.path, f"no event topic ({' or '.join(types)}); the bag has: {self._listing()}")
        if len(candidates) > 1 and option != "events_topic" and self._event_conn is not None:
            # several cameras: the one in the event topic's namespace (/davis/left/events -> /davis/left/imu)
            space = self._event_conn.topic.rsplit("/", 1)[0] + "/"
            near = [t for t in candidates if t.startswith(space)]
            candidates = near if len(near) == 1 else candidates
        if len(candidates) > 1:
            raise InputError(self.path, f"several {' or '.join(types)} topics ({', '.join(candidates)}): "
                                        f"choose one with {flag}")
        return _one_connection(self.path, candidates[0], topics[candidates[0]]) if candidates else None

    def _check_event_layout(self) -> None:
        """Refuse a bag whose embedded event definition is not the layout decoded here."""
        msgtype = self._event_conn.msgtype
        ours, theirs = typestore(self.ros).fielddefs, self._reader.typestore.fielddefs
        event = msgtype.replace("EventArray", "Event")
        for name in (msgtype, event):
            if name in theirs and theirs[name] != ours[name]:
                raise InputError(self.path, f"topic {self._event_conn.topic}: the bag's {name} is not the "
                                            "rpg_dvs_ros / Prophesee layout (x, y, ts, polarity)")

    def _messages(self, connection: Any) -> Iterator[tuple[str, memoryview]]:
        """Each message's place (``topic message i``) and bytes; read errors are InputErrors."""
        messages = self._reader.messages(connections=[connection])
        i = 0
        while True:
            try:
                _, _, raw = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # rosbags' reader and storage errors, truncated files
                raise InputError(self.path, f"cannot read the bag ({first_line(exc)})",
                                 f"{connection.topic} message {i}") from None
            yield f"{connection.topic} message {i}", memoryview(raw)
            i += 1

    # --- events ----------------------------------------------------------------------------

    def _sensor_size(self) -> tuple[int, int]:
        for where, raw in self._messages(self._event_conn):
            _, w, h, _, _ = self._parse(_event_array, where, raw, self.ros)
            if w and h:
                if self.camera is not None and (self.camera.width, self.camera.height) != (w, h):
                    raise InputError(self.path, f"events are {w}x{h} but the camera info is "
                                                f"{self.camera.width}x{self.camera.height}", where)
                return w, h
            break
        if self.camera is not None:
            return self.camera.width, self.camera.height
        raise InputError(self.path, f"topic {self._event_conn.topic}: the event arrays carry no sensor size "
                                    "(width, height 0) and the bag has no camera info")

    def _parse(self, parser: Any, where: str, *args: Any) -> Any:
        try:
            return parser(*args)
        except _Malformed as exc:
            raise InputError(self.path, str(exc), where) from None

    def _blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        pieces: list[bytes | memoryview] = []
        held, block_order = 0, "<"
        for where, raw in self._messages(self._event_conn):
            start, w, h, n, order = self._parse(_event_array, where, raw, self.ros)
            if w and h and (w, h) != self._size:
                raise InputError(self.path, f"sensor size changes from {self._size[0]}x{self._size[1]} to {w}x{h}",
                                 where)
            if held and (order != block_order or held >= BLOCK_EVENTS):
                yield self._decode(pieces, block_order)
                pieces, held = [], 0
            pieces.extend(_event_bytes(raw, start, n, self.ros))
            held, block_order = held + n, order
        if held:
            yield self._decode(pieces, block_order)

    def _decode(self, pieces: list[bytes | memoryview], order: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        arr = np.frombuffer(b"".join(pieces), dtype=_ROS1_EVENT if self.ros == 1 else _CDR_EVENT[order])
        nsec = arr["nsec"]
        if len(arr) and int(nsec.max()) >= 1_000_000_000:
            raise InputError(self.path, f"an event stamp has {int(nsec.max())} nanoseconds (>= 1 s)",
                             f"topic {self._event_conn.topic}")
        t = arr["sec"].astype(np.int64) * 1_000_000 + (nsec // 1000).astype(np.int64)
        return arr["x"], arr["y"], t, arr["p"]

    # --- calibration, poses, IMU -----------------------------------------------------------

    def _camera(self, connection: Any) -> Camera:
        for where, raw in self._messages(connection):
            try:
                msg = self._reader.deserialize(bytes(raw), connection.msgtype)
            except Exception as exc:
                raise InputError(self.path, f"cannot decode the camera info ({first_line(exc)})", where) from None
            K = np.asarray(_field(msg, "k"), dtype=np.float64)
            D = np.asarray(_field(msg, "d"), dtype=np.float64)
            model = _DISTORTION_MODELS.get(msg.distortion_model.lower() or "plumb_bob")
            if model is None or D.size > (5 if model == "radtan" else 4):
                raise InputError(self.path, f"distortion model {msg.distortion_model!r} with {D.size} coefficients is "
                                            "not supported (plumb_bob/radtan, equidistant/fisheye)", connection.topic)
            try:
                return Camera(K.reshape(3, 3), int(msg.width), int(msg.height), D, model)
            except InputError as exc:
                raise InputError(self.path, exc.problem, where) from None
        raise InputError(self.path, "the camera info topic has no message", connection.topic)

    def _poses(self, connection: Any) -> np.ndarray:
        """TUM rows of every PoseStamped (header stamp; position; orientation x y z w)."""
        rows = [np.concatenate([[t * 1e-6], v])
                for t, v in self._stamped(connection, _POSE_DOUBLES)]
        out = np.array(rows, dtype=np.float64).reshape(-1, 8)
        if len(out) and np.any(np.linalg.norm(out[:, 4:8], axis=1) < 1e-9):
            raise InputError(self.path, "a pose's quaternion is zero", connection.topic)
        return out

    def imu_raw(self) -> ImuSamples | None:
        """The IMU topic's samples (header stamps, ``linear_acceleration``, ``angular_velocity``), or None."""
        if self._imu_conn is None:
            return None
        stamps, values = [], []
        for t, v in self._stamped(self._imu_conn, _IMU_DOUBLES):
            stamps.append(t)
            values.append(v)
        v = np.array(values, dtype=np.float64).reshape(-1, _IMU_DOUBLES)
        topic = self._imu_conn.topic
        return ImuSamples.checked(np.array(stamps, dtype=np.int64), v[:, 25:28], v[:, 13:16], str(self.path),
                                  lambda i: f"{topic} message {i}")

    def _stamped(self, connection: Any, doubles: int) -> Iterator[tuple[int, np.ndarray]]:
        """Header stamp (us) and the ``doubles`` float64 numbers after the header of each message."""
        for where, raw in self._messages(connection):
            t, values = self._parse(_stamped_doubles, where, raw, self.ros, doubles)
            if not np.all(np.isfinite(values)):
                raise InputError(self.path, "a number is not finite", where)
            yield t, values


_DISTORTION_MODELS = {"plumb_bob": "radtan", "radtan": "radtan", "equidistant": "equidistant",
                      "fisheye": "equidistant", "kannala_brandt": "equidistant"}
_POSE_DOUBLES = 7  # position xyz, orientation xyzw
_IMU_DOUBLES = 37  # orientation 4, covariance 9, angular velocity 3, covariance 9, linear acceleration 3, covariance 9


def _field(msg: Any, name: str) -> Any:
    """A CameraInfo field: lower case in ROS 2 (``k``), upper case in ROS 1 (``K``)."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def _open_reader(path: Path) -> Any:
    if path.is_file() and path.suffix != ".bag":
        with open(path, "rb") as fh:
            if fh.read(len(_MAGIC_ROS1)) == _MAGIC_ROS1:
                raise InputError(path, "a ROS 1 bag must be named *.bag (rosbags picks the reader by name)")
    rosbags = _rosbags()
    try:
        reader = rosbags.highlevel.AnyReader([path], default_typestore=typestore(1 if path.suffix == ".bag" else 2))
        reader.open()
    except Exception as exc:
        raise InputError(path, f"cannot open as a ROS bag ({first_line(exc)})") from None
    return reader


def _one_connection(path: Path, name: str, info: Any) -> Any:
    if len(info.connections) != 1:  # the same topic from several publishers with different definitions
        raise InputError(path, f"topic {name} has {len(info.connections)} connections; only one is supported")
    return info.connections[0]


class _Malformed(ValueError):
    """A message whose bytes do not hold its type's layout (turned into an InputError by the caller)."""


def _string_end(raw: memoryview, offset: int, fmt: str) -> int:
    """Offset after a length-prefixed string at ``offset``."""
    if offset + 4 > len(raw):
        raise _Malformed("message truncated in its header")
    end = offset + 4 + struct.unpack_from(fmt, raw, offset)[0]
    if end > len(raw):
        raise _Malformed("message truncated in its header (frame id longer than the message)")
    return end


def _cdr_body(raw: memoryview) -> tuple[memoryview, str]:
    """The CDR payload after its 4-byte encapsulation header, and its byte order."""
    if len(raw) < 4 or bytes(raw[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise _Malformed("not a plain CDR message (encapsulation header)")
    return raw[4:], "<" if raw[1] == 1 else ">"


def _event_array(raw: memoryview, ros: int) -> tuple[int, int, int, int, str]:
    """Offset of the first event in ``raw``, width, height, event count and byte order of one event array."""
    if ros == 1:
        o, end = _string_end(raw, 12, "<I"), "<"  # seq, stamp (sec, nsec), frame_id
    else:
        body, end = _cdr_body(raw)
        o = 4 + (-(-_string_end(body, 8, end + "I") // 4) * 4)  # stamp, frame_id, align 4
    if o + 12 > len(raw):
        raise _Malformed("message truncated before its events")
    h, w, n = struct.unpack_from(end + "3I", raw, o)
    o += 12
    need = 13 * n if ros == 1 else (16 * n - 3 if n else 0)
    have = len(raw) - o
    if have < need or have > need + (0 if ros == 1 else 3):  # CDR may pad the message to 4 bytes
        raise _Malformed(f"{n} events need {need} bytes, the message holds {have}")
    return o, int(w), int(h), int(n), end


def _event_bytes(raw: memoryview, start: int, n: int, ros: int) -> list[bytes | memoryview]:
    """The events of one array as whole records of the decoding dtype."""
    if ros == 1 or n == 0:
        return [raw[start:start + 13 * n]]
    first = bytes(raw[start:start + 4]) + b"\0\0" + bytes(raw[start + 4:start + 13]) + b"\0"
    return [first, raw[start + 14:start + 16 * n - 3], b"\0"] if n > 1 else [first]


def _stamped_doubles(raw: memoryview, ros: int, count: int) -> tuple[int, np.ndarray]:
    """Header stamp (us) and the ``count`` float64 that follow the header (Imu, PoseStamped)."""
    if ros == 1:
        if len(raw) < 16:
            raise _Malformed("message truncated in its header")
        sec, nsec = struct.unpack_from("<II", raw, 4)
        o, end = _string_end(raw, 12, "<I"), "<"
    else:
        body, end = _cdr_body(raw)
        if len(body) < 12:
            raise _Malformed("message truncated in its header")
        sec, nsec = struct.unpack_from(end + "iI", body, 0)
        o = 4 + (-(-_string_end(body, 8, end + "I") // 8) * 8)  # float64 aligned to 8
    if o + 8 * count > len(raw):
        raise _Malformed(f"message too short ({len(raw)} bytes) for its {count} numbers")
    if nsec >= 1_000_000_000:
        raise _Malformed(f"stamp has {nsec} nanoseconds (>= 1 s)")
    return sec * 1_000_000 + nsec // 1000, np.frombuffer(raw, dtype=end + "f8", count=count, offset=o)


# --- writing (tests, benchmarks, feeding ROS tools) --------------------------------------------

def encode_event_array(events: Events, ros: int, frame_id: str = "camera") -> bytes:
    """One event array message (ROS 1 or little-endian CDR bytes), stamped with its last event."""
    n = len(events)
    t = events.t.astype(np.int64)
    stamp = int(t[-1]) if n else 0
    sec, nsec = stamp // 1_000_000, (stamp % 1_000_000) * 1000
    name = frame_id.encode()
    w, h = events.sensor_size
    if ros == 1:
        head = struct.pack(f"<3II{len(name)}s3I", 0, sec, nsec, len(name), name, h, w, n)
    else:
        head = struct.pack(f"<4siII{len(name) + 1}s", b"\x00\x01\x00\x00", sec, nsec, len(name) + 1, name)
        head += b"\0" * (-(len(head) - 4) % 4) + struct.pack("<3I", h, w, n)
    rec = np.zeros(n, _ROS1_EVENT if ros == 1 else _CDR_EVENT["<"])
    rec["x"], rec["y"], rec["p"] = events.x, events.y, events.p > 0
    rec["sec"], rec["nsec"] = t // 1_000_000, (t % 1_000_000) * 1000
    body = rec.tobytes()
    if ros == 2 and n:  # the first event's stamp is 4-aligned without padding; the last one is not padded
        body = body[:4] + body[6:15] + (b"\0" + body[16:-1] if n > 1 else b"")
    return head + body


def write_bag(path: str | Path, chunks: Iterable[Events], ros: int, *, message_us: int = 10_000,
              camera: Camera | None = None, poses: np.ndarray | None = None, imu: ImuSamples | None = None,
              events_type: str = EVENT_ARRAYS[0], storage: str = "sqlite3",
              topics: dict[str, str] | None = None) -> Path:
    """Write time-ordered event chunks (one array per ``message_us``) and optionally a camera info,
    PoseStamped TUM rows and IMU samples as a ROS 1 bag (``ros=1``) or a
    ROS 2 bag folder (``ros=2``; ``storage`` ``sqlite3`` or ``mcap``). Default topics
    ``/dvs/events``, ``/dvs/camera_info``, ``/dvs/imu``, ``/dvs/pose``; ``topics`` maps options
    (``events_topic``, ...) to other names."""
    _rosbags()
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

    path = Path(path)
    names = {"events_topic": "/dvs/events", "camera_info_topic": "/dvs/camera_info", "imu_topic": "/dvs/imu",
             "pose_topic": "/dvs/pose", **(topics or {})}
    store = typestore(ros)
    serialize = store.serialize_ros1 if ros == 1 else store.serialize_cdr
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with (Writer1(path) if ros == 1 else Writer2(path, version=9, storage_plugin=plugin)) as writer:
        def connect(option: str, msgtype: str) -> Any:
            return writer.add_connection(names[option], msgtype, typestore=store)

        streams: list[Iterator[tuple[int, Any, bytes]]] = []
        events = connect("events_topic", events_type)
        streams.append((int(c.t[-1]) * 1000, events, encode_event_array(c, ros)) for c in _by_time(chunks, message_us))
        if camera is not None:
            info = connect("camera_info_topic", CAMERA_INFO)
            streams.append(iter([(0, info, serialize(_camera_info(store, camera, ros), CAMERA_INFO))]))
        if poses is not None:
            pose = connect("pose_topic", POSE)
            streams.append((int(round(r[0] * 1e6)) * 1000, pose, serialize(_pose(store, r, ros), POSE)) for r in poses)
        if imu is not None:
            sensor = connect("imu_topic", IMU)
            streams.append((int(t) * 1000, sensor, serialize(_imu(store, int(t), a, g, ros), IMU)) for t, a, g in zip(imu.t, imu.acc, imu.gyro))
        for t_ns, connection, raw in heapq.merge(*streams, key=lambda m: m[0]):
            writer.write(connection, t_ns, bytes(raw))
    return path


def _by_time(chunks: Iterable[Events], span_us: int) -> Iterator[Events]:
    """The events cut at multiples of ``span_us`` (empty spans skipped)."""
    pending: list[Events] = []
    edge: int | None = None
    for chunk in chunks:
        while len(chunk):
            edge = (int(chunk.t[0]) // span_us + 1) * span_us if edge is None else edge
            cut = int(np.searchsorted(chunk.t, edge))
            pending.append(chunk[:cut])
            chunk = chunk[cut:]
            if len(chunk):
                whole = Events.concatenate(pending)
                if len(whole):
                    yield whole
                pending, edge = [], None
    if pending and sum(len(c) for c in pending):
        yield Events.concatenate(pending)


def _header(store: Any, t_us: int, ros: int, frame_id: str) -> Any:
    types = store.types
    stamp = types["builtin_interfaces/msg/Time"](sec=t_us // 1_000_000, nanosec=(t_us % 1_000_000) * 1000)
    extra = {"seq": 0} if ros == 1 else {}
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **extra)


def _camera_info(store: Any, camera: Camera, ros: int) -> Any:
    model = "plumb_bob" if camera.model == "radtan" else "equidistant"
    dist = camera.dist if camera.model == "radtan" else camera.dist[:4]
    P = np.column_stack([camera.K, np.zeros(3)])
    fields = {"k": camera.K.ravel(), "d": np.asarray(dist, np.float64), "r": np.eye(3).ravel(), "p": P.ravel()}
    if ros == 1:
        fields = {k.upper(): v for k, v in fields.items()}
    types = store.types
    roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return types[CAMERA_INFO](header=_header(store, 0, ros, "camera"), height=camera.height, width=camera.width,
                              distortion_model=model, binning_x=0, binning_y=0, roi=roi, **fields)


def _pose(store: Any, row: np.ndarray, ros: int) -> Any:
    types = store.types
    pose = types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](*row[1:4]),
                                           orientation=types["geometry_msgs/msg/Quaternion"](*row[4:8]))
    return types[POSE](header=_header(store, int(round(row[0] * 1e6)), ros, "world"), pose=pose)


def _imu(store: Any, t_us: int, acc: np.ndarray, gyro: np.ndarray, ros: int) -> Any:
    types = store.types
    vector, zeros = types["geometry_msgs/msg/Vector3"], np.zeros(9)
    return types[IMU](header=_header(store, t_us, ros, "imu"),
                      orientation=types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
                      orientation_covariance=np.r_[-1.0, np.zeros(8)],  # -1: no orientation estimate
                      angular_velocity=vector(*gyro), angular_velocity_covariance=zeros,
                      linear_acceleration=vector(*acc), linear_acceleration_covariance=zeros)
