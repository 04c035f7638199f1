"""The zenoh transport on real loopback sessions: late joining, resuming, not blocking, bad packets."""

import argparse
import json
import socket
import threading
import time

import numpy as np
import pytest

from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.io import transport, wire
from event3r_stream.io.listener import Applied, MapMirror, RunListener
from event3r_stream.io.transport import EventPublisher, EventSubscriber, Keys, RunPublisher
from zenoh_loopback import (  # noqa: F401
    MapStore,
    client,
    connect,
    endpoint,
    hub,
    publish_changes,
    wait_subscribed,
    wait_until,
)


def _rows(n: int) -> np.ndarray:
    rows = np.zeros((n, 8))
    rows[:, 0] = 0.025 + 0.05 * np.arange(n)
    rows[:, 1] = np.arange(n)
    rows[:, 7] = 1.0
    return rows


@pytest.fixture
def served(hub):
    """A run publisher on the hub serving a MapStore and a trajectory."""
    store = MapStore(seed=1)
    rows = _rows(30)
    pub = RunPublisher(hub, "served", heartbeat_s=0.1)
    pub.serve(store.provider, lambda: rows)
    yield pub, store, rows
    pub.close()


# ---------------------------------------------------------------- session configuration


def test_default_sessions_are_loopback_peers_without_scouting():
    hub_conf = transport.zenoh_config()
    assert hub_conf.get_json("mode") == '"peer"'
    assert hub_conf.get_json("scouting/multicast/enabled") == "false"
    assert hub_conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    client_conf = transport.zenoh_config(role=transport.CLIENT)
    assert client_conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert client_conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    assert json.loads(client_conf.get_json("connect/retry"))["period_max_ms"] == 1000  # joins a run within 1 s


def test_flags_choose_endpoints_and_config_file(tmp_path):
    parser = argparse.ArgumentParser()
    transport.add_zenoh_arguments(parser)
    args = parser.parse_args(["--zenoh-connect", "tcp/10.0.0.2:7447", "--zenoh-connect", "tcp/10.0.0.3:7447"])
    conf = transport.session_config(args)
    assert conf.get_json("connect/endpoints") == '["tcp/10.0.0.2:7447","tcp/10.0.0.3:7447"]'
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    assert args.run == "default" and args.ros2 is None

    file = tmp_path / "z.json5"
    file.write_text('{ mode: "client", // a router setup\n connect: { endpoints: ["tcp/10.1.1.1:7447"] } }')
    conf = transport.session_config(parser.parse_args(["--zenoh-config", str(file)]))
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("connect/endpoints") == '["tcp/10.1.1.1:7447"]'

    file.write_text("{ mode: ")
    with pytest.raises(InputError, match=r"z.json5: not a valid zenoh JSON5 config"):
        transport.session_config(parser.parse_args(["--zenoh-config", str(file)]))
    with pytest.raises(InputError, match=r"--zenoh-listen: .* is not valid"):
        transport.zenoh_config(listen=["not an endpoint"])
    with pytest.raises(InputError, match=r"--run: run name 'a/b' may hold only"):
        Keys("a/b")


def test_busy_endpoint_is_a_one_line_error(hub, endpoint):
    with pytest.raises(InputError, match=r"zenoh: cannot open a session: .*in use.*pass --zenoh-listen") as info:
        transport.open_session(transport.zenoh_config(listen=[endpoint]))
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------- map, trajectory, status


def test_late_subscriber_gets_the_whole_map_through_the_queryable(served, hub, client):
    pub, store, rows = served
    publish_changes(pub, store, 20)  # nobody listens yet: these deltas reach no one
    assert pub.flush()
    with RunListener(client, "served") as listener:
        assert listener.sync(timeout=5)
        store.assert_same(listener.map())
        np.testing.assert_array_equal(listener.trajectory(), rows)
        assert wait_subscribed(hub, Keys("served").map_delta)
        publish_changes(pub, store, 3)
        assert wait_until(lambda: listener.stats()["map_version"] == store.version)
        store.assert_same(listener.map())
        assert listener.counts["map_gaps"] == 0 and listener.counts["map_fetches"] == 1


def test_listener_that_missed_the_last_deltas_catches_up_from_the_heartbeat(served, client):
    pub, store, _ = served
    publish_changes(pub, store, 4)  # before anyone listens, and no later delta reveals the gap
    assert pub.flush()
    with RunListener(client, "served", refetch_interval_s=0.1) as listener:
        assert wait_until(lambda: listener.stats()["map_version"] == store.version)
        store.assert_same(listener.map())
        assert listener.counts["map_gaps"] >= 1 and listener.counts["map_fetches"] >= 1


