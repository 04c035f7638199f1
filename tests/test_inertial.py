"""IMU preintegration, the visual-inertial initialisation and the IMU bundle terms (real gtsam)."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from event3r_stream.imu import ImuNoise, ImuSamples
from event3r_stream.mapping.geometry import umeyama
from event3r_stream.mapping.inertial import Inertial, InertialConfig, gravity_alignment, initialise, profile_minimum
from event3r_stream.mapping.odometry import HELD, INIT, ROTATION, Odometry, OdometryConfig
from event3r_stream.mapping.sim3 import so3_log

import frontend_scenes as fs
import inertial_motion as motion

K = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])
BIAS = np.array([0.05, -0.03, 0.08, 0.01, -0.02, 0.015])


def _inertial(samples: ImuSamples, **config) -> Inertial:
    inertial = Inertial(config=InertialConfig(**config))
    inertial.add(samples)
    return inertial


def test_preintegration_predicts_the_analytic_motion():
    inertial = _inertial(motion.imu(3.0))
    for t0, t1 in ((0.2, 0.5), (1.0, 2.0)):
        pim = inertial.preintegrate(t0, t1)
        state = gtsam.NavState(gtsam.Pose3(motion.pose(t0)), motion.velocity(t0))
        got = pim.predict(state, gtsam.imuBias.ConstantBias())
        want = motion.pose(t1)
        assert np.linalg.norm(got.position() - want[:3, 3]) < 2e-3 * (t1 - t0) ** 2 * 10
        assert np.degrees(np.linalg.norm(so3_log(got.attitude().matrix().T @ want[:3, :3]))) < 0.05
        assert np.linalg.norm(got.velocity() - motion.velocity(t1)) < 1e-2


def test_gyro_rotation_matches_the_orientation_change():
    inertial = _inertial(motion.imu(2.0))
    R = inertial.rotation(0.3, 1.3)
    want = motion.pose(0.3)[:3, :3].T @ motion.pose(1.3)[:3, :3]
    assert np.degrees(np.linalg.norm(so3_log(R.T @ want))) < 0.05


def test_gyro_rotation_equals_the_preintegrated_one_under_a_bias():
    """The gyro-only rotation (batched) agrees with gtsam's preintegrated rotation for the same
    gyro bias (to 0.002 degrees: the two integrate differently), over an odd and an even number
    of samples."""
    inertial = _inertial(motion.imu(2.0, bias=BIAS))
    for t0, t1 in ((0.2, 0.5005), (0.7, 1.9)):
        pim = inertial.preintegrate(t0, t1, BIAS)
        R = inertial.rotation(t0, t1, BIAS[3:])
        assert np.degrees(np.linalg.norm(so3_log(R.T @ pim.deltaRij().matrix()))) < 2e-3


def _visual_world(times, scale: float, R_vw: np.ndarray) -> list[np.ndarray]:
    """The keyframes as a monocular map would hold them: rotated and scaled arbitrarily."""
    out = []
    for t in times:
        T = motion.pose(t)
        V = np.eye(4)
        V[:3, :3] = R_vw @ T[:3, :3]
        V[:3, 3] = scale * (R_vw @ T[:3, 3])
        out.append(V)
    return out


def test_initialisation_recovers_scale_gravity_velocity_and_gyro_bias():
    bias = np.array([0.05, -0.03, 0.08, 0.01, -0.02, 0.015])
    inertial = _inertial(motion.imu(4.0, bias=bias))
    times = list(np.arange(0.5, 3.5, 0.3))
    R_vw = gtsam.Rot3.RzRyRx(0.3, -0.4, 1.1).matrix()  # the visual world's arbitrary orientation
    init = initialise(inertial, list(range(len(times))), times, _visual_world(times, 0.4, R_vw))
    assert init is not None
    assert init.scale * 0.4 == pytest.approx(1.0, rel=0.03)  # metres per visual unit
    np.testing.assert_allclose(init.bias[3:], bias[3:], atol=2e-3)
    # the aligned world is the true one up to a rotation about z
    R = init.R @ R_vw
    assert np.degrees(np.arccos(np.clip(R[2, 2], -1, 1))) < 2.0
    v = init.velocities[3]
    np.testing.assert_allclose(np.linalg.norm(v), np.linalg.norm(motion.velocity(times[3])), rtol=0.05)


def test_frames_close_together_dilute_the_scale_and_spaced_ones_do_not():
    """Keyframes 50 ms apart whose positions carry 5 mm of noise (a monocular map's): solved on
    all of them, the scale comes out a third low (the noisy displacements are the scale's
    regressors: regression dilution), solved on frames 0.2 s apart (``init_solve_gap_s``, the
    default) within 5 %, and every keyframe, those between the solved ones too, gets its
    velocity (carried by the IMU from the solved frame before it) within 0.05 m/s."""
    times = list(np.arange(0.5, 3.5, 0.05))
    R_vw = gtsam.Rot3.RzRyRx(0.3, -0.4, 1.1).matrix()
    for seed in range(3):
        rng = np.random.default_rng(seed)
        poses = _visual_world(times, 0.4, R_vw)
        for T in poses:
            T[:3, 3] += rng.normal(scale=0.005 * 0.4, size=3)
        dense, spaced = (initialise(_inertial(motion.imu(4.0, bias=BIAS), init_solve_gap_s=gap, max_scale_error=10.0),
                                    list(range(len(times))), times, poses) for gap in (0.0, 0.2))
        assert dense.scale * 0.4 < 0.75, dense.scale * 0.4
        assert spaced.scale * 0.4 == pytest.approx(1.0, rel=0.05)
        assert len(spaced.velocities) == len(times)
        for i in (10, 31, 57):
            back = spaced.R.T @ spaced.velocities[i]  # in the visual world's orientation
            np.testing.assert_allclose(back, R_vw @ motion.velocity(times[i]), atol=0.05)


def test_initialisation_refuses_a_wrong_map():
    inertial = _inertial(motion.imu(4.0))
    times = list(np.arange(0.5, 3.5, 0.3))
    rng = np.random.default_rng(0)
    poses = _visual_world(times, 1.0, np.eye(3))
    for T in poses:  # positions scrambled: no scale and gravity explain them
        T[:3, 3] = rng.normal(size=3)
    assert initialise(inertial, list(range(len(times))), times, poses) is None


def test_gravity_alignment_takes_gravity_down():
    for g in (np.array([0.0, 0, -9.81]), np.array([0.0, 0, 9.81]), np.array([3.0, -2, 1])):
        np.testing.assert_allclose(gravity_alignment(g) @ (g / np.linalg.norm(g)), [0, 0, -1], atol=1e-9)


def test_a_gap_in_the_samples_is_not_covered():
    s = motion.imu(2.0)
    keep = (s.t < 500_000) | (s.t > 1_000_000)
    inertial = _inertial(ImuSamples(s.t[keep], s.acc[keep], s.gyro[keep]))
    assert inertial.covers(0.1, 0.45)
    assert not inertial.covers(0.4, 1.2)
    assert inertial.covers(1.05, 1.9)


def _odometry_run(samples: ImuSamples | None, duration: float = 7.0, blank: tuple[float, float] = (0.0, 0.0),
                  config: InertialConfig = InertialConfig(), drift_px: float = 0.0, renamed_from: float = np.inf):
    """The odometry over tracks of the wall seen from the circle (20 windows a second), fed the
    IMU window by window; windows inside ``blank`` have no tracks; each track's pixel walks
    ``drift_px`` per window at random (KLT's drift: errors correlated along a track); from
    ``renamed_from`` on, the tracks are new ones (the map is lost there). Returns it, times,
    estimate, truth."""
    rng = np.random.default_rng(1)
    X = motion.wall()
    odo = Odometry(K, inertial=None if samples is None else Inertial(config=config))
    times = np.arange(0.05, duration, 0.05)
    est, truth, fed = [], [], 0
    walked: dict[int, np.ndarray] = {}
    for t in times:
        if samples is not None:
            odo.add_imu(samples.window(fed, int(t * 1e6) + 25_000))
            fed = int(t * 1e6) + 25_000
        T = motion.pose(t)
        ids, uv = fs.tracks(T, X, K, 320, 240, rng, 0.3)
        if drift_px:
            for i, j in enumerate(ids.tolist()):
                walked[j] = walked.get(j, np.zeros(2)) + rng.normal(scale=drift_px, size=2)
                uv[i] += walked[j]
        if blank[0] <= t < blank[1]:
            ids, uv = ids[:0], uv[:0]
        if t >= renamed_from:
            ids = ids + 1_000_000
        est.append(odo.step(t, ids, uv).T_wc)
        truth.append(T)
    return odo, times, np.stack(est), np.stack(truth)


def _after_initialisation(odo, times, est, truth):
    i = int(np.searchsorted(times, odo.vi["t_s"])) + 1
    return times[i:], est[i:], truth[i:]


def test_visual_inertial_odometry_is_metric_and_gravity_aligned():
    noise = ImuNoise()
    odo, times, est, truth = _odometry_run(motion.imu(7.2, bias=BIAS, noise=noise))
    assert odo.vi is not None and odo.counts["lost"] == 0
    t, e, g = _after_initialisation(odo, times, est, truth)
    m = fs.ate(g, e, t)
    assert m["scale"] == pytest.approx(1.0, abs=0.02)  # metric: the alignment needs no scale
    assert m["ate_rmse"] < 0.01 * m["path_length"]
    up = np.array([(a[:3, :3] @ b[:3, :3].T)[2] for a, b in zip(e, g)])  # yaw is free, tilt is not
    assert np.degrees(np.arccos(np.clip(up[:, 2], -1, 1))).max() < 1.0
    bias = odo.keyframes[max(odo.keyframes)].bias
    np.testing.assert_allclose(bias[3:], BIAS[3:], atol=2e-3)
    np.testing.assert_allclose(bias[:3], BIAS[:3], atol=0.05)
    summary = odo.summary()["inertial"]
    assert summary["initialised"] and len(summary["bias_acc"]) == 3


def test_tracks_that_drift_count_for_less_against_the_imu():
    """Tracks whose pixels drift (0.3 px a window at random, each along its own track): with each
    observation counted at 1 px in the adjustments with the IMU, the many correlated track errors
    outweigh the IMU, and the accelerometer bias bends to them; at the default 12 px
    (``visual_pixel_sigma``) the bias is nearer the simulated one (0.009 against 0.03 m/s^2), the
    trajectory no worse and the scale within 1 %."""
    samples = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    out = {}
    for sigma in (1.0, InertialConfig().visual_pixel_sigma):
        odo, times, est, truth = _odometry_run(samples, config=InertialConfig(visual_pixel_sigma=sigma), drift_px=0.3)
        assert odo.vi is not None and odo.counts["lost"] == 0
        t, e, g = _after_initialisation(odo, times, est, truth)
        m = fs.ate(g, e, t)
        bias = odo.keyframes[max(odo.keyframes)].bias
        out[sigma] = (abs(m["scale"] - 1), float(np.linalg.norm(bias[:3] - BIAS[:3])), m["ate_rmse"] / m["path_length"])
    (s1, b1, a1), (s12, b12, a12) = out[1.0], out[InertialConfig().visual_pixel_sigma]
    assert InertialConfig().visual_pixel_sigma > 1.0
    assert s12 < 0.01 and b12 < 0.5 * b1 and a12 <= a1, out


def test_the_initialisation_waits_for_a_second_try_to_confirm_its_scale(monkeypatch):
    """A try's scale standard error can be small and its scale wrong (the demo's, one run in three:
    8.6 % stated, 48 % off): the odometry takes the initialisation only from a try that agrees
    with the one before it, on the same map, within ``init_agreement``; none when no two agree."""
    import event3r_stream.mapping.odometry as odometry

    tries = []
    searched = Odometry._searched

    def recorded(inertial, ids, times, T_wc):  # every try, None until the search (or the linear gate) passes it
        tries.append((times[-1], None))
        return initialise(inertial, ids, times, T_wc)

    def recorded_search(self, init, frames, final=False):
        out = searched(self, init, frames, final)
        tries[-1] = (tries[-1][0], None if out is None else out.scale)
        return out

    monkeypatch.setattr(odometry, "initialise", recorded)
    monkeypatch.setattr(Odometry, "_searched", recorded_search)
    samples = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    odo, *_ = _odometry_run(samples)
    assert odo.vi is not None
    passed = [i for i, (_, s) in enumerate(tries) if s is not None]
    first = next(i for i in passed if i - 1 in passed and abs(tries[i][1] / tries[i - 1][1] - 1) <= 0.05)
    assert odo.vi["t_s"] == pytest.approx(tries[first][0]) and odo.vi["scale"] == tries[first][1]
    assert tries[passed[0]][0] < odo.vi["t_s"]  # the first try that passed was not taken alone
    tries.clear()
    never, *_ = _odometry_run(samples, config=InertialConfig(init_agreement=0.0))
    assert never.vi is None and sum(s is not None for _, s in tries) >= 2


def test_a_start_that_never_came_is_tried_once_more_at_the_streams_end():
    """With no two tries agreeing, the world stays in the visual unit while the stream runs; at
    its end :meth:`Odometry.final_inertial` takes one last try, with no agreement asked, and maps
    the whole world: its keyframes are then metric and gravity-aligned. Its gate holds: a scale
    search whose standard error must be under a millionth takes nothing."""
    samples = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    odo, times, _, truth = _odometry_run(samples, config=InertialConfig(init_agreement=0.0))
    assert odo.vi is None
    G = odo.final_inertial()
    assert G is not None and odo.vi["at_end"] and odo.final_inertial() is None  # once
    kfs = sorted(odo.keyframes)
    est = np.stack([odo.keyframes[k].T_wc for k in kfs])
    ref = truth[[int(np.argmin(np.abs(times - odo.keyframes[k].t_s))) for k in kfs]]
    m = fs.ate(ref, est)
    assert m["scale"] == pytest.approx(1.0, abs=0.05)
    up = np.array([(a[:3, :3] @ b[:3, :3].T)[2] for a, b in zip(est, ref)])
    assert np.degrees(np.arccos(np.clip(up[:, 2], -1, 1))).max() < 2.0
    strict = InertialConfig(init_agreement=0.0, max_scale_error=0.0, final_scale_error=1e-6)
    none, *_ = _odometry_run(samples, config=strict)
    assert none.final_inertial() is None and none.vi is None


def test_a_map_lost_near_the_end_leaves_the_start_to_the_map_before():
    """The map is lost 0.3 s before the stream's end: the young map after it holds too little for
    the start, so the end's try takes the map before (its landmarks retired by the loss), whose
    keyframes come out metric."""
    samples = motion.imu(4.2, bias=BIAS, noise=ImuNoise())
    config = InertialConfig(init_agreement=0.0)
    odo, times, _, truth = _odometry_run(samples, duration=4.0, config=config, renamed_from=3.7)
    assert odo.vi is None and odo.counts["lost"] == 1 and odo.map_start > 0
    assert odo.final_inertial() is not None and odo.vi["map"] == 0
    kfs = [k for k in sorted(odo.keyframes) if k < odo.map_start]
    est = np.stack([odo.keyframes[k].T_wc for k in kfs])
    ref = truth[[int(np.argmin(np.abs(times - odo.keyframes[k].t_s))) for k in kfs]]
    assert fs.ate(ref, est)["scale"] == pytest.approx(1.0, abs=0.05)


def test_noise_ten_times_the_configured_one_does_not_break_tracking():
    odo, times, est, truth = _odometry_run(motion.imu(7.2, bias=BIAS, noise=ImuNoise().scaled(10.0)))
    assert odo.counts["lost"] == 0
    t, e, g = (times, est, truth) if odo.vi is None else _after_initialisation(odo, times, est, truth)
    m = fs.ate(g, e, t)
    assert m["ate_rmse"] < 0.02 * m["path_length"]


def test_an_imu_gap_of_half_a_second_is_carried_by_vision():
    s = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    keep = (s.t < 4_000_000) | (s.t >= 4_500_000)
    odo, times, est, truth = _odometry_run(s[keep])
    assert odo.vi is not None and odo.counts["lost"] == 0
    t, e, g = _after_initialisation(odo, times, est, truth)
    m = fs.ate(g, e, t)
    assert m["ate_rmse"] < 0.01 * m["path_length"]


def test_the_imu_carries_the_pose_through_windows_without_events():
    s = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    odo, times, est, truth = _odometry_run(s, blank=(5.0, 5.3))
    assert odo.counts[HELD] == 6 and odo.counts["lost"] == 0
    t, e, g = _after_initialisation(odo, times, est, truth)
    around = (t >= 4.5) & (t < 5.8)
    m = fs.ate(g[around], e[around], t[around])
    # the camera moves 0.3 m meanwhile: held still, those windows would be ~0.1 m off
    assert m["ate_rmse"] < 0.02


def test_before_the_initialisation_the_gyro_turns_the_predicted_pose():
    """The camera rocks (its rate changes every window): the constant-velocity prediction's
    rotation lags, the gyro's does not. Both runs see the same tracks; the IMU is not yet
    initialised (under a second of motion), so only the prediction's rotation differs."""
    samples = motion.imu(1.0)
    X = motion.wall()
    errors = {}
    for name, inertial in (("gyro", Inertial()), ("constant velocity", None)):
        rng = np.random.default_rng(1)
        odo = Odometry(K, inertial=inertial)
        err, fed = [], 0
        for t in np.arange(0.05, 0.6, 0.05):
            if inertial is not None:  # up to the next window's end
                odo.add_imu(samples.window(fed, int(t * 1e6) + 75_000))
                fed = int(t * 1e6) + 75_000
            ids, uv = fs.tracks(motion.pose(t), X, K, 320, 240, rng, 0.3)
            odo.step(t, ids, uv)
            if odo.initialized:
                step = np.linalg.inv(odo.pose) @ odo.predicted(t + 0.05)
                true = np.linalg.inv(motion.pose(t)) @ motion.pose(t + 0.05)
                err.append(np.degrees(np.linalg.norm(so3_log(step[:3, :3].T @ true[:3, :3]))))
        assert odo.vi is None and len(err) >= 5
        errors[name] = float(np.mean(err))
    assert errors["gyro"] < 0.02, errors
    assert errors["gyro"] < 0.2 * errors["constant velocity"], errors


def test_the_gyros_turn_holds_the_tracked_rotation():
    """Tracks a pixel off the truth: PnP and the keyframe adjustment alone let each window's turn
    err by a tenth of a degree; with the gyro's turn as a prior (its bias of 0.02 rad/s unknown to
    the odometry, which is not initialised) the windows follow the camera's rotation closer."""
    bias = np.array([0.0, 0, 0, 0.02, -0.01, 0.01])
    samples = motion.imu(1.2, bias=bias)
    X = motion.wall(3000)
    errors = {}
    for name, on in (("prior", True), ("PnP alone", False)):
        rng = np.random.default_rng(2)
        odo = Odometry(K, inertial=_inertial(samples, rotation_prior=on, init_min_span_s=5.0))
        err, last = [], None
        for t in np.arange(0.05, 1.1, 0.05):
            ids, uv = fs.tracks(motion.pose(t), X, K, 320, 240, rng, 1.0)
            r = odo.step(t, ids, uv)
            if last is not None and r.status in ("tracked", "keyframe"):
                step = np.linalg.inv(last[1]) @ r.T_wc
                true = np.linalg.inv(motion.pose(last[0])) @ motion.pose(t)
                err.append(np.degrees(np.linalg.norm(so3_log(step[:3, :3].T @ true[:3, :3]))))
            last = (t, r.T_wc)
        assert odo.vi is None and len(err) >= 4, (name, len(err))
        errors[name] = float(np.mean(err))
    assert errors["prior"] < 0.5 * errors["PnP alone"], errors


def test_before_a_map_starts_the_gyro_holds_the_rotation_the_bearings_confuse_with_translation():
    """The camera moves 0.9 m/s sideways past a wall 4-6 m away while turning: a rotation-only fit
    of the bearings takes part of the sideways flow for a turn. Held in that phase (no map may
    start), the windows' rotation follows the gyro's, not the fit's."""
    samples = motion.imu(0.8)
    X = motion.wall()
    config = OdometryConfig(init_parallax_px=1e3)  # the rotation-only phase throughout
    errors = {}
    for name, inertial in (("gyro", _inertial(samples)), ("bearings alone", None)):
        rng = np.random.default_rng(3)
        odo = Odometry(K, config, origin=motion.pose(0.05), inertial=inertial)
        err = []
        for t in np.arange(0.05, 0.75, 0.05):
            ids, uv = fs.tracks(motion.pose(t), X, K, 320, 240, rng, 0.3)
            r = odo.step(t, ids, uv)
            if r.status == ROTATION:
                err.append(np.degrees(np.linalg.norm(so3_log(r.T_wc[:3, :3].T @ motion.pose(t)[:3, :3]))))
        assert len(err) >= 10, (name, len(err))
        errors[name] = float(np.mean(err))
    assert errors["gyro"] < 0.2 * errors["bearings alone"], errors


def test_a_map_starts_on_the_gyros_rotation():
    """Tracks a pixel off the truth: the essential matrix between the map's first two keyframes
    leaves their relative rotation most of a degree off (four draws); with the gyro's rotation, and
    the translation's direction found under it, a hundredth."""
    samples = motion.imu(1.0)
    X = motion.wall(3000)
    errors = {}
    for name, inertial in (("gyro", _inertial(samples, init_min_span_s=5.0)), ("essential matrix", None)):
        err = []
        for seed in range(4):
            rng = np.random.default_rng(seed)
            odo = Odometry(K, inertial=inertial)
            t = 0.05
            while len(odo.keyframes) < 2 and t < 0.8:
                odo.step(t, *fs.tracks(motion.pose(t), X, K, 320, 240, rng, 1.0))
                t += 0.05
            a, b = (odo.keyframes[k] for k in sorted(odo.keyframes)[:2])
            R_ab = a.T_wc[:3, :3].T @ b.T_wc[:3, :3]
            true = motion.pose(a.t_s)[:3, :3].T @ motion.pose(b.t_s)[:3, :3]
            err.append(np.degrees(np.linalg.norm(so3_log(R_ab.T @ true))))
        errors[name] = float(np.mean(err))
    assert errors["gyro"] < 0.2 * errors["essential matrix"], errors


def test_profile_minimum_finds_the_vertex_and_width_of_a_parabola():
    """Half a chi-square in one unknown, minimum 0.37 and standard error 0.08: found from 0 by
    walking downhill in steps of 0.14; a cost that keeps falling, or a concave one, gives None."""
    calls = []

    def cost(x: float) -> float:
        calls.append(x)
        return 3.0 + 0.5 * ((x - 0.37) / 0.08) ** 2

    x, sigma = profile_minimum(cost, 0.0, 0.14)
    assert x == pytest.approx(0.37, abs=1e-9) and sigma == pytest.approx(0.08, rel=1e-9)
    assert max(calls) > 0.37 and len(calls) <= 7
    assert profile_minimum(lambda x: -x, 0.0, 0.1) is None  # not bracketed in 7 evaluations
    assert profile_minimum(lambda x: -x * x, 0.0, 0.1) is None  # a maximum, not a minimum


def test_the_scale_search_finds_the_scale_a_linear_solve_missed(monkeypatch):
    """The odometry over the analytic motion with drifting tracks, its start held off (every gate
    at 0), then the scale search from the linear solve's result made 30 % too small or 40 % too
    large (the linear solve's dilution gives a third low on the validation set): the whole map's
    adjustment with the IMU finds the map's true scale within 3 % either way. Held off, the
    searches back off: fewer than the tries."""
    import event3r_stream.mapping.odometry as odometry

    counts = {"tries": 0, "searches": 0}
    search = Odometry._search_scale

    def tried(inertial, ids, times, T_wc):
        counts["tries"] += 1
        return initialise(inertial, ids, times, T_wc)

    def searched(self, init, frames):
        counts["searches"] += 1
        return search(self, init, frames)

    monkeypatch.setattr(odometry, "initialise", tried)
    monkeypatch.setattr(Odometry, "_search_scale", searched)
    samples = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    odo, *_ = _odometry_run(samples, duration=3.0, drift_px=0.3,
                            config=InertialConfig(max_scale_error=0.0, search_scale_error=0.0))
    assert odo.vi is None and 2 <= counts["searches"] < 0.7 * counts["tries"], counts
    frames = odo._init_frames()
    keyframes = [k for _, _, k in frames if k is not None]
    centres = np.stack([odo.keyframes[k].T_wc[:3, 3] for k in keyframes])
    truth = umeyama(centres, np.stack([motion.pose(odo.keyframes[k].t_s)[:3, 3] for k in keyframes])).s
    init = initialise(odo.inertial, list(range(len(frames))), [t for t, _, _ in frames], [T for _, T, _ in frames])
    for wrong in (0.7, 1.4):
        start = replace(init, scale=init.scale * wrong, velocities={i: v * wrong for i, v in init.velocities.items()})
        found = search(odo, start, frames)
        assert found is not None and found.method == "search"
        assert found.scale / truth == pytest.approx(1.0, rel=0.03), (wrong, init.scale / truth, found.scale / truth)


def test_the_imu_refines_the_direction_of_gravity_a_start_left():
    """The whole map's adjustments after the start hold their first keyframe's position and, within
    ``gauge_tilt_sigma``, its rotation: the IMU corrects the gravity direction the start found. Held
    exactly instead, the error stays in the map's tilt and the biases take it up (the gyroscope's
    off by several mrad/s)."""
    samples = motion.imu(7.2, bias=BIAS, noise=ImuNoise())
    err = {}
    for sigma in (InertialConfig().gauge_tilt_sigma, 1e-6):
        odo, *_ = _odometry_run(samples, config=InertialConfig(gauge_tilt_sigma=sigma))
        bias = odo.keyframes[max(odo.keyframes)].bias
        err[sigma] = (float(np.abs(bias[3:] - BIAS[3:]).max()), float(np.linalg.norm(bias[:3] - BIAS[:3])))
    (gyro, acc), (gyro_held, acc_held) = err[InertialConfig().gauge_tilt_sigma], err[1e-6]
    assert gyro < 2e-3 and acc < 0.02, err
    assert gyro_held > 1.5 * gyro and acc_held > 1.5 * acc, err


def test_windows_between_two_keyframes_states_are_placed_by_the_imu():
    """Windows 50 ms apart between two keyframes whose states are known, each given a PnP pose
    2 cm and 0.6 degrees off the truth (the information saying so): with the IMU factors from each
    to the next (the bias known to 0.01), they come within 3 mm of the true positions; after the
    last keyframe (no state ahead) within 5 mm; where the IMU does not cover the span they keep
    their PnP poses."""
    from event3r_stream.mapping.inertial import NavPoint, place_windows
    from event3r_stream.mapping.sim3 import so3_exp

    inertial = _inertial(motion.imu(2.0, bias=BIAS, noise=ImuNoise()))
    rng = np.random.default_rng(4)
    info = np.diag([1 / 0.01 ** 2] * 3 + [1 / 0.02 ** 2] * 3)
    known = BIAS + rng.normal(scale=0.01, size=6) * [1, 1, 1, 0.1, 0.1, 0.1]
    start, end = (NavPoint(t, motion.pose(t), motion.velocity(t), known) for t in (1.0, 1.4))
    times = [1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.35]
    windows = []
    for t in times:
        T = motion.pose(t)
        T[:3, :3] = T[:3, :3] @ so3_exp(rng.normal(scale=0.01, size=3))
        T[:3, 3] += rng.normal(scale=0.02, size=3)
        windows.append((t, T, info))
    given = np.array([np.linalg.norm(T[:3, 3] - motion.pose(t)[:3, 3]) for t, T, _ in windows])
    for ahead, bound in ((end, 0.003), (None, 0.005)):
        placed = place_windows(inertial, start, ahead, windows)
        err = np.array([np.linalg.norm(T[:3, 3] - motion.pose(t)[:3, 3]) for t, T in zip(times, placed)])
        assert err.max() < bound and given.mean() > 5 * err.max(), (err, given)
    last = NavPoint(1.9, motion.pose(1.9), motion.velocity(1.9), known)
    beyond = [(t + 1.0, T, I) for t, T, I in windows]  # 2.05-2.35 s: past the samples' end
    kept = place_windows(inertial, last, None, beyond)
    assert all(np.array_equal(a, T) for a, (_, T, _) in zip(kept, beyond))


def _turning_in_place(duration: float, rate: np.ndarray, bias: np.ndarray):
    """A camera turning in place at the constant body ``rate`` (rad/s) from the identity, its
    pose at ``t`` and its IMU (gyro biased by ``bias``, the accelerometer reading gravity)."""
    from event3r_stream.imu import GRAVITY_W
    from event3r_stream.mapping.sim3 import so3_exp

    def pose(t: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = so3_exp(rate * t)
        return T

    t = np.arange(0.0, duration, 1e-3)
    acc = np.stack([pose(s)[:3, :3].T @ -GRAVITY_W for s in t])
    return pose, ImuSamples(np.round(t * 1e6).astype(np.int64), acc, np.tile(rate + bias, (len(t), 1)))


def test_a_camera_turning_in_place_fits_the_gyros_bias_to_the_bearings():
    """A camera turning in place at 20 degrees a second, no map able to start (no translation),
    its gyro 1.6 degrees a second off: with the bias fitted to the bearings' rotations (used once
    the wait has lasted ``bias_fit_min_s``), the fit comes within 0.004 rad/s of the gyro's bias
    (``summary``'s ``bias_gyro_turning``) and the rotation drifts under 0.2 degrees over the last
    second; with the gyro's bias left unknown (``fit_gyro_bias = false``) it drifts with the
    bias, over 1 degree."""
    rate, bias = np.array([0.05, 0.34, 0.03]), np.array([0.012, -0.02, 0.015])
    pose, samples = _turning_in_place(2.1, rate, bias)
    X = fs.cloud(3000, seed=2, depth=(3.0, 8.0), half_width=9.0, half_height=4.0)
    drift, fitted = {}, {}
    for fit in (True, False):
        rng = np.random.default_rng(5)
        odo = Odometry(K, inertial=_inertial(samples, fit_gyro_bias=fit))
        est = {}
        for t in np.arange(0.05, 2.05, 0.05):
            odo.add_imu(samples.window(int((t - 0.05) * 1e6), int(t * 1e6) + 1))
            r = odo.step(t, *fs.tracks(pose(t), X, K, 320, 240, rng, 0.3))
            assert r.status in (INIT, ROTATION), r.status
            est[round(t, 2)] = r.T_wc[:3, :3]
        a, b = 1.0, 2.0  # the last second: the rotation's change against the truth's
        moved, true = est[a].T @ est[b], pose(a)[:3, :3].T @ pose(b)[:3, :3]
        drift[fit] = float(np.degrees(np.linalg.norm(so3_log(moved.T @ true))))
        fitted[fit] = np.array(odo.summary()["inertial"].get("bias_gyro_turning", np.zeros(3)))
    assert np.abs(fitted[True] - bias).max() < 0.004 and not fitted[False].any(), fitted
    assert drift[True] < 0.2 and drift[False] > 1.0, drift
