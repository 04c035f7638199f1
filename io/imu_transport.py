"""IMU samples on ``event3r/<run>/imu``: the publisher beside the events and the subscriber that queues them.

:class:`ImuPublisher` sends :class:`~event3r_stream.imu.ImuSamples` as numbered
:class:`~.wire.ImuPacket` payloads (``CongestionControl.BLOCK``, like the events: the input
should not lose samples). ``publish-events`` sends each packet just before the event packet of
the same time span, so a subscriber has a window's IMU by the time its events are complete.

:class:`ImuSubscriber` queues what arrives (malformed packets counted and skipped, sequence gaps
counted in ``lost``) and hands samples out in time order with :meth:`ImuSubscriber.until`: every
sample with ``t < t_us`` not handed out before (the interface of
:class:`event3r_stream.runner.ImuInput`). A sample older than what was already handed out
comes too late to be used: it is counted in ``late`` and dropped.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import zenoh

from ..errors import InputError
from ..imu import ImuSamples
from . import wire
from .transport import DEFAULT_RUN, ENCODING, Keys

log = logging.getLogger(__name__)

MAX_QUEUED_SAMPLES = 600_000  # ten minutes at 1 kHz; past it the oldest are dropped (``overflow``)


class ImuPublisher:
    """Publishes IMU samples as numbered packets on ``event3r/<run>/imu`` (or ``key``)."""

    def __init__(self, session: zenoh.Session, run: str = DEFAULT_RUN, *, key: str | None = None,
                 T_cam_imu: np.ndarray | None = None):
        self.key = key or Keys(run).imu
        self.seq = 0
        self.T_cam_imu = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
        self._pub = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                              encoding=ENCODING)

    def publish(self, samples: ImuSamples) -> int:
        """Send one packet (nothing for no samples); returns its size in bytes."""
        if not len(samples):
            return 0
        self.seq += 1
        payload = wire.encode(wire.ImuPacket(self.seq, samples, self.T_cam_imu))
        self._pub.put(payload)
        return len(payload)

    def close(self) -> None:
        self._pub.undeclare()


class ImuSubscriber:
    """Queues IMU packets and hands their samples out in time order (:meth:`until`).

    ``offset_us`` is added to every stamp received (a correction the publisher did not apply);
    :attr:`T_cam_imu` is the extrinsic of the latest packet (identity before any).
    """

    def __init__(self, session: zenoh.Session, run: str = DEFAULT_RUN, *, key: str | None = None,
                 offset_us: int = 0, max_samples: int = MAX_QUEUED_SAMPLES):
        self.key = key or Keys(run).imu
        self.offset_us = int(offset_us)
        self.received = self.malformed = self.lost = self.samples = self.late = self.overflow = 0
        self.last_error: str | None = None
        self.T_cam_imu = np.eye(4)
        self.first = threading.Event()  # set when the first good packet arrives
        self._parts: list[ImuSamples] = []
        self._queued = 0
        self._given_until: int | None = None
        self._next_seq: int | None = None
        self._max = max_samples
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            packet = wire.decode(sample.payload.to_bytes(), str(sample.key_expr), wire.ImuPacket)
        except InputError as exc:
            with self._lock:
                self.malformed += 1
                self.last_error = str(exc)
                count = self.malformed
            if count == 1 or count % 100 == 0:
                log.warning("skipped malformed IMU packet (%d so far): %s", count, exc)
            return
        samples = packet.samples.shifted(self.offset_us) if self.offset_us else packet.samples
        with self._lock:
            self.received += 1
            self.samples += len(samples)
            if self._next_seq is not None and packet.seq > self._next_seq:
                self.lost += packet.seq - self._next_seq
            self._next_seq = packet.seq + 1
            self.T_cam_imu = packet.T_cam_imu
            if self._given_until is not None:
                keep = samples.t >= self._given_until
                self.late += int((~keep).sum())
                samples = samples[keep]
            if self._parts and len(samples) and samples.t[0] <= self._parts[-1].t[-1]:
                keep = samples.t > self._parts[-1].t[-1]  # a restarted or overlapping publisher
                self.late += int((~keep).sum())
                samples = samples[keep]
            if len(samples):
                self._parts.append(samples)
                self._queued += len(samples)
            while self._queued > self._max:
                drop = self._parts.pop(0)
                self._queued -= len(drop)
                self.overflow += len(drop)
        self.first.set()

    def until(self, t_us: int) -> ImuSamples:
        """Every queued sample with ``t < t_us`` not handed out before, in time order."""
        with self._lock:
            out, rest = [], []
            for part in self._parts:
                if part.t[0] >= t_us:
                    rest.append(part)
                    continue
                i = int(np.searchsorted(part.t, t_us, side="left"))
                out.append(part[:i])
                if i < len(part):
                    rest.append(part[i:])
            self._parts = rest
            taken = ImuSamples.concat(out)
            self._queued -= len(taken)
            self._given_until = t_us if self._given_until is None else max(self._given_until, t_us)
            return taken

    def stats(self) -> dict[str, int]:
        with self._lock:
            return dict(received=self.received, samples=self.samples, malformed=self.malformed, lost=self.lost,
                        late=self.late, overflow=self.overflow, queued=self._queued)

    def close(self) -> None:
        self._sub.undeclare()
