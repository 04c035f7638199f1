"""Zenoh transport costs on loopback, as ratios to references measured in the same run.

- the pipeline's side: time inside ``RunPublisher.pose`` / ``.keyframe`` (346x260 depth + conf)
  with no subscriber, with a listener, and with a subscriber that sleeps 10 ms per sample,
  against the bare ``wire.encode`` of the same messages;
- pose latency publisher -> listener;
- the listener's side: applying a 5k-point delta to a 500k-point map, and a late join that
  fetches the whole 500k-point map through the queryable.

Run: ``.venv/bin/python bench/transport.py`` (about 20 s). Medians of repeated runs.
"""

from __future__ import annotations

import socket
import statistics
import time

import numpy as np

from event3r_stream.io import wire
from event3r_stream.io.listener import MapMirror, RunListener
from event3r_stream.io.transport import RunPublisher, open_session, zenoh_config

H, W = 260, 346
REPEATS = 5


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def per_call_us(call, n: int, after=None) -> float:
    """Median over REPEATS of the mean time of ``call(i)`` (``after()`` runs untimed after each)."""
    runs = []
    for _ in range(REPEATS):
        spent = 0.0
        for i in range(n):
            start = time.perf_counter()
            call(i)
            spent += time.perf_counter() - start
            if after is not None:
                after()
        runs.append(spent / n * 1e6)
    return statistics.median(runs)


def main() -> None:
    rng = np.random.default_rng(0)
    depth = rng.random((H, W), np.float32)
    K, T = np.eye(3), np.eye(4)
    endpoint = free_endpoint()
    hub = open_session(zenoh_config(listen=[endpoint]))
    client = open_session(zenoh_config(connect=[endpoint]))

    held: list[bytes] = []  # keep the last payload alive, as the publisher's queue does

    def encode(msg: wire.Message) -> None:
        held[:] = [wire.encode(msg)]

    ref_pose = per_call_us(lambda i: encode(wire.Pose(i, 0.05 * i, T)), 500)
    ref_kf = per_call_us(lambda i: encode(wire.Keyframe(i, 0.05 * i, T, K, depth, depth)), 40)
    print(f"reference: wire.encode pose {ref_pose:.1f} us, keyframe {H}x{W} {ref_kf:.0f} us")
    print(f"{'RunPublisher call':<34}{'pose us':>9}{'x enc':>7}{'keyframe us':>13}{'x enc':>7}")

    def row(label: str, pub: RunPublisher) -> None:
        pose = per_call_us(lambda i: pub.pose(0.05 * i, T), 500)
        kf = per_call_us(lambda i: pub.keyframe(i, 0.05 * i, T, K, depth, depth), 40, after=pub.flush)
        print(f"{label:<34}{pose:>9.1f}{pose / ref_pose:>7.2f}{kf:>13.0f}{kf / ref_kf:>7.2f}")

    pub = RunPublisher(hub, "bench", max_queue=4096)
    row("no subscriber", pub)
    listener = RunListener(client, "bench")
    deadline = time.monotonic() + 5
    while not pub.has_subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    row("a listener", pub)
    pub.flush()
    listener.wait_idle()
    latencies = []
    for i in range(50):
        before = listener.counts["poses"]
        start = time.perf_counter()
        pub.pose(100.0 + i, T)
        while listener.counts["poses"] == before and time.perf_counter() - start < 1:
            time.sleep(0.0002)
        latencies.append((time.perf_counter() - start) * 1e3)
    latency = (f"pose latency publisher -> listener: median {statistics.median(latencies):.2f} ms, "
               f"max {max(latencies):.2f} ms")
    slow = client.declare_subscriber("event3r/bench/**", lambda s: time.sleep(0.01))
    row("+ a subscriber sleeping 10 ms", pub)
    slow.undeclare()
    pub.flush()
    print(latency)

    listener.close()
    pub.close()

    n_map, n_delta = 500_000, 5_000
    ids = np.arange(n_map, dtype=np.uint64)
    pts = rng.normal(size=(n_map, 3)).astype(np.float32)
    conf = np.ones(n_map, np.float32)
    mirror = MapMirror()
    mirror.reset(wire.MapSnapshot(1, 1, ids, pts, conf))

    def apply(i: int) -> None:
        new = np.arange(n_map + i * n_delta, n_map + (i + 1) * n_delta, dtype=np.uint64)
        delta = wire.MapDelta(1, mirror.version + 1, mirror.version, new, pts[:n_delta], conf[:n_delta], ids[i:i + 10])
        mirror.apply(delta)

    ref_copy = per_call_us(lambda i: pts.copy(), 5)
    apply_us = per_call_us(apply, 5)
    print(f"listener applies a {n_delta}-point delta to a {n_map}-point map: {apply_us / 1e3:.1f} ms "
          f"({apply_us / ref_copy:.1f}x copying the map's points)")

    big = RunPublisher(hub, "big")
    big.serve(lambda: (1, ids, pts, conf), lambda: np.zeros((0, 8)))
    joins = []
    for _ in range(3):
        with RunListener(client, "big") as late:
            start = time.perf_counter()
            assert late.sync(5)
            joins.append(time.perf_counter() - start)
    encode_ms = per_call_us(lambda i: wire.encode(wire.MapSnapshot(1, 1, ids, pts, conf)), 3) / 1e3
    join_ms = statistics.median(joins) * 1e3
    print(f"late join fetching a {n_map}-point map ({n_map * 20 / 1e6:.0f} MB): {join_ms:.0f} ms "
          f"({join_ms / encode_ms:.1f}x encoding it)")
    big.close()
    client.close()
    hub.close()


if __name__ == "__main__":
    main()
