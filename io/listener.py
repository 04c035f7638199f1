"""The consumer side of a run: rebuild map and trajectory from zenoh, joining late if need be.

:class:`MapMirror` keeps a copy of the fused map in step with the map deltas and tells when a
delta does not follow on (a lost delta, a restarted publisher). :class:`RunListener` subscribes
to a run's keys, applies everything in one worker thread and, on a gap or on :meth:`sync`,
fetches the whole map (and trajectory) through the run's queryables.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from typing import Any

import numpy as np
import zenoh

from ..errors import InputError
from ..poses import tum_rows
from . import wire
from .transport import DEFAULT_RUN, Keys, fetch

log = logging.getLogger(__name__)


class Applied(enum.Enum):
    """What :meth:`MapMirror.apply` did with a delta."""

    APPLIED = "applied"
    OLD = "old"  # already contained in the mirror
    GAP = "gap"  # does not follow on: fetch the whole map


class MapMirror:
    """A fused map rebuilt from snapshots and deltas: ``ids`` (N,) u64, ``points`` (N,3), ``conf`` (N,)."""

    def __init__(self) -> None:
        self.reset(wire.MapSnapshot.empty())
        self.epoch: int | None = None

    def reset(self, snap: wire.MapSnapshot) -> None:
        self.epoch, self.version = snap.epoch, snap.version
        self.ids = np.array(snap.ids, np.uint64)
        self.points = np.array(snap.points, np.float32).reshape(-1, 3)
        self.conf = np.array(snap.conf, np.float32)

    def offer(self, snap: wire.MapSnapshot) -> bool:
        """Adopt a snapshot that is newer than the mirror (or from a new publisher epoch)."""
        if snap.epoch != self.epoch or snap.version >= self.version:
            self.reset(snap)
            return True
        return False

    def apply(self, delta: wire.MapDelta, force: bool = False) -> Applied:
        """Apply a delta that follows on; with ``force``, apply it even across a gap (best effort)."""
        fresh = self.epoch is None and self.version == 0 and delta.base_version == 0
        if not force and not fresh:
            if delta.epoch != self.epoch:
                return Applied.GAP
            if delta.version <= self.version:
                return Applied.OLD
            if delta.base_version != self.version:
                return Applied.GAP
        drop = np.concatenate([np.asarray(delta.ids, np.uint64), np.asarray(delta.removed, np.uint64)])
        keep = ~np.isin(self.ids, drop)
        self.ids = np.concatenate([self.ids[keep], delta.ids])
        self.points = np.concatenate([self.points[keep], delta.points])
        self.conf = np.concatenate([self.conf[keep], delta.conf])
        self.epoch, self.version = delta.epoch, delta.version
        return Applied.APPLIED

    def snapshot(self) -> wire.MapSnapshot:
        return wire.MapSnapshot(self.epoch or 0, self.version, self.ids.copy(), self.points.copy(), self.conf.copy())

    def __len__(self) -> int:
        return len(self.ids)


class RunListener:
    """Subscribes to a run and keeps its map, trajectory, keyframe poses and status.

    Subscriber callbacks only enqueue raw payloads; one worker thread decodes and applies them,
    so zenoh's threads are never held. Malformed payloads are counted and skipped. A map delta
    that does not follow on triggers a fetch of the whole map from ``event3r/<run>/map``, and so
    does a map version announced by a heartbeat that has not arrived by the next heartbeat (the
    last deltas were lost, or they were sent before this listener's subscription reached the
    run: no later delta would reveal the gap); a gap
    in the pose sequence (or poses before any trajectory came) triggers a fetch of
    ``event3r/<run>/trajectory``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str = DEFAULT_RUN,
        *,
        fetch_timeout_s: float = 5.0,
        refetch_interval_s: float = 1.0,
        max_inbox: int = 10000,
    ):
        self.keys = Keys(run)
        self.mirror = MapMirror()
        self.status: wire.Status | None = None
        self.alive = False
        self.seen_alive = False
        self.counts = dict.fromkeys(
            ("poses", "keyframes", "deltas", "statuses", "malformed", "map_gaps", "pose_gaps",
             "map_fetches", "trajectory_fetches", "inbox_overflow"), 0)
        self.keyframes: dict[int, tuple[float, np.ndarray]] = {}
        self._trajectory: dict[float, np.ndarray] = {}
        self._session = session
        self._fetch_timeout = fetch_timeout_s
        self._refetch_interval = refetch_interval_s
        self._last_fetch = {"map": -np.inf, "trajectory": -np.inf}
        self._next_pose: int | None = None
        self._have_trajectory = False
        self._lock = threading.Lock()
        self._inbox: queue.Queue = queue.Queue(max_inbox)
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._worker = threading.Thread(target=self._work, name=f"zenoh-listen-{run}", daemon=True)
        self._worker.start()
        self._subs = [
            session.declare_subscriber(self.keys.pose, lambda s: self._push("pose", s)),
            session.declare_subscriber(self.keys.keyframe("*"), lambda s: self._push("keyframe", s)),
            session.declare_subscriber(self.keys.map_delta, lambda s: self._push("delta", s)),
            session.declare_subscriber(self.keys.status, lambda s: self._push("status", s)),
            session.liveliness().declare_subscriber(self.keys.status, self._on_liveliness, history=True),
        ]

    # -- queries from the owner

    def sync(self, timeout: float = 5.0) -> bool:
        """Fetch the whole map and trajectory now (joining late), waiting up to ``timeout`` for
        the run's queryables to appear; True if the map came."""
        done = threading.Event()
        result: dict[str, bool] = {}
        self._inbox.put(("sync", (done, result, timeout)))
        done.wait(2 * timeout + 2 * self._fetch_timeout)
        return result.get("map", False)

    def map(self) -> wire.MapSnapshot:
        with self._lock:
            return self.mirror.snapshot()

    def trajectory(self) -> np.ndarray:
        """``(N, 8)`` TUM rows sorted by time."""
        with self._lock:
            rows = list(self._trajectory.values())
        return np.array(sorted(rows, key=lambda r: r[0]), np.float64).reshape(-1, 8)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {**self.counts, "map_points": len(self.mirror), "map_version": self.mirror.version,
                    "trajectory": len(self._trajectory), "alive": self.alive}

    @property
    def finished(self) -> bool:
        """The run said it ended (its status: finished, failed or interrupted), or its liveliness
        token went away after it was seen."""
        st = self.status
        return (st is not None and st.state != "running") or (self.seen_alive and not self.alive)

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until everything received so far has been applied."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._idle.clear()
            if self._inbox.unfinished_tasks == 0:
                return True
            self._idle.wait(0.05)
        return False

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._stop.set()
        self._worker.join(5.0)

    def __enter__(self) -> "RunListener":
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    # -- internals

    def _push(self, kind: str, sample: zenoh.Sample) -> None:
        try:
            self._inbox.put_nowait((kind, (str(sample.key_expr), sample.payload.to_bytes())))
        except queue.Full:
            with self._lock:
                self.counts["inbox_overflow"] += 1

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.alive = alive
            self.seen_alive |= alive

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                kind, item = self._inbox.get(timeout=0.1)
            except queue.Empty:
                self._idle.set()
                continue
            try:
                if kind == "sync":
                    done, result, wait_s = item
                    result["map"] = self._fetch("map", wait_s=wait_s)
                    result["trajectory"] = self._fetch("trajectory", wait_s=wait_s)
                    done.set()
                else:
                    self._handle(kind, *item)
            except InputError as exc:
                with self._lock:
                    self.counts["malformed"] += 1
                log.warning("skipped malformed payload: %s", exc)
            finally:
                self._inbox.task_done()
                if self._inbox.unfinished_tasks == 0:
                    self._idle.set()

    def _handle(self, kind: str, key: str, data: bytes) -> None:
        if kind == "pose":
            pose = wire.decode(data, key, wire.Pose)
            gap = self._next_pose is not None and pose.seq > self._next_pose
            self._next_pose = pose.seq + 1
            with self._lock:
                self._trajectory[pose.t_s] = tum_rows(np.array([pose.t_s]), pose.T_wc)[0]
                self.counts["poses"] += 1
                self.counts["pose_gaps"] += gap
            if gap or not self._have_trajectory:
                self._fetch("trajectory", rate_limited=True)
        elif kind == "keyframe":
            kf = wire.decode(data, key, wire.Keyframe)
            with self._lock:
                self.keyframes[kf.id] = (kf.t_s, np.array(kf.T_wc))
                self.counts["keyframes"] += 1
        elif kind == "delta":
            self._handle_delta(wire.decode(data, key, wire.MapDelta))
        elif kind == "status":
            status = wire.decode(data, key, wire.Status)
            with self._lock:
                announced = self.status.map_version if self.status is not None else 0
                self.status = status
                self.counts["statuses"] += 1
                lost_tail = self.mirror.version < announced
                self.counts["map_gaps"] += lost_tail
            if lost_tail:
                self._fetch("map", rate_limited=True)

    def _handle_delta(self, delta: wire.MapDelta) -> None:
        with self._lock:
            self.counts["deltas"] += 1
            outcome = self.mirror.apply(delta)
            if outcome is Applied.GAP:
                self.counts["map_gaps"] += 1
        if outcome is not Applied.GAP:
            return
        self._fetch("map", rate_limited=True)
        with self._lock:
            if self.mirror.apply(delta) is Applied.GAP:
                self.mirror.apply(delta, force=True)  # no usable snapshot: best effort

    def _fetch(self, what: str, rate_limited: bool = False, wait_s: float = 0.0) -> bool:
        """Get the whole ``map`` or ``trajectory`` from the run's queryable and take it in."""
        if not self._may_fetch(what, rate_limited):
            return False
        key, expect = (self.keys.map, wire.MapSnapshot) if what == "map" else (self.keys.trajectory, wire.Trajectory)
        msg = fetch(self._session, key, expect, self._fetch_timeout, wait_s)
        with self._lock:
            self.counts[f"{what}_fetches"] += 1
            if isinstance(msg, wire.MapSnapshot):
                self.mirror.offer(msg)
            elif msg is not None:
                self._trajectory.update((float(r[0]), r.copy()) for r in msg.rows)
                self._have_trajectory = True
        return msg is not None

    def _may_fetch(self, what: str, rate_limited: bool) -> bool:
        now = time.monotonic()
        if rate_limited and now - self._last_fetch[what] < self._refetch_interval:
            return False
        self._last_fetch[what] = now
        return True
