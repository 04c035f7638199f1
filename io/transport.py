"""Zenoh transport: session setup, the key layout, run publishers and the event subscriber.

Key layout (ARCHITECTURE.md, contract), all payloads in the wire format of :mod:`.wire`::

    event3r/<run>/events          input event packets             EventPublisher -> EventSubscriber
    event3r/<run>/imu             input IMU packets               ImuPublisher -> ImuSubscriber (imu_transport)
    event3r/<run>/pose            one per processed window        RunPublisher.pose
    event3r/<run>/keyframe/<id>   one per keyframe (re-sent)      RunPublisher.keyframe
    event3r/<run>/map/delta       fused-map changes               RunPublisher.map_delta
    event3r/<run>/map             queryable: the whole map        RunPublisher.serve
    event3r/<run>/trajectory      queryable: the whole trajectory RunPublisher.serve
    event3r/<run>/status          heartbeat + liveliness token    RunPublisher.status

Publishing never blocks the caller: :class:`RunPublisher` encodes in the caller's thread (which
also snapshots the arrays) and hands the bytes to one sender thread through a bounded queue that
drops the oldest item when full; the zenoh publishers use ``CongestionControl.DROP``, but for the
poses (``BLOCK``: small, and a listener must end with every window's final pose).
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import logging
import math
import re
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import zenoh

from ..errors import InputError
from ..events import Events
from . import wire
from .event_queue import EventQueue

if TYPE_CHECKING:
    from .ros2 import Ros2Publisher

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
DEFAULT_RUN = "default"
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
"""How often a session retries an endpoint nobody listens on yet: at most every second (zenoh's
own default backs off to 4 s, so a listener started before a short run could miss all of it)."""
ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(wire.SCHEMA)
HUB, CLIENT = "hub", "client"
"""Session roles: a hub (run/live/demo) listens on the default endpoint, a client connects to it."""

_RUN_NAME = re.compile(r"^[A-Za-z0-9_\-.]+$")

MapProvider = Callable[[], "tuple[int, np.ndarray, np.ndarray, np.ndarray]"]
TrajectoryProvider = Callable[[], np.ndarray]


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run: str = DEFAULT_RUN

    def __post_init__(self) -> None:
        if not _RUN_NAME.match(self.run):
            raise InputError("--run", f"run name {self.run!r} may hold only letters, digits, '_', '-' and '.'")

    @property
    def prefix(self) -> str:
        return f"event3r/{self.run}"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @property
    def imu(self) -> str:
        return f"{self.prefix}/imu"

    @property
    def pose(self) -> str:
        return f"{self.prefix}/pose"

    def keyframe(self, kf_id: int | str) -> str:
        """``keyframe/<id>``; ``keyframe("*")`` is the wildcard over all keyframes."""
        return f"{self.prefix}/keyframe/{kf_id}"

    @property
    def map_delta(self) -> str:
        return f"{self.prefix}/map/delta"

    @property
    def map(self) -> str:
        return f"{self.prefix}/map"

    @property
    def trajectory(self) -> str:
        return f"{self.prefix}/trajectory"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"


# ---------------------------------------------------------------- session configuration


def zenoh_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
    mode: str | None = None,
    role: str = HUB,
) -> zenoh.Config:
    """A session config; explicit ``listen``, ``connect`` and ``mode`` override the rest.

    Without a ``config_file``: peer mode, multicast scouting off, and with no endpoints given a
    ``hub`` listens on ``tcp/127.0.0.1:7447`` while a ``client`` connects to it (and listens on
    a free loopback port only), retrying an endpoint not up yet every second at most
    (:data:`CONNECT_RETRY`). A ``config_file`` (zenoh JSON5) is taken as the whole configuration
    instead.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise InputError(path, "no such zenoh config file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise InputError(path, f"not a valid zenoh JSON5 config ({_first_line(exc)})") from None
    else:
        conf = zenoh.Config()
        _insert(conf, "mode", "peer", "--zenoh-mode")
        _insert(conf, "scouting/multicast/enabled", False, "scouting")
        _insert(conf, "connect/retry", CONNECT_RETRY, "connect retry")
        if not listen and not connect:
            listen, connect = ([DEFAULT_ENDPOINT], []) if role == HUB else ([], [DEFAULT_ENDPOINT])
        # zenoh's own default would listen on every interface
        listen = listen or [LOOPBACK_ANY_PORT]
    if mode is not None:
        _insert(conf, "mode", mode, "--zenoh-mode")
    if listen:
        _insert(conf, "listen/endpoints", list(listen), "--zenoh-listen")
    if connect:
        _insert(conf, "connect/endpoints", list(connect), "--zenoh-connect")
    return conf


def _insert(conf: zenoh.Config, key: str, value: Any, flag: str) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise InputError(flag, f"{value!r} is not valid for zenoh {key} ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a zenoh session; a busy or invalid endpoint is a one-line :class:`InputError`."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        message = _first_line(exc)
        hint = ""
        if "in use" in message:
            hint = " (another process listens there: pass --zenoh-listen or --zenoh-connect)"
        raise InputError("zenoh", f"cannot open a session: {message.split(' at /')[0]}{hint}") from None


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str = HUB) -> None:
    """The zenoh flags shared by every command that opens a session (see :func:`session_config`)."""
    default = "listen on" if role == HUB else "connect to"
    g = parser.add_argument_group("zenoh", f"session options (default: peer mode, {default} {DEFAULT_ENDPOINT})")
    g.add_argument("--run", default=DEFAULT_RUN, metavar="NAME", help="run name in the keys event3r/NAME/...")
    g.add_argument("--zenoh-listen", action="append", default=[], metavar="EP", help="listen endpoint (repeatable)")
    g.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help="connect endpoint, e.g. a router's tcp/host:7447 (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file (flags override it)")
    g.add_argument("--zenoh-mode", choices=["peer", "client"], help="session mode (default: peer)")
    if role == HUB:
        g.add_argument("--ros2", choices=["rmw_zenoh", "bridge"],
                       help="also publish map and pose as ROS 2 messages in this key layout")
        g.add_argument("--ros2-domain", type=int, default=0, metavar="N", help="ROS_DOMAIN_ID for --ros2 rmw_zenoh")
    parser.set_defaults(_zenoh_role=role)


