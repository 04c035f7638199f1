"""The zenoh CLI commands: ``listen`` (late join, files, Ctrl-C) and ``publish-events`` (replay)."""

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from event3r_stream import cli
from event3r_stream.camera import Camera
from event3r_stream.commands.publish_events import packets_of
from event3r_stream.events import Events
from event3r_stream.io import outputs
from event3r_stream.io.project_h5 import write_project_h5
from event3r_stream.io.transport import EventSubscriber, RunPublisher, open_session, zenoh_config
from event3r_stream.poses import tum_rows
from zenoh_loopback import MapStore, endpoint, hub, publish_changes, wait_until  # noqa: F401


class Run:
    """A run's publishing side: map changes and poses, served for late joiners."""

    def __init__(self, session, name: str):
        self.store = MapStore(seed=4)
        self.rows: list[np.ndarray] = []
        self.pub = RunPublisher(session, name, heartbeat_s=0.1)
        self.pub.serve(self.store.provider, lambda: np.array(self.rows).reshape(-1, 8))

    def step(self, n: int) -> None:
        for _ in range(n):
            t = 0.025 + 0.05 * len(self.rows)
            T = np.eye(4)
            T[:3, 3] = [t, 2 * t, 0.0]
            self.rows.append(tum_rows(np.array([t]), T)[0])
            self.pub.pose(t, T)
            publish_changes(self.pub, self.store, 1)

    def assert_files(self, out) -> None:
        points, conf = outputs.read_map(out / outputs.MAP)
        _, _, pts, c = self.store.provider()
        order, expected = np.lexsort(points.T), np.lexsort(pts.T)
        np.testing.assert_array_equal(points[order], pts[expected])
        np.testing.assert_array_equal(conf[order], c[expected])
        rows = outputs.read_trajectory(out / outputs.TRAJECTORY)
        np.testing.assert_allclose(rows, np.array(self.rows), atol=1e-6)


def test_listen_joins_late_and_writes_map_and_trajectory(tmp_path, hub, endpoint, capsys):
    run = Run(hub, "late")
    run.step(10)  # before anyone listens
    out = tmp_path / "out"
    result = {}
    argv = ["listen", "--run", "late", "--out", str(out), "--zenoh-connect", endpoint, "--until-finished",
            "--save-every", "0.2"]
    listener = threading.Thread(target=lambda: result.setdefault("rc", cli.main(argv)))
    listener.start()
    assert wait_until(lambda: run.pub.has_subscribers)
    time.sleep(0.3)  # the listener's join query is answered before it follows the stream
    run.step(5)
    assert run.pub.flush()
    time.sleep(0.3)
    run.pub.close()
    listener.join(20)
    assert result["rc"] == 0
    run.assert_files(out)
    printed = capsys.readouterr().out
    assert "joined run 'late': map of" in printed and "15 poses" in printed


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_listen_leaves_valid_files(tmp_path, hub, endpoint, sig):
    run = Run(hub, "stop")
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "event3r_stream", "listen", "--run", "stop", "--out", str(out),
         "--zenoh-connect", endpoint, "--save-every", "1000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert wait_until(lambda: run.pub.has_subscribers, timeout=60)
        run.step(8)
        assert run.pub.flush()
        time.sleep(1.0)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
        run.pub.close()
    assert proc.returncode == 128 + sig, stderr  # 130 for SIGINT, 143 for SIGTERM, as shells expect
    assert stderr.strip() == "event3r-stream listen: interrupted"  # the progress bar is off without a terminal
    assert "stopping" in stdout and "(8 poses)" in stdout
    run.assert_files(out)


def test_listen_started_before_the_run_reports_its_interrupted_end_and_keeps_its_files(tmp_path, endpoint, capsys):
    out = tmp_path / "out"
    result = {}
    argv = ["listen", "--run", "cut", "--out", str(out), "--zenoh-connect", endpoint, "--until-finished"]
    listener = threading.Thread(target=lambda: result.setdefault("rc", cli.main(argv)))
    listener.start()
    time.sleep(1.5)  # nobody listens there yet: listen retries (every second at most)
    session = open_session(zenoh_config(listen=[endpoint]))
    run = Run(session, "cut")
    assert wait_until(lambda: run.pub.has_subscribers, timeout=5)
    time.sleep(0.3)
    run.step(6)
    run.pub.status(windows=6)
    assert run.pub.flush()
    time.sleep(0.3)
    run.pub.close("interrupted")  # what a run stopped by Ctrl-C or SIGTERM sends last
    listener.join(20)
    session.close()
    assert result["rc"] == 0  # listen itself was not interrupted
    run.assert_files(out)
    assert "run 'cut' ended: interrupted (6 windows)" in capsys.readouterr().out


def _recording(tmp_path, n: int = 6000, span_us: int = 300_000):
    rng = np.random.default_rng(5)
    t = np.sort(rng.integers(1_000_000, 1_000_000 + span_us, n))
    events = Events.from_arrays(rng.integers(0, 64, n), rng.integers(0, 48, n), t, rng.choice([-1, 1], n), 64, 48)
    path = write_project_h5(tmp_path / "rec.h5", events, Camera.pinhole(50, 50, 32, 24, 64, 48))
    return path, events


def test_publish_events_replays_a_recording_in_real_time(tmp_path, hub, endpoint, capsys):
    path, events = _recording(tmp_path)
    sub = EventSubscriber(hub, "replay", max_packets=10_000)
    start = time.monotonic()
    rc = cli.main(["publish-events", str(path), "--run", "replay", "--zenoh-connect", endpoint,
                   "--speed", "3", "--packet-ms", "10"])
    wall = time.monotonic() - start
    assert rc == 0
    assert sub.ended.wait(5)
    got = Events.concatenate(list(sub))
    for f in "xytp":
        np.testing.assert_array_equal(getattr(got, f), getattr(events, f))
    st = sub.stats()
    assert st["lost"] == 0 and st["malformed"] == 0 and st["overflow"] == 0
    assert st["received"] >= 29  # ~30 packets of 10 ms, plus the end-of-stream one
    assert wall >= 0.9 * 0.3 / 3, f"0.3 s of events at 3x speed took only {wall:.3f} s"
    assert "published 6000 events" in capsys.readouterr().out
    sub.close()


def test_packets_cover_time_windows_exactly():
    rng = np.random.default_rng(2)
    t = np.sort(np.concatenate([rng.integers(0, 30_000, 400), rng.integers(75_000, 80_000, 300)]))
    events = Events.from_arrays(np.zeros(700), np.zeros(700), t, np.ones(700), 4, 4)
    chunks = [events[0:123], events[123:124], events[124:500], events[500:]]
    packets = list(packets_of(chunks, 0, 10_000, max_events=100))
    assert [len(p) for _, p in packets] and max(len(p) for _, p in packets) <= 100
    for end, p in packets:
        assert end % 10_000 == 0 and np.all((p.t >= end - 10_000) & (p.t < end))
    np.testing.assert_array_equal(np.concatenate([p.t for _, p in packets]), t)
    assert sorted({end for end, _ in packets}) == [10_000, 20_000, 30_000, 80_000]  # quiet windows skipped


def test_publish_events_bad_input_is_one_line(tmp_path, capsys):
    assert cli.main(["publish-events", str(tmp_path / "missing.h5")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("missing.h5: no such file or folder") and "\n" not in err
    path, _ = _recording(tmp_path, n=10)
    assert cli.main(["publish-events", str(path), "--speed", "-1"]) == 2
    assert "--speed: -1.0 is not a speed" in capsys.readouterr().err
