"""Real zenoh sessions on loopback for tests: a free port per test, multicast scouting off.

Never the default port 7447 (other test runs may use it at the same time). Import the fixtures
into a test module (``from zenoh_loopback import hub_and_client  # noqa: F401``).
"""

from __future__ import annotations

import socket
import time
from typing import Callable, Iterator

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
