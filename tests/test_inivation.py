"""iniVation sources through dv-processing (io/inivation.py): a DV network stream on loopback
(dv-processing's NetworkWriter in another process) into the source and into ``live`` end to end,
dv-processing's AEDAT4 reader against the project's on the real recording, and a connected camera
(skipped without one: it needs the USB hardware)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

dv = pytest.importorskip("dv_processing", reason="the camera extra (dv-processing) is not installed")

from conftest import random_events  # noqa: E402
from test_runner import checkpoint, sequence  # noqa: E402,F401 - module fixtures: a 0.8 s sequence, a random model
from zenoh_loopback import free_endpoint, wait_until  # noqa: E402

from event3r_stream.cli import main  # noqa: E402
from event3r_stream.errors import InputError  # noqa: E402
from event3r_stream.events import Events  # noqa: E402
from event3r_stream.io import open_recording, outputs  # noqa: E402
from event3r_stream.io.inivation import dv_calibration, open_camera, open_dv_stream, parse_stream_url  # noqa: E402
from event3r_stream.io.project_h5 import write_project_h5  # noqa: E402
from event3r_stream.camera import Camera  # noqa: E402

SERVER = Path(__file__).with_name("dv_stream_server.py")


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def serve(port: int, recording: Path, speed: float = 0.0) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, str(SERVER), str(port), str(recording), "--speed", str(speed)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "listening\n", proc.stderr.read()
    return proc


def test_dv_stream_source_gets_every_event_then_ends_with_the_server(tmp_path):
    ev = random_events(50_000, 320, 240, t0=5_000_000, span_us=300_000)
    path = write_project_h5(tmp_path / "s.h5", ev, Camera.default_for(320, 240))
    port = free_port()
    server = serve(port, path)
    source = open_dv_stream(f"tcp://127.0.0.1:{port}")
    try:
        assert source.sensor_size == (320, 240) and source.camera_name == "DVXplorer_test" and not source.has_imu
        got = Events.concatenate(list(source))  # iteration ends when the server has gone
    finally:
        source.close()
    assert server.wait(30) == 0 and server.stdout.read().strip() == "sent 50000"
    assert all(np.array_equal(getattr(got, f), getattr(ev, f)) for f in "xytp")
    assert source.stats()["received"] >= 3 and source.stats()["malformed"] == 0


def test_dv_stream_addresses_and_a_missing_server_are_one_line_errors():
    assert parse_stream_url("tcp://127.0.0.1:7777") == ("127.0.0.1", 7777)
    for bad in ("127.0.0.1:7777", "tcp://host", "udp://h:1", "tcp://h:99999"):
        with pytest.raises(InputError, match="is not tcp://HOST:PORT"):
            parse_stream_url(bad)
    with pytest.raises(InputError, match="cannot connect to the DV stream"):
        open_dv_stream(f"tcp://127.0.0.1:{free_port()}")


def test_dv_calibration_file_gives_the_camera(tmp_path):
    """A calibration written by dv-processing (as DV's calibration module saves it) read back."""
    cals = dv.camera.CalibrationSet()
    for name, fx in (("DVXplorer_DXA00093", 250.0), ("DAVIS346_00000499", 300.0)):
        cals.addCameraCalibration(dv.camera.calibrations.CameraCalibration(
            name, "left", True, (320, 240), (161.5, 119.0), (fx, fx + 1), [-0.1, 0.02, 0.001, 0.0005, 0.0],
            dv.camera.DistortionModel.RADIAL_TANGENTIAL, dv.kinematics.Transformationf(0, np.eye(4, dtype=np.float32)),
            None))
    path = tmp_path / "calibration.json"
    cals.writeToFile(str(path))
    cam = dv_calibration(path, "DVXplorer_DXA00093", (320, 240))
    np.testing.assert_allclose(cam.K, [[250, 0, 161.5], [0, 251, 119], [0, 0, 1]])
    np.testing.assert_allclose(cam.dist, [-0.1, 0.02, 0.001, 0.0005, 0.0], rtol=1e-6)
    assert cam.model == "radtan" and (cam.width, cam.height) == (320, 240)
    with pytest.raises(InputError, match="calibration is for 320x240, events come from 640x480"):
        dv_calibration(path, "DVXplorer_DXA00093", (640, 480))
    with pytest.raises(InputError, match="no calibration of DVS128_1 .it has DVXplorer_DXA00093, DAVIS346_00000499"):
        dv_calibration(path, "DVS128_1", (320, 240))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not a DV calibration file"):
        dv_calibration(tmp_path / "bad.json", "x", (320, 240))


def test_dv_processing_reads_the_real_aedat4_as_the_project_reader_does(real_data):
    path = real_data / "dvxplorer_320x240.aedat4"
    reader = dv.io.MonoCameraRecording(str(path))
    parts = []
    while (batch := reader.getNextEventBatch()) is not None:
        parts.append(batch.numpy())
    theirs = np.concatenate(parts)
    with open_recording(path) as rec:
        assert rec.sensor_size == tuple(reader.getEventResolution()) == (320, 240)
        ours = Events.concatenate(list(rec.chunks()))
    assert len(ours) == len(theirs) == 111_954
    assert np.array_equal(ours.t, theirs["timestamp"]) and np.array_equal(ours.x, theirs["x"])
    assert np.array_equal(ours.y, theirs["y"]) and np.array_equal(ours.p > 0, theirs["polarity"] > 0)


@pytest.mark.slow
def test_live_on_a_dv_stream_end_to_end(sequence, checkpoint, tmp_path):  # noqa: F811 - fixtures
    port = free_port()
    out = tmp_path / "live"
    server = serve(port, sequence, speed=1.0)
    argv = ["live", "--dv-stream", f"tcp://127.0.0.1:{port}", "--calibration", str(sequence), "--out", str(out),
            "--checkpoint", str(checkpoint), "--zenoh-listen", free_endpoint(), "--run", "dv", "--wait", "60"]
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    worker.start()
    worker.join(timeout=180)
    assert server.wait(30) == 0 and result["rc"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["live"] and not summary["interrupted"]
    # every window of the 0.8 s stream is reconstructed, dropped (counted) or skipped as partial
    assert summary["windows"] + summary["dropped_windows"] + summary["skipped_windows"] == 16
    assert summary["windows"] >= 5
    rows = outputs.read_trajectory(out / "trajectory.tum")
    assert len(rows) == summary["windows"]
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)


def test_without_a_camera_live_camera_is_a_one_line_error():
    if dv.io.camera.discover():
        pytest.skip("a camera is connected")
    with pytest.raises(InputError, match="no iniVation camera is connected"):
        open_camera()


def test_connected_camera():
    if not dv.io.camera.discover():
        pytest.skip("needs a connected iniVation camera (USB): `live --camera` cannot run without the hardware")
    source = open_camera()
    try:
        assert wait_until(lambda: source.stats()["events"] > 0, timeout=10)
        w, h = source.sensor_size
        first = source.get(1.0)
        assert first is not None and first.sensor_size == (w, h)
    finally:
        source.close()


def test_source_hands_out_a_readers_events_and_imu(real_data):
    """DvSource over dv-processing's reader of the real recording (the camera readers' interface,
    events and IMU): the events and IMU samples the project's own readers decode."""
    from event3r_stream.io.inivation import DvSource

    path = real_data / "dvxplorer_320x240.aedat4"
    source = DvSource(dv.io.MonoCameraRecording(str(path)), "recording")
    try:
        assert source.has_imu and source.sensor_size == (320, 240)
        got = Events.concatenate(list(source))
        imu = source.until(2**62)
    finally:
        source.close()
    with open_recording(path) as rec:
        ours, our_imu = Events.concatenate(list(rec.chunks())), rec.imu()
    assert all(np.array_equal(getattr(got, f), getattr(ours, f)) for f in "xytp")
    assert len(imu) == len(our_imu) == 475 and np.array_equal(imu.t, our_imu.t)
    np.testing.assert_allclose(imu.acc, our_imu.acc, rtol=1e-5)
    np.testing.assert_allclose(imu.gyro, our_imu.gyro, rtol=1e-5, atol=1e-7)
    assert len(source.until(2**62)) == 0  # each sample handed out once
