"""Window positions smoothed with the IMU where the visual-inertial start never came (real gtsam
preintegration, the analytic motion of ``inertial_motion``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from event3r_stream.cli import main
from event3r_stream.evaluation import evaluate_run
from event3r_stream.imu import GRAVITY_W, ImuNoise, ImuSamples
from event3r_stream.mapping.inertial import Inertial, InertialConfig
from event3r_stream.io import open_recording
from event3r_stream.mapping.smoothing import WindowSteps, imu_step, smooth_positions
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.sequence import simulate_file

import frontend_scenes as fs
import inertial_motion as motion

BIAS = np.array([0.05, -0.03, 0.08, 0.0, 0.0, 0.0])
SCALE = 2.5  # metres per unit of the visual world
TIMES = np.arange(0.05, 3.0, 0.05)


def _inertial(samples: ImuSamples) -> Inertial:
    inertial = Inertial()
    inertial.add(samples)
    return inertial


def _visual(truth: np.ndarray, walk: float, seed: int = 0) -> np.ndarray:
    """The true positions in the visual world's unit, with a monocular map's drift: a random walk
    of ``walk`` metres a window."""
    rng = np.random.default_rng(seed)
    drift = np.cumsum(rng.normal(scale=walk, size=truth.shape), axis=0)
    return (truth + drift) / SCALE


def _steps(inertial: Inertial, times: np.ndarray) -> list:
    return [imu_step(inertial, a, b, np.zeros(3)) for a, b in zip(times[:-1], times[1:])]


def _error(positions: np.ndarray, truth: np.ndarray) -> float:
    T = np.tile(np.eye(4), (len(truth), 1, 1))
    E, G = T.copy(), T.copy()
    E[:, :3, 3], G[:, :3, 3] = positions, truth
    return fs.ate(G, E)["ate_rmse"]


def test_the_imu_gives_back_the_motion_that_the_visual_positions_drift_from():
    """A visual trajectory drifting 3 mm a window at random (in metres) and missing its positions
    for half a second (windows placed by rotation alone keep the last one): with the IMU's
    steps, the positions come within a third of the drift's error."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    truth = poses[:, :3, 3]
    visual = _visual(truth, 0.003)
    measured = np.ones(len(TIMES), bool)
    lost = (TIMES >= 1.2) & (TIMES < 1.7)
    measured[lost] = False
    visual[lost] = visual[np.flatnonzero(lost)[0] - 1]
    inertial = _inertial(motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=2))
    smoothed = smooth_positions(poses[:, :3, :3], visual, measured, _steps(inertial, TIMES), 0.01)
    assert smoothed is not None and smoothed.maps == {}
    before, after = _error(visual, truth), _error(smoothed.positions, truth)
    assert after < before / 3, (before, after)


def test_a_map_started_after_a_loss_keeps_its_own_scale_and_is_taken_onto_the_first():
    """The visual positions lose their map at 1.5 s: the windows after belong to a second map, 30 %
    larger in scale and started 5 cm off. One scale for both leaves the second map off; with a
    scale and an offset of its own, the positions come near the truth, and the similarity that
    takes the second map's world onto the first's is that of the truth (scale 1 / 1.3)."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    truth = poses[:, :3, 3]
    visual = _visual(truth, 0.0005)
    later = TIMES >= 1.5
    start = visual[np.flatnonzero(later)[0]]
    visual[later] = start + 1.3 * (visual[later] - start) + np.array([0.05, -0.02, 0.0]) / SCALE
    maps = np.where(later, 8, 0)
    inertial = _inertial(motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=2))
    R, measured, steps = poses[:, :3, :3], np.ones(len(TIMES), bool), _steps(inertial, TIMES)
    one = smooth_positions(R, visual, measured, steps, 0.01)
    two = smooth_positions(R, visual, measured, steps, 0.01, maps=maps)
    assert one is not None and two is not None and set(two.maps) == {8}
    assert _error(two.positions, truth) < 0.3 * _error(one.positions, truth), (_error(one.positions, truth),
                                                                              _error(two.positions, truth))
    assert two.maps[8].s == pytest.approx(1 / 1.3, rel=0.05)
    moved = two.maps[8].apply(visual[later])  # the second map in the first's world, as its windows now are
    assert np.max(np.linalg.norm(moved - two.positions[later], axis=1)) < 0.01


def test_a_map_whose_metric_scale_is_known_holds_the_world_unit():
    """The stream's end measured the metric scale on the second map (the world is in metres in its
    unit): that map takes the first one's place, its windows stay metric, and the first map, 2.5
    units to the metre, is taken onto it by the similarity of the truth (scale 2.5)."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    truth = poses[:, :3, 3]
    later = TIMES >= 1.5
    visual = _visual(truth, 0.0005)
    visual[later] = truth[later] + np.array([0.05, -0.02, 0.0])  # the second map: metric, started 5 cm off
    maps = np.where(later, 8, 0)
    inertial = _inertial(motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=2))
    R, measured, steps = poses[:, :3, :3], np.ones(len(TIMES), bool), _steps(inertial, TIMES)
    out = smooth_positions(R, visual, measured, steps, 0.01 / SCALE, maps=maps, metric=8)
    assert out is not None and set(out.maps) == {0}
    assert out.maps[0].s == pytest.approx(SCALE, rel=0.05)
    shift = out.positions[later] - truth[later]  # metric: the truth's shape, moved by the map's start
    assert np.max(np.linalg.norm(shift - shift.mean(axis=0), axis=1)) < 0.01
    moved = out.maps[0].apply(visual[~later])  # the first map in the second's world, as its windows now are
    assert np.max(np.linalg.norm(moved - out.positions[~later], axis=1)) < 0.02


