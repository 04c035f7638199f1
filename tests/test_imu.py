"""IMU samples: validation, slicing, the simulated IMU against analytic motion, the project HDF5 group."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from event3r_stream.camera import Camera
from event3r_stream.errors import InputError
from event3r_stream.imu import GRAVITY, GRAVITY_W, ImuCalibration, ImuNoise, ImuSamples
from event3r_stream.io.project_h5 import ProjectH5Recording, write_project_h5
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.imu import simulate_imu, true_motion
from event3r_stream.sim.motion import look_at, make_trajectory
from event3r_stream.sim.sequence import simulate_file
from tests.conftest import random_events


def _rest(n: int = 100, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n, dtype=np.int64) * 1000
    acc = np.tile([0.1, -0.2, GRAVITY], (n, 1)) * scale
    gyro = np.zeros((n, 3)) + 0.01
    return t, acc, gyro


def test_checked_accepts_and_converts():
    t, acc, gyro = _rest()
    s = ImuSamples.checked(t.astype(np.float64), acc.astype(np.float32), gyro, "x.txt")
    assert s.t.dtype == np.int64 and s.acc.dtype == np.float64 and len(s) == 100
    assert s.rate_hz == pytest.approx(1000.0)


@pytest.mark.parametrize("case, message, where", [
    ("nan", "not finite", "sample 7"),
    ("unsorted", "not increasing", "sample 5"),
    ("repeated", "repeated", "sample 5"),
    ("columns", "2 columns, expected 3", None),
    ("g", "reads in g", "sample 0 to sample 99"),
    ("swapped", "look swapped", "sample 0 to sample 99"),
])
def test_checked_rejects(case, message, where):
    t, acc, gyro = _rest()
    if case == "nan":
        gyro[7, 1] = np.nan
    elif case == "unsorted":
        t[5] = t[3]-1
    elif case == "repeated":
        t[5] = t[4]
    elif case == "columns":
        acc = acc[:, :2]
    elif case == "g":
        acc = acc / GRAVITY
    elif case == "swapped":
        acc, gyro = gyro, acc
    with pytest.raises(InputError) as err:
        ImuSamples.checked(t, acc, gyro, "imu.txt")
    text = str(err.value)
    assert text.startswith("imu.txt: ") and message in text and "\n" not in text
    assert err.value.where == where


def test_window_shift_concat():
    s = ImuSamples.checked(*_rest(), source="a")
    w = s.window(10_000, 20_000)
    assert w.t[0] == 10_000 and w.t[-1] == 19_000 and len(w) == 10
    assert len(s.window(200_000, 300_000)) == 0
    moved = s.shifted(-500)
    assert moved.t[0] == -500 and np.array_equal(moved.acc, s.acc)
    joined = ImuSamples.concat([s.window(0, 50_000), ImuSamples.empty(), s.window(50_000, 10**9)])
    assert np.array_equal(joined.t, s.t) and np.array_equal(joined.gyro, s.gyro)
    assert len(ImuSamples.concat([])) == 0


class _Circle:
    """Analytic motion: a circle of radius r at yaw rate w, the camera looking along the tangent."""

    duration = 2.0

    def __init__(self, r: float = 1.5, w: float = 0.8):
        self.r, self.w = r, w
        self.R0 = look_at(np.array([[0.0, 1.0, 0.0]]))[0]  # at angle 0 the tangent is +y

    def progress(self, t):
        return np.asarray(t) / self.duration

    def progress_rate(self, t):
        return np.full(len(t), 1 / self.duration), np.zeros(len(t))

    def poses_at(self, s, t, extrapolate=False):
        a = self.w * np.asarray(s) * self.duration
        out = np.zeros((len(a), 4, 4))
        out[:, :3, :3] = Rotation.from_euler("z", a[:, None]).as_matrix() @ self.R0
        out[:, :3, 3] = np.stack([self.r * np.cos(a), self.r * np.sin(a), np.full(len(a), 1.2)], axis=1)
        out[:, 3, 3] = 1
        return out


def test_true_motion_matches_a_circle():
    c = _Circle()
    t = np.linspace(0, 2, 50)
    force, rate = true_motion(c, t)
    R = c.poses_at(c.progress(t), t)[:, :3, :3]
    a_w = -c.w**2 * c.poses_at(c.progress(t), t)[:, :3, 3] * [1, 1, 0]
    expected_force = np.einsum("nji,nj->ni", R, a_w - GRAVITY_W)
    np.testing.assert_allclose(force, expected_force, atol=1e-5)
    np.testing.assert_allclose(rate, np.tile(c.R0.T @ [0, 0, c.w], (50, 1)), atol=1e-7)


@pytest.mark.parametrize("shake", [0.0, 1.0])
def test_imu_integrates_back_to_the_trajectory_through_pauses(shake):
    rng = np.random.default_rng(3)
    box = (np.array([0.0, 0, 1]), np.array([4.0, 4, 2]))
    traj = make_trajectory("handheld", rng, box, (np.array([5.0, 0, 0]), np.array([8.0, 4, 2])), 2.0,
                           shake=shake, pauses=1)
    t = np.arange(0, 20001) * 1e-4  # integrate at 10 kHz: the integration's own error stays small
    force, rate = true_motion(traj, t)
    P = traj.poses(t)
    a_w = np.einsum("nij,nj->ni", P[:, :3, :3], force) + GRAVITY_W
    R, dt = P[0, :3, :3], 1e-4
    h = 1e-6  # the initial velocity along (path, time)
    ds = traj.progress_rate(np.array([0.0]))[0]
    v = (traj.poses_at(h * ds, np.array([h]), True)[0, :3, 3] - traj.poses_at(-h * ds, np.array([-h]), True)[0, :3, 3]) / (2 * h)
    p = P[0, :3, 3].copy()
    for k in range(len(t) - 1):
        R = R @ Rotation.from_rotvec((rate[k] + rate[k + 1]) / 2 * dt).as_matrix()
        p = p + v * dt + (2 * a_w[k] + a_w[k + 1]) / 6 * dt**2
        v = v + (a_w[k] + a_w[k + 1]) / 2 * dt
    path = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum()
    assert path > 0.5
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(P[-1, :3, :3].T @ R).as_rotvec())) < 0.01
    assert np.linalg.norm(p - P[-1, :3, 3]) < 2e-3 * path
    paused = (traj.progress_rate(t)[0] == 0)
    assert paused.sum() > 100
    if not shake:  # at rest the accelerometer reads gravity, the gyro nothing
        np.testing.assert_allclose(np.linalg.norm(force[paused], axis=1), GRAVITY, atol=1e-4)
        np.testing.assert_allclose(rate[paused], 0, atol=1e-6)


def test_simulated_noise_follows_the_model():
    traj = make_trajectory("slider", np.random.default_rng(1), (np.zeros(3), np.ones(3)),
                           (np.full(3, 2.0), np.full(3, 3.0)), 20.0)
    noise = ImuNoise()
    samples, bias = simulate_imu(traj, noise, seed=5)
    assert len(samples) == 20001 and samples.t[1] - samples.t[0] == 1000
    force, rate = true_motion(traj, samples.t * 1e-6)
    white = np.concatenate([samples.acc - force, samples.gyro - rate], axis=1) - bias
    dt = 1 / noise.rate_hz
    expected = np.repeat([noise.accelerometer_noise_density, noise.gyroscope_noise_density], 3) / np.sqrt(dt)
    np.testing.assert_allclose(white.std(axis=0), expected, rtol=0.03)
    steps = np.diff(bias, axis=0).std(axis=0)
    walk = np.repeat([noise.accelerometer_random_walk, noise.gyroscope_random_walk], 3) * np.sqrt(dt)
    np.testing.assert_allclose(steps, walk, rtol=0.03)
    again, _ = simulate_imu(traj, noise, seed=5)
    other, _ = simulate_imu(traj, noise, seed=6)
    assert np.array_equal(again.acc, samples.acc) and not np.array_equal(other.acc, samples.acc)
    loud, loud_bias = simulate_imu(traj, noise.scaled(10.0), seed=5)
    np.testing.assert_allclose((loud.gyro - rate - loud_bias[:, 3:]).std(axis=0), 10 * expected[3:], rtol=0.03)


def test_project_h5_imu_round_trip(tmp_path):
    events = random_events(1000)
    cam = Camera(np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), 64, 48)
    samples = ImuSamples.checked(*_rest(), source="a")
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.02, -0.03]
    path = write_project_h5(tmp_path / "r.h5", events, cam, imu=samples,
                            imu_calibration=ImuCalibration(T, time_offset_us=250))
    with ProjectH5Recording(path) as rec:
        assert rec.imu_calibration.time_offset_us == 250
        np.testing.assert_array_equal(rec.imu_calibration.T_cam_imu, T)
        np.testing.assert_array_equal(rec.imu_raw().t, samples.t)
        np.testing.assert_array_equal(rec.imu().t, samples.t + 250)
        np.testing.assert_allclose(rec.imu().acc, samples.acc, rtol=1e-6)
    plain = write_project_h5(tmp_path / "plain.h5", events, cam)
    with ProjectH5Recording(plain) as rec:
        assert rec.imu() is None and rec.imu_calibration.is_default


def test_simulated_file_carries_imu_and_the_same_events(tmp_path):
    spec = lookup("demo", duration=0.1, sensor=(96, 72))
    with_imu = simulate_file(spec, tmp_path / "imu.h5", progress=False)
    without = simulate_file(spec, tmp_path / "plain.h5", progress=False, imu=None)
    assert with_imu["imu_samples"] == 101 and without["imu_samples"] == 0
    with ProjectH5Recording(tmp_path / "imu.h5") as a, ProjectH5Recording(tmp_path / "plain.h5") as b:
        ea, eb = next(a.chunks()), next(b.chunks())
        assert len(ea) > 1000 and all(np.array_equal(getattr(ea, f), getattr(eb, f)) for f in "xytp")
        imu = a.imu()
        assert len(imu) == 101 and imu.t[0] == 0 and imu.t[-1] == 100_000
        assert a.groundtruth.imu_bias.shape == (101, 6) and "imu_bias" in a.groundtruth.kinds
        assert a.imu_calibration.is_default and b.imu() is None


def test_validation_set_rewrites_files_without_imu(tmp_path):
    from event3r_stream.commands.simulate import _has_imu

    events, cam = random_events(100), Camera(np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), 64, 48)
    old = write_project_h5(tmp_path / "old.h5", events, cam)
    new = write_project_h5(tmp_path / "new.h5", events, cam, imu=ImuSamples.checked(*_rest(), source="a"))
    (tmp_path / "broken.h5").write_bytes(b"not hdf5")
    assert _has_imu(new) and not _has_imu(old) and not _has_imu(tmp_path / "broken.h5")
    assert not _has_imu(tmp_path / "missing.h5")