class TcpRelay:
    """A TCP forwarder between a zenoh client and the hub whose link the test can cut and restore."""

    def __init__(self, target: str):
        self.target = ("127.0.0.1", int(target.rsplit(":", 1)[1]))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._sockets: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self.restore()

    def restore(self) -> None:
        self._server = socket.create_server(("127.0.0.1", self.port), reuse_port=False)
        self._open = True
        self._start(self._accept, self._server)

    def cut(self) -> None:
        self._open = False
        for s in [self._server, *self._sockets]:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        self._sockets.clear()
        for t in self._threads:
            t.join(2)
        self._threads.clear()

    def _start(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, daemon=True)
        t.start()
        self._threads.append(t)

    def _accept(self, server: socket.socket) -> None:
        while self._open:
            try:
                inside, _ = server.accept()
                outside = socket.create_connection(self.target)
            except OSError:
                return
            self._sockets += [inside, outside]
            self._start(self._pump, inside, outside)
            self._start(self._pump, outside, inside)

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(1 << 16):
                dst.sendall(data)
        except OSError:
            pass


@pytest.mark.slow
def test_subscriber_whose_link_drops_resumes_when_it_returns(served, endpoint):
    pub, store, _ = served
    relay = TcpRelay(endpoint)
    session = connect(relay.endpoint)
    try:
        with RunListener(session, "served", refetch_interval_s=0.1) as listener:
            assert wait_until(lambda: pub.has_subscribers)
            publish_changes(pub, store, 5)
            assert wait_until(lambda: listener.stats()["map_version"] == store.version)

            relay.cut()
            assert wait_until(lambda: not pub.has_subscribers)
            publish_changes(pub, store, 5)  # lost for the listener
            relay.restore()

            def caught_up() -> bool:
                publish_changes(pub, store, 1, add=2, move=1, remove=1)
                time.sleep(0.1)
                return listener.stats()["map_version"] == store.version

            assert wait_until(caught_up, timeout=20, step=0.05), (listener.stats(), store.version)
            assert listener.wait_idle()
            store.assert_same(listener.map())
            assert listener.counts["map_gaps"] >= 1 and listener.counts["map_fetches"] >= 1
    finally:
        session.close()
        relay.cut()


def test_gap_without_queryable_is_applied_best_effort():
    mirror = MapMirror()
    store = MapStore()
    deltas = []
    for version in (1, 2, 3):
        ids, pts, conf, removed = store.change()
        deltas.append(wire.MapDelta(7, version, version - 1, ids, pts, conf, removed))
    assert mirror.apply(deltas[0]) is Applied.APPLIED
    assert mirror.apply(deltas[0]) is Applied.OLD
    assert mirror.apply(deltas[2]) is Applied.GAP
    assert mirror.apply(deltas[1]) is Applied.APPLIED and mirror.apply(deltas[2]) is Applied.APPLIED
    store.version = 3
    store.assert_same(mirror.snapshot())
    d = deltas[0]
    restarted = wire.MapDelta(8, 1, 0, d.ids, d.points, d.conf, d.removed)
    assert mirror.apply(restarted) is Applied.GAP  # a new publisher epoch: fetch its map


def test_heartbeat_and_liveliness_show_the_run_state(hub, client):
    with RunListener(client, "hb") as listener:
        pub = RunPublisher(hub, "hb", heartbeat_s=0.05)
        pub.status(events=500, windows=9, realtime_factor=1.5, device="cpu")
        assert wait_until(lambda: listener.alive and listener.counts["statuses"] >= 5)  # repeated unasked
        assert listener.status.events == 500 and listener.status.extra == {"device": "cpu"}
        assert not listener.finished
        pub.close()
        assert wait_until(lambda: listener.finished and not listener.alive)
        assert listener.status.state == "finished" and listener.status.windows == 9


@pytest.mark.parametrize("state", ["interrupted", "failed"])
def test_final_status_tells_how_the_run_ended(hub, client, state):
    with RunListener(client, "end") as listener:
        pub = RunPublisher(hub, "end", heartbeat_s=0.05)
        pub.status(windows=4)
        assert wait_until(lambda: listener.alive and listener.status is not None)
        pub.close(state)
        assert wait_until(lambda: listener.finished and not listener.alive)
        assert listener.status.state == state and listener.status.windows == 4
        assert listener.counts["malformed"] == 0
    pub = RunPublisher(hub, "end2")
    with pytest.raises(ValueError, match=r"final state 'running' is not one of finished, failed, interrupted"):
        pub.close("running")
    pub.close()


def test_publisher_left_by_an_exception_says_interrupted_or_failed(hub, client):
    with RunListener(client, "exc") as listener:
        for exc, state in ((KeyboardInterrupt, "interrupted"), (RuntimeError, "failed")):
            with pytest.raises(exc), RunPublisher(hub, "exc", heartbeat_s=0.05) as pub:
                pub.status(windows=1)
                assert wait_until(lambda: listener.status is not None and listener.alive)
                raise exc
            assert wait_until(lambda: listener.status.state == state), state
            listener.status = None