def test_a_later_map_with_one_placed_window_is_left_to_the_imu():
    """A second map that placed one window before the stream ended cannot measure its scale: its
    window counts as not placed (the IMU carries it from the first map's last), the solve goes
    through, and that map is shifted to where its window went."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    truth = poses[:, :3, 3]
    visual = _visual(truth, 0.0005)
    maps = np.zeros(len(TIMES), np.int64)
    maps[-1] = 5
    wrong = visual.copy()
    wrong[-1] += 0.2  # a map's first window anywhere: it does not pull the others
    inertial = _inertial(motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=2))
    R, measured, steps = poses[:, :3, :3], np.ones(len(TIMES), bool), _steps(inertial, TIMES)
    out = smooth_positions(R, wrong, measured, steps, 0.01, maps=maps)
    alone = measured.copy()
    alone[-1] = False
    ref = smooth_positions(R, visual, alone, steps, 0.01)
    assert out is not None and set(out.maps) == {5} and out.maps[5].s == 1.0
    np.testing.assert_allclose(out.positions, ref.positions, atol=1e-9)
    np.testing.assert_allclose(out.maps[5].apply(wrong[-1]), out.positions[-1], atol=1e-9)


def test_a_camera_that_does_not_accelerate_is_smoothed_at_a_held_scale():
    """At constant velocity any scale explains the IMU (the street's slider): the stretch's scale is
    not measured, but its positions are the same at every scale held (a straight constant-speed
    line), so they are taken: a visual drift of 2 mm a window comes down to under 0.75 times its
    error (0.65 here)."""
    R = motion.BASE
    v = np.array([0.4, 0.1, 0.0])
    rate = 1000.0
    t = np.arange(0.0, 3.1, 1.0 / rate)
    rng = np.random.default_rng(0)
    noise = ImuNoise()
    white = rng.normal(size=(2, len(t), 3)) * np.sqrt(rate)  # white noise at the densities, sampled at rate
    acc = np.tile(R.T @ -GRAVITY_W, (len(t), 1)) + white[0] * noise.accelerometer_noise_density
    gyro = white[1] * noise.gyroscope_noise_density
    inertial = _inertial(ImuSamples(np.round(t * 1e6).astype(np.int64), acc, gyro))
    truth = TIMES[:, None] * v
    visual = _visual(truth, 0.002)
    rotations, measured, steps = np.tile(R, (len(TIMES), 1, 1)), np.ones(len(TIMES), bool), _steps(inertial, TIMES)
    out = smooth_positions(rotations, visual, measured, steps, 0.01)
    assert out is not None and out.maps == {}
    assert _error(out.positions, truth) < 0.75 * _error(visual, truth)
    never = InertialConfig(smooth_held_tolerance=0.0)
    assert smooth_positions(rotations, visual, measured, steps, 0.01, never) is None


def test_an_accelerating_camera_whose_scale_is_not_measured_keeps_its_positions():
    """Where the camera accelerates its positions depend on the scale: a stretch whose scale counts
    as not measured (here a gate on its standard error at a millionth) is not smoothed at a held
    one, its positions stay."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    visual = _visual(poses[:, :3, 3], 0.003)
    inertial = _inertial(motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=2))
    measured, steps = np.ones(len(TIMES), bool), _steps(inertial, TIMES)
    assert smooth_positions(poses[:, :3, :3], visual, measured, steps, 0.01) is not None
    strict = InertialConfig(smooth_max_scale_error=1e-6)
    assert smooth_positions(poses[:, :3, :3], visual, measured, steps, 0.01, strict) is None


