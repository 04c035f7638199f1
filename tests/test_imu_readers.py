"""IMU from every reader (ECD, MVSEC, TUM-VIE, AEDAT4), through info and convert, and bad IMU input at the CLI."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from conftest import random_events

from event3r_stream.cli import main
from event3r_stream.imu import GRAVITY, ImuCalibration
from event3r_stream.io import open_recording

N_IMU = 200


def _motion(n: int = N_IMU) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1 kHz samples: t (us), acc near gravity (m/s^2), gyro (rad/s), all distinct."""
    k = np.arange(n)
    t = 100_000 + 1000 * k
    acc = np.stack([0.3 * np.sin(k / 9), 0.2 * np.cos(k / 7), GRAVITY + 0.1 * np.sin(k / 5)], axis=1)
    gyro = np.stack([0.01 * k / n, -0.02 * np.sin(k / 11), 0.5 * np.cos(k / 13)], axis=1)
    return t, acc, gyro


def write_ecd(folder, imu_lines: list[str] | None = None):
    ev = random_events(3000, 240, 180)
    (folder / "events.txt").write_text("".join(f"{t * 1e-6:.6f} {x} {y} {int(p > 0)}\n"
                                               for t, x, y, p in zip(ev.t, ev.x, ev.y, ev.p)))
    if imu_lines is None:
        t, acc, gyro = _motion()
        imu_lines = [f"{ti * 1e-6:.6f} " + " ".join(f"{v:.9f}" for v in (*a, *g)) for ti, a, g in zip(t, acc, gyro)]
    (folder / "imu.txt").write_text("\n".join(imu_lines) + "\n")
    return folder


def test_ecd_imu_txt(tmp_path):
    t, acc, gyro = _motion()
    with open_recording(write_ecd(tmp_path)) as rec:
        imu = rec.imu()
        assert rec.imu_calibration.is_default
    np.testing.assert_array_equal(imu.t, t)
    np.testing.assert_allclose(imu.acc, acc, atol=1e-8)
    np.testing.assert_allclose(imu.gyro, gyro, atol=1e-8)


def test_mvsec_imu(tmp_path):
    ev = random_events(2000, 346, 260)
    t, acc, gyro = _motion()
    data = tmp_path / "indoor_flying1_data.hdf5"
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = np.column_stack([ev.x, ev.y, 1.5e9 + ev.t * 1e-6, ev.p]).astype(np.float64)
        f["davis/left/imu"] = np.concatenate([acc, gyro], axis=1)
        f["davis/left/imu_ts"] = 1.5e9 + t * 1e-6
    with open_recording(data) as rec:
        imu = rec.imu()
        first_event = rec.time_range()[0]
    assert first_event == 1_500_000_000_000_000 + int(ev.t[0])  # the same clock as the events
    np.testing.assert_array_equal(imu.t, 1_500_000_000_000_000 + t)
    np.testing.assert_allclose(imu.acc, acc)
    np.testing.assert_allclose(imu.gyro, gyro)


