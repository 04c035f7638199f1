"""Real zenoh sessions on loopback for tests: a free port per test, multicast scouting off.

Never the default port 7447 (other test runs may use it at the same time). Import the fixtures
into a test module (``from zenoh_loopback import hub_and_client  # noqa: F401``).
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Callable, Iterator

import numpy as np
import pytest
import zenoh

from event3r_stream.io.transport import open_session, zenoh_config


def free_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` with a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_until(condition: Callable[[], object], timeout: float = 5.0, step: float = 0.01) -> bool:
    """Poll ``condition`` until it is true or ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return bool(condition())


def wait_subscribed(session: zenoh.Session, *keys: str, timeout: float = 5.0) -> bool:
    """Wait until every key has a subscriber, seen from ``session`` through a probe publisher each.

    A listener declares its subscribers one by one, so its pose subscriber reaching the
    publisher says nothing yet of its keyframe or map-delta ones.
    """
    probes = [session.declare_publisher(key) for key in keys]
    try:
        return wait_until(lambda: all(p.matching_status.matching for p in probes), timeout)
    finally:
        for probe in probes:
            probe.undeclare()


def connect(endpoint: str) -> zenoh.Session:
    """A client session connected to ``endpoint`` (waits until the link is up)."""
    session = open_session(zenoh_config(connect=[endpoint]))
    assert wait_until(lambda: list(session.info.peers_zid())), f"no peer at {endpoint}"
    return session


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture
def hub(endpoint: str) -> Iterator[zenoh.Session]:
    """A session listening on this test's endpoint (the role of run/live/demo)."""
    session = open_session(zenoh_config(listen=[endpoint]))
    yield session
    session.close()


@pytest.fixture
def client(hub: zenoh.Session, endpoint: str) -> Iterator[zenoh.Session]:
    """A session connected to the hub (the role of listen/publish-events)."""
    session = connect(endpoint)
    yield session
    session.close()


class MapStore:
    """The publisher side's map in tests: random points added, moved and removed, versioned."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.points: dict[int, tuple[np.ndarray, float]] = {}
        self.version = 0
        self.lock = threading.Lock()
        self._next_id = 0

    def change(self, add: int = 20, move: int = 5, remove: int = 3):
        """Apply a random change; returns the delta ``(ids, points, conf, removed)``."""
        old = list(self.points)
        moved = [int(i) for i in self.rng.permutation(old)[:move]]
        removed = [int(i) for i in self.rng.permutation([i for i in old if i not in moved])[:remove]]
        new = list(range(self._next_id, self._next_id + add))
        self._next_id += add
        for i in removed:
            del self.points[i]
        ids = np.array(moved + new, np.uint64)
        pts = self.rng.normal(size=(len(ids), 3)).astype(np.float32)
        conf = self.rng.uniform(1, 5, len(ids)).astype(np.float32)
        for i, p, c in zip(ids, pts, conf):
            self.points[int(i)] = (p, float(c))
        return ids, pts, conf, np.array(removed, np.uint64)

    def provider(self):
        """What ``RunPublisher.serve(map_provider=...)`` wants: ``(version, ids, points, conf)``."""
        with self.lock:
            ids = np.array(sorted(self.points), np.uint64)
            pts = np.array([self.points[int(i)][0] for i in ids], np.float32).reshape(-1, 3)
            conf = np.array([self.points[int(i)][1] for i in ids], np.float32)
            return self.version, ids, pts, conf

    def assert_same(self, snap) -> None:
        """``snap`` (a MapSnapshot) holds exactly this map."""
        version, ids, pts, conf = self.provider()
        order = np.argsort(snap.ids)
        np.testing.assert_array_equal(snap.ids[order], ids)
        np.testing.assert_array_equal(snap.points[order], pts)
        np.testing.assert_array_equal(snap.conf[order], conf)
        assert snap.version == version


def publish_changes(pub, store: MapStore, n: int, **sizes) -> None:
    """``n`` random map changes published as deltas through ``pub`` (a RunPublisher)."""
    for _ in range(n):
        with store.lock:
            ids, pts, conf, removed = store.change(**sizes)
            store.version = pub.map_delta(ids, pts, conf, removed)