def test_placed_windows_that_did_not_move_leave_the_scale_unmeasured():
    """Every placed window at the same visual position (a camera held still, or a map's unit
    collapsed): no scale to solve for, the positions stay, and nothing raises."""
    poses = np.stack([motion.pose(t) for t in TIMES])
    inertial = _inertial(motion.imu(3.1))
    still = np.zeros((len(TIMES), 3))
    assert smooth_positions(poses[:, :3, :3], still, np.ones(len(TIMES), bool), _steps(inertial, TIMES), 0.01) is None


def test_a_stretch_with_too_few_visual_positions_is_left_as_it_is():
    poses = np.stack([motion.pose(t) for t in TIMES])
    inertial = _inertial(motion.imu(3.1))
    measured = np.zeros(len(TIMES), bool)
    measured[:InertialConfig().smooth_min_windows - 1] = True
    out = smooth_positions(poses[:, :3, :3], poses[:, :3, 3] / SCALE, measured, _steps(inertial, TIMES), 0.01)
    assert out is None


def test_window_steps_solve_each_stretch_between_imu_gaps_alone():
    """A 0.3 s gap in the samples cuts the run in two stretches, each solved on its own; a window
    the steps never saw keeps its position."""
    samples = motion.imu(3.1, bias=BIAS, noise=ImuNoise(), seed=3)
    keep = (samples.t < 1_400_000) | (samples.t > 1_700_000)
    steps = WindowSteps(_inertial(ImuSamples(samples.t[keep], samples.acc[keep], samples.gyro[keep])))
    for t in TIMES:
        steps.add(float(t), True, np.zeros(3))
    assert [s is None for s in steps.steps].count(True) > 1  # the first window, and the gap's
    poses = np.stack([motion.pose(t) for t in TIMES])
    truth = poses[:, :3, 3]
    visual = _visual(truth, 0.003, seed=4)
    extra = np.array([3.5])  # a window after the last one added
    t_s = np.concatenate([TIMES, extra])
    R = np.concatenate([poses[:, :3, :3], motion.pose(3.5)[None, :3, :3]])
    centres = np.concatenate([visual, [[9.0, 9.0, 9.0]]])
    out = steps.smooth(t_s, R, centres, 0.01)
    inside = (TIMES > 1.42) & (TIMES < 1.72)  # no step reaches these from the window before
    np.testing.assert_array_equal(out[-1], centres[-1])
    np.testing.assert_array_equal(out[:-1][inside], visual[inside])
    assert steps.smoothed == len(TIMES) - inside.sum()
    for part in (TIMES < 1.42, TIMES > 1.72):
        assert _error(out[:-1][part], truth[part]) < 0.8 * _error(visual[part], truth[part])


@pytest.mark.slow
def test_a_run_that_never_starts_metric_online_ends_metric_and_smoothed(tmp_path):
    """1.5 s of the dim room, whose visual-inertial start is never taken while the stream runs: the
    default run takes it at the stream's end, writes metric files (the alignment's scale within
    twice the start's stated standard error of 1, where the visual unit is 5 m) and the
    IMU-smoothed positions, closer to the truth than the same run with neither."""
    path = tmp_path / "lowlight.h5"
    simulate_file(lookup("val_lowlight_room", duration=1.5), path, progress=False)
    off = tmp_path / "off.toml"
    off.write_text('extends = "default"\n[frontend.inertial]\nsmooth_windows = false\nfinal_start = false\n')
    result = {}
    for name, extra in (("on", []), ("off", ["--config", str(off)])):
        out = tmp_path / name
        assert main(["run", str(path), "--out", str(out), "--no-zenoh", *extra]) == 0
        frontend = json.loads((out / "summary.json").read_text())["frontend"]
        inertial = frontend["odometry"]["inertial"]
        assert inertial["initialised"] is (name == "on") and inertial.get("at_end", False) is (name == "on")
        if name == "on":
            sigma = inertial["scale_sigma"]  # the start's stated standard error (in log)
        assert (frontend["smoothed_windows"] > 0) == (name == "on")
        assert ("imu" in frontend["sources"]) == (name == "on")
        with open_recording(path) as rec:
            result[name] = evaluate_run(out, rec)["trajectory"]
    assert result["on"]["ate_rmse"] < 0.85 * result["off"]["ate_rmse"], result
    assert abs(np.log(result["on"]["scale"])) < 2 * sigma < 0.5 and not 0.5 < result["off"]["scale"] < 2.0, result