def test_tumvie_imu_and_camera_imu_calibration(tmp_path):
    ev = random_events(2000, 1280, 720)
    path = tmp_path / "mocap-desk-events_left.h5"
    with h5py.File(path, "w") as f:
        for name in "xyt":
            f[f"events/{name}"] = getattr(ev, name)
        f["events/p"] = (ev.p > 0).astype(np.uint8)
    t, acc, gyro = _motion()
    rows = [f"{ti} " + " ".join(f"{v:.9f}" for v in (*g, *a)) + " 31.5" for ti, a, g in zip(t, acc, gyro)]
    (path.parent / "imu_data.txt").write_text("# timestamp [us] gx gy gz ax ay az temperature\n" + "\n".join(rows))
    intr = [{"camera_type": "pinhole", "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0}}] * 4
    pose = {"px": 0.05, "py": -0.01, "pz": 0.002, "qx": 0.0, "qy": 0.0, "qz": np.sin(np.pi / 4), "qw": np.cos(np.pi / 4)}
    other = {"px": 0, "py": 0, "pz": 0, "qx": 0, "qy": 0, "qz": 0, "qw": 1}
    (tmp_path / "camera-calibrationA.json").write_text(json.dumps({"value0": {
        "intrinsics": intr, "resolution": [[1280, 720]] * 4, "T_imu_cam": [other, other, pose, other],
        "cam_time_offset_ns": 2000}}))
    with open_recording(path) as rec:
        imu, cal = rec.imu(), rec.imu_calibration
    np.testing.assert_array_equal(imu.t, t - 2)  # Basalt: t_imu = t_cam + offset
    np.testing.assert_allclose(imu.acc, acc, atol=1e-8)
    np.testing.assert_allclose(imu.gyro, gyro, atol=1e-8)
    T_imu_cam = np.array([[0, -1, 0, 0.05], [1, 0, 0, -0.01], [0, 0, 1, 0.002], [0, 0, 0, 1]])
    np.testing.assert_allclose(cal.T_cam_imu @ T_imu_cam, np.eye(4), atol=1e-12)


def test_aedat4_imu_equals_dv_processing(real_data):
    dv = pytest.importorskip("dv_processing")
    path = real_data / "dvxplorer_320x240.aedat4"
    with open_recording(path) as rec:
        imu = rec.imu()
        t0, t1 = rec.time_range()
    reference = dv.io.MonoCameraRecording(str(path))
    samples = []
    while (batch := reference.getNextImuBatch()) is not None:
        samples.extend(batch)
    assert len(imu) == len(samples) == 475
    assert 800 < imu.rate_hz < 810 and 0.58 < imu.span_us * 1e-6 < 0.60
    assert t0 <= imu.t[0] and imu.t[-1] <= t1  # the events' time base
    np.testing.assert_array_equal(imu.t, [s.timestamp for s in samples])
    np.testing.assert_allclose(imu.acc, [s.getAccelerations() for s in samples], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(imu.gyro, [s.getAngularVelocities() for s in samples], rtol=1e-6, atol=1e-7)
    rest = np.linalg.norm(imu.gyro, axis=1) < 0.02
    assert rest.sum() > 50  # this sensor's real bias: 10.5-10.7 m/s^2 at rest, kept as it is
    assert 10.5 < np.median(np.linalg.norm(imu.acc[rest], axis=1)) < 10.7


def test_info_and_convert_carry_imu_and_the_flags(tmp_path, capsys):
    write_ecd(tmp_path)
    (tmp_path / "T.txt").write_text("0 -1 0 0.1\n1 0 0 0\n0 0 1 0\n0 0 0 1\n")
    out = tmp_path / "out.h5"
    assert main(["convert", str(tmp_path), str(out), "--quiet", "--imu-time-offset-us", "-300",
                 "--imu-extrinsic", str(tmp_path / "T.txt")]) == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    imu = json.loads(capsys.readouterr().out)["imu"]
    assert imu["samples"] == N_IMU and imu["rate_hz"] == pytest.approx(1000.0)
    assert imu["t_first_us"] == 100_000 - 300 and imu["time_offset_us"] == -300
    assert imu["T_cam_imu"][0] == [0, -1, 0, 0.1]
    with open_recording(out) as rec:
        assert rec.imu_raw().t[0] == 100_000  # the sensor's stamps, beside the offset
    assert main(["info", str(tmp_path)]) == 0
    assert "imu:          200 samples, 1000.0 Hz" in capsys.readouterr().out


def _bad(lines: list[str], case: str) -> list[str]:
    lines = list(lines)
    if case == "nan":
        lines[17] = lines[17].rsplit(" ", 1)[0] + " nan"
    elif case == "unsorted":
        lines[40], lines[41] = lines[41], lines[40]
    elif case == "columns":
        lines[9] = lines[9].rsplit(" ", 1)[0]
    elif case == "g":
        t, acc, gyro = _motion()
        lines = [f"{ti * 1e-6:.6f} " + " ".join(f"{v:.9f}" for v in (*a / GRAVITY, *g)) for ti, a, g in zip(t, acc, gyro)]
    return lines


@pytest.mark.parametrize("case, where, problem", [
    ("nan", "line 18", "IMU gyroscope is not finite"),
    ("unsorted", "line 42", "not increasing"),
    ("columns", "line 10", "expected 7 numbers"),
    ("g", "line 1 to line 200", "accelerometer reads in g"),
])
@pytest.mark.parametrize("command", ["info", "convert"])
def test_bad_imu_txt_is_one_line_and_exit_2(tmp_path, capsys, case, where, problem, command):
    t, acc, gyro = _motion()
    good = [f"{ti * 1e-6:.6f} " + " ".join(f"{v:.9f}" for v in (*a, *g)) for ti, a, g in zip(t, acc, gyro)]
    write_ecd(tmp_path, _bad(good, case))
    out = tmp_path / "o.h5"
    assert main([command, str(tmp_path)] + [str(out)] * (command == "convert")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    assert f"imu.txt: {where}: " in err[0] and problem in err[0]
    assert not out.exists()


def test_kalibr_camchain_gives_extrinsic_and_offset(tmp_path, capsys):
    write_ecd(tmp_path)
    (tmp_path / "camchain-imucam-indoor_flying.yaml").write_text(
        "cam0:\n  T_cam_imu:\n  - [0.0, -1.0, 0.0, 0.02]\n  - [1.0, 0.0, 0.0, 0.0]\n  - [0.0, 0.0, 1.0, -0.01]\n"
        "  - [0.0, 0.0, 0.0, 1.0]\n  timeshift_cam_imu: 0.0025\n")
    assert main(["info", str(tmp_path), "--json", "--imu-extrinsic",
                 str(tmp_path / "camchain-imucam-indoor_flying.yaml")]) == 0
    imu = json.loads(capsys.readouterr().out)["imu"]
    assert imu["time_offset_us"] == -2500 and imu["t_first_us"] == 100_000 - 2500  # t_imu = t_cam + shift
    assert imu["T_cam_imu"][0] == [0.0, -1.0, 0.0, 0.02]
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 2 0 0 0 0 1 0 0 0 0 1\n")
    assert main(["info", str(tmp_path), "--imu-extrinsic", str(tmp_path / "bad.txt")]) == 2
    assert "bad.txt: T_cam_imu is not a rigid transform" in capsys.readouterr().err


def test_sorted_in_memory_keeps_the_imu_and_its_calibration(tmp_path):
    write_ecd(tmp_path)
    t, acc, _ = _motion()
    with open_recording(tmp_path, sort=True) as rec:  # read whole and sorted: a MemoryRecording
        assert rec.format == "memory"
        rec.imu_calibration = ImuCalibration(time_offset_us=40)
        np.testing.assert_array_equal(rec.imu().t, t + 40)
        np.testing.assert_array_equal(rec.imu_raw().t, t)
        np.testing.assert_allclose(rec.imu().acc, acc, atol=1e-8)
