"""End to end: publish-events sends a simulated recording's IMU beside its events, live feeds it to the reconstruction."""

from __future__ import annotations

import json
import threading

import pytest
from test_runner import checkpoint, sequence  # noqa: F401 - module fixtures: a 0.8 s sequence with IMU, a random model
from zenoh_loopback import free_endpoint

from event3r_stream.cli import main
from event3r_stream.io import open_recording


@pytest.mark.slow
def test_live_reconstructs_with_the_imu_that_publish_events_sends(sequence, checkpoint, tmp_path, capsys):  # noqa: F811
    with open_recording(sequence) as rec:
        assert len(rec.imu()) == 801  # the simulator writes 1 kHz IMU by default
    endpoint, out = free_endpoint(), tmp_path / "live"
    argv = ["live", "--calibration", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint),
            "--zenoh-listen", endpoint, "--run", "vi", "--wait", "120"]
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    worker.start()
    assert main(["publish-events", str(sequence), "--run", "vi", "--zenoh-connect", endpoint, "--speed", "1",
                 "--wait-subscriber", "120"]) == 0
    worker.join(timeout=180)
    assert result["rc"] == 0
    printed = capsys.readouterr().out
    assert "IMU packets on event3r/vi/imu: using them" in printed
    assert "published 801 IMU samples" in printed and "0 malformed (skipped), 0 lost" in printed
    summary = json.loads((out / "summary.json").read_text())
    # the odometry got the samples up to the last window's end (0.75 s of the 0.8 s), dropped windows' too
    assert summary["frontend"]["odometry"]["inertial"]["samples"] >= 700