def test_failing_provider_answers_an_error_not_a_crash(hub, client, caplog):
    pub = RunPublisher(hub, "bad")

    def broken():
        raise RuntimeError("map is being rebuilt")

    pub.serve(map_provider=broken)
    assert transport.fetch(client, Keys("bad").map, wire.MapSnapshot, timeout=5, wait_s=5) is None
    assert "event3r/bad/map answered an error: RuntimeError: map is being rebuilt" in caplog.text
    assert transport.fetch(client, Keys("bad").trajectory, wire.Trajectory, timeout=0.2) is None  # not served
    pub.close()


def test_keyframes_and_poses_reach_the_listener(hub, client):
    rng = np.random.default_rng(0)
    with RunListener(client, "kf") as listener, RunPublisher(hub, "kf") as pub:
        assert wait_subscribed(hub, Keys("kf").pose, Keys("kf").keyframe(0))
        T = np.eye(4)
        T[:3, 3] = [1, 2, 3]
        for i in range(4):
            pub.pose(0.025 + 0.05 * i, T, keyframe_id=0, quality=0.9)
        pub.keyframe(0, 0.025, T, np.eye(3), rng.random((26, 34), np.float32), np.ones((26, 34), np.float32))
        assert wait_until(lambda: listener.counts["poses"] == 4 and listener.counts["keyframes"] == 1)
        rows = listener.trajectory()
        np.testing.assert_allclose(rows[:, 0], 0.025 + 0.05 * np.arange(4))
        np.testing.assert_allclose(rows[:, 1:4], [[1, 2, 3]] * 4)
        np.testing.assert_allclose(rows[:, 4:], [[0, 0, 0, 1]] * 4)
        np.testing.assert_array_equal(listener.keyframes[0][1], T)


# ---------------------------------------------------------------- never blocking


def test_publishing_never_waits_for_a_slow_subscriber(hub, client):
    pub = RunPublisher(hub, "slow", max_queue=16)
    release = threading.Event()
    sub = client.declare_subscriber(Keys("slow").pose, lambda s: release.wait(30))  # stuck until released
    assert wait_until(lambda: pub.has_subscribers)
    sent = threading.Event()

    def publish() -> None:
        for i in range(60):
            pub.pose(i * 0.05, np.eye(4), 0, 1.0)
        sent.set()

    threading.Thread(target=publish, daemon=True).start()
    try:
        assert sent.wait(10), "publishing waited for a subscriber that takes no message"
    finally:
        release.set()
    sub.undeclare()
    pub.close(timeout=1)


# ---------------------------------------------------------------- event packets


def _events(n: int, t0: int, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    return Events.from_arrays(rng.integers(0, 64, n), rng.integers(0, 48, n), t0 + np.arange(n),
                              rng.choice([-1, 1], n), 64, 48)


def test_malformed_event_packets_are_counted_and_skipped(hub, client):
    sub = EventSubscriber(hub, "ev")
    pub = EventPublisher(client, "ev")
    assert pub.wait_for_subscriber(5)
    key = Keys("ev").events
    good = [_events(100, 0, 1), _events(50, 1000, 2)]
    pub.publish(good[0])
    client.put(key, b"not a packet at all")
    client.put(key, wire.encode(wire.EventPacket(99, good[0]))[:-7])  # truncated
    bad = wire.encode(wire.EventPacket(99, good[0]))
    client.put(key, bad[:40] + np.arange(100, 0, -1, dtype="<i8").tobytes() + bad[840:])  # unsorted times
    client.put(key, wire.encode(wire.Pose(1, 0.0, np.eye(4))))  # a message of the wrong type
    pub.publish(good[1])
    assert wait_until(lambda: sub.received == 2 and sub.malformed == 4)
    for expected in good:
        got = sub.get(timeout=1)
        np.testing.assert_array_equal(got.t, expected.t)
        np.testing.assert_array_equal(got.x, expected.x)
    assert sub.lost == 0 and "EVENTS" in sub.last_error
    sub.close()
    pub.close()


def test_event_gaps_overflow_and_end_of_stream_are_reported(hub, client):
    sub = EventSubscriber(hub, "eos", max_packets=3)
    pub = EventPublisher(client, "eos")
    assert pub.wait_for_subscriber(5)
    for i in range(4):
        pub.publish(_events(10, 100 * i))
    pub.seq += 2  # two packets lost on the way
    for i in range(4, 8):
        pub.publish(_events(10, 100 * i))
    pub.publish(Events.empty(64, 48), end_of_stream=True)
    assert sub.ended.wait(5)
    assert sub.stats() == dict(received=9, events=80, malformed=0, lost=2, overflow=5, queued=3)
    assert [int(e.t[0]) for e in sub] == [500, 600, 700]  # the newest three; iteration stops at the end
    sub.close()
    pub.close()