def session_config(args: argparse.Namespace) -> zenoh.Config:
    """The :class:`zenoh.Config` that the flags of :func:`add_zenoh_arguments` describe."""
    return zenoh_config(
        args.zenoh_listen, args.zenoh_connect, args.zenoh_config, args.zenoh_mode, getattr(args, "_zenoh_role", HUB)
    )


def run_publisher(session: zenoh.Session, args: argparse.Namespace, **options: Any) -> "RunPublisher":
    """The :class:`RunPublisher` that ``--run`` and ``--ros2`` (:func:`add_zenoh_arguments`) ask for."""
    ros2 = None
    if getattr(args, "ros2", None):
        from .ros2 import Ros2Publisher

        ros2 = Ros2Publisher(session, args.run, style=args.ros2, domain_id=args.ros2_domain)
    return RunPublisher(session, args.run, ros2=ros2, **options)


# ---------------------------------------------------------------- publishing a run


class RunPublisher:
    """Publishes one run's poses, keyframes, map deltas and status; serves map and trajectory.

    Every method returns at once: the payload is encoded here and sent by a background thread.
    When more than ``max_queue`` payloads wait, the oldest is dropped and counted in
    :attr:`dropped` (a listener detects a lost map delta by its version and re-fetches the map).
    The status is re-sent every ``heartbeat_s`` seconds and a liveliness token on the status key
    lives as long as the publisher.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str = DEFAULT_RUN,
        *,
        heartbeat_s: float = 1.0,
        max_queue: int = 256,
        ros2: "Ros2Publisher | None" = None,
    ):
        self.keys = Keys(run)
        self.epoch = secrets.randbits(63)
        self.map_version = 0
        self.dropped = 0
        self.sent = 0
        self._session = session
        self._heartbeat_s = heartbeat_s
        self._ros2 = ros2
        opts = dict(congestion_control=zenoh.CongestionControl.DROP, encoding=ENCODING)
        # every pose counts (the run ends by re-sending those the optimisation moved) and they are
        # small: BLOCK, which holds the sender thread only (behind a large map delta), never the caller
        self._pose_pub = session.declare_publisher(self.keys.pose, congestion_control=zenoh.CongestionControl.BLOCK,
                                                   encoding=ENCODING)
        self._delta_pub = session.declare_publisher(self.keys.map_delta, **opts)
        self._status_pub = session.declare_publisher(self.keys.status, **opts)
        self._token = session.liveliness().declare_token(self.keys.status)
        self._queryables: list[zenoh.Queryable] = []
        self._map_provider: MapProvider | None = None
        self._seq = collections.Counter()
        self._status = wire.Status()
        self._queue: collections.deque = collections.deque()
        self._max_queue = max_queue
        self._cv = threading.Condition()
        self._busy = False
        self._closing = False
        self._last_status = -math.inf
        self._thread = threading.Thread(target=self._send_loop, name=f"zenoh-pub-{run}", daemon=True)
        self._thread.start()

    # -- what the pipeline calls

    def pose(self, t_s: float, T_wc: np.ndarray, keyframe_id: int = -1, quality: float = math.nan) -> None:
        """The pose of one processed window (camera-to-world, at its centre-bin time)."""
        msg = wire.Pose(self._next("pose"), float(t_s), np.asarray(T_wc), int(keyframe_id), float(quality))
        self._enqueue(functools.partial(self._put, self._pose_pub, wire.encode(msg)))
        if self._ros2 is not None:
            self._enqueue(functools.partial(self._ros2.pose, float(t_s), np.array(T_wc, np.float64)))

    def keyframe(
        self, kf_id: int, t_s: float, T_wc: np.ndarray, K: np.ndarray, depth: np.ndarray, conf: np.ndarray
    ) -> None:
        """A new or re-optimized keyframe on ``keyframe/<id>``."""
        msg = wire.Keyframe(int(kf_id), float(t_s), np.asarray(T_wc), np.asarray(K), depth, conf)
        self._enqueue(functools.partial(self._put, self.keys.keyframe(int(kf_id)), wire.encode(msg)))

    def map_delta(
        self,
        ids: np.ndarray,
        points: np.ndarray,
        conf: np.ndarray,
        removed: np.ndarray | None = None,
        *,
        version: int | None = None,
    ) -> int:
        """Points added or moved (``ids`` (N,) u64, ``points`` (N,3), ``conf`` (N,)) and ids
        removed since the last delta; returns the new map version (``version`` or last + 1)."""
        version = self.map_version + 1 if version is None else int(version)
        removed = np.zeros(0, np.uint64) if removed is None else removed
        msg = wire.MapDelta(self.epoch, version, self.map_version, ids, points, conf, removed)
        self._enqueue(functools.partial(self._put, self._delta_pub, wire.encode(msg)))
        if self._ros2 is not None and self._map_provider is not None:
            self._enqueue(functools.partial(self._ros2.maybe_map, self._map_provider))
        self.map_version = version
        return version

    def status(self, values: dict[str, Any] | None = None, **fields: Any) -> None:
        """Counts, latency, realtime factor...: the fields of :class:`wire.Status`, others as extras."""
        status = wire.Status.from_dict({**(values or {}), **fields})
        with self._cv:
            self._status = status
        self._enqueue(self._send_status)

    def serve(self, map_provider: MapProvider | None = None, trajectory_provider: TrajectoryProvider | None = None) -> None:
        """Answer the ``map`` and ``trajectory`` queryables from the providers.

        ``map_provider()`` returns ``(version, ids, points, conf)`` of the whole map (the version
        the deltas reached); ``trajectory_provider()`` returns ``(N, 8)`` TUM rows. Both are
        called from zenoh's threads and must be thread-safe.
        """
        if map_provider is not None:
            self._map_provider = map_provider
            self._queryables.append(
                self._session.declare_queryable(
                    self.keys.map, lambda q: self._answer(q, self.keys.map, self._map_snapshot)
                )
            )
        if trajectory_provider is not None:
            self._queryables.append(
                self._session.declare_queryable(
                    self.keys.trajectory,
                    lambda q: self._answer(q, self.keys.trajectory, lambda: wire.Trajectory(trajectory_provider())),
                )
            )

    @property
    def has_subscribers(self) -> bool:
        """True when someone subscribes to the poses."""
        return bool(self._pose_pub.matching_status.matching)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every queued payload has been handed to zenoh; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    def pending(self) -> int:
        """Messages queued and not sent yet (a caller with many to send paces itself on it)."""
        with self._cv:
            return len(self._queue)

    def close(self, state: str = "finished", timeout: float = 5.0) -> None:
        """Send the final status (``state``: finished, failed or interrupted), flush, stop the
        sender, undeclare everything."""
        if state not in wire.RUN_STATES[1:]:
            raise ValueError(f"final state {state!r} is not one of {', '.join(wire.RUN_STATES[1:])}")
        if self._closing:
            return
        with self._cv:
            self._status = wire.Status.from_dict({**self._status.to_dict(), "state": state})
        self._enqueue(self._send_status)
        self.flush(timeout)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(timeout)
        for q in self._queryables:
            q.undeclare()
        for p in (self._pose_pub, self._delta_pub, self._status_pub):
            p.undeclare()
        self._token.undeclare()
        if self._ros2 is not None:
            self._ros2.close()

    def __enter__(self) -> "RunPublisher":
        return self

    def __exit__(self, exc_type: type | None, *_: object) -> None:
        if exc_type is None:
            self.close("finished")
        else:
            self.close("interrupted" if issubclass(exc_type, KeyboardInterrupt) else "failed")

    # -- internals

    def _next(self, kind: str) -> int:
        with self._cv:
            self._seq[kind] += 1
            return self._seq[kind]

    def _encode_status(self) -> bytes:
        with self._cv:
            self._seq["status"] += 1
            fields = {**self._status.to_dict(), "map_version": max(self._status.map_version, self.map_version)}
            return wire.encode(wire.Status.from_dict(fields, seq=self._seq["status"]))

    def _enqueue(self, send: Callable[[], Any]) -> None:
        with self._cv:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(send)
            self._cv.notify_all()

    def _send_status(self) -> None:
        self._put(self._status_pub, self._encode_status())
        self._last_status = time.monotonic()

    def _send_loop(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing, self._heartbeat_s)
                if self._closing and not self._queue:
                    return
                items = list(self._queue)
                self._queue.clear()
                self._busy = True
            for send in items:
                try:
                    send()
                except Exception:  # one bad payload (e.g. a ROS message) must not stop the sender
                    log.exception("publishing failed")
            if time.monotonic() - self._last_status >= self._heartbeat_s:
                self._send_status()
            with self._cv:
                self._busy = False
                self._cv.notify_all()

    def _put(self, target: Any, payload: bytes) -> None:
        try:
            if isinstance(target, str):
                self._session.put(
                    target, payload, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP
                )
            else:
                target.put(payload)
            self.sent += 1
        except zenoh.ZError as exc:  # the session is closing: nothing to deliver to
            log.debug("zenoh put failed: %s", exc)

    def _map_snapshot(self) -> wire.MapSnapshot:
        version, ids, points, conf = self._map_provider()
        return wire.MapSnapshot(self.epoch, int(version), ids, points, conf)

    @staticmethod
    def _answer(query: zenoh.Query, key: str, make: Callable[[], wire.Message]) -> None:
        # ``with``: the query is finalized on return even if something (a log record holding the
        # exception and so this frame) keeps the Python object alive; else the querier would wait.
        with query:
            try:
                payload = wire.encode(make())
            except Exception as exc:  # a provider failure must reach the querier, not kill zenoh's thread
                message = f"{type(exc).__name__}: {exc}"
                log.warning("queryable %s failed: %s", key, message)
                query.reply_err(message)
                return
            query.reply(key, payload, encoding=ENCODING)


def fetch(
    session: zenoh.Session, key: str, expect: type, timeout: float = 5.0, wait_s: float = 0.0
) -> Any | None:
    """Query ``key`` and decode the first good reply as ``expect``; None when nobody answers.

    Waits up to ``wait_s`` for a queryable to appear first (a session that has just connected
    learns the other side's queryables a moment later); ``timeout`` bounds the query itself.
    """
    deadline = time.monotonic() + wait_s
    querier = session.declare_querier(key, timeout=timeout)
    try:
        while not querier.matching_status.matching:
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)
        for reply in querier.get():
            if reply.ok is None:
                log.warning("%s answered an error: %s", key, reply.err.payload.to_string())
                continue
            try:
                return wire.decode(reply.ok.payload.to_bytes(), key, expect)
            except InputError as exc:
                log.warning("%s", exc)
        return None
    finally:
        querier.undeclare()


# ---------------------------------------------------------------- event packets


class EventPublisher:
    """Publishes :class:`Events` chunks as numbered packets on ``event3r/<run>/events``.

    The input of the pipeline should not lose packets, so this publisher uses
    ``CongestionControl.BLOCK`` (a subscriber only enqueues, so it does not hold the sender).
    """

    def __init__(self, session: zenoh.Session, run: str = DEFAULT_RUN, *, key: str | None = None):
        self.key = key or Keys(run).events
        self.seq = 0
        self._pub = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.BLOCK, encoding=ENCODING
        )

    def publish(self, events: Events, end_of_stream: bool = False) -> int:
        """Send one packet; returns its size in bytes."""
        self.seq += 1
        payload = wire.encode(wire.EventPacket(self.seq, events, end_of_stream))
        self._pub.put(payload)
        return len(payload)

    @property
    def has_subscribers(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for a subscriber; True if one is there."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.has_subscribers

    def close(self) -> None:
        self._pub.undeclare()


class EventSubscriber(EventQueue):
    """Receives event packets; malformed packets are counted and skipped, never raised.

    Valid packets wait in a queue of at most ``max_packets`` (the oldest is dropped when full,
    counted in ``overflow``); sequence gaps are counted in ``lost``. :meth:`get` returns the
    next :class:`Events`; :attr:`ended` is set when an end-of-stream packet arrives.
    """

    def __init__(
        self, session: zenoh.Session, run: str = DEFAULT_RUN, *, key: str | None = None, max_packets: int = 1024
    ):
        super().__init__(max_packets)
        self.key = key or Keys(run).events
        self.received = self.malformed = self.lost = self.events = 0
        self.last_error: str | None = None
        self.sensor_size: tuple[int, int] | None = None
        self._next_seq: int | None = None
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            packet = wire.decode(sample.payload.to_bytes(), str(sample.key_expr), wire.EventPacket)
        except InputError as exc:
            with self._cv:
                self.malformed += 1
                self.last_error = str(exc)
                count = self.malformed
            if count == 1 or count % 100 == 0:
                log.warning("skipped malformed event packet (%d so far): %s", count, exc)
            return
        with self._cv:
            self.received += 1
            self.events += len(packet.events)
            if self._next_seq is not None and packet.seq > self._next_seq:
                self.lost += packet.seq - self._next_seq
            self._next_seq = packet.seq + 1  # a lower seq means the publisher restarted
            self.sensor_size = packet.events.sensor_size
            if len(packet.events):
                self._put(packet.events)
            if packet.end_of_stream:
                self.ended.set()
            self._cv.notify_all()

    def stats(self) -> dict[str, int]:
        with self._cv:
            return dict(received=self.received, events=self.events, malformed=self.malformed,
                        lost=self.lost, overflow=self.overflow, queued=len(self._queue))

    def close(self) -> None:
        self._sub.undeclare()
