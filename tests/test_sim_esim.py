"""The event simulator against its settings: log-intensity bookkeeping, mismatch, refractory, noise."""

from dataclasses import replace

import numpy as np
import pytest

from event3r_stream.camera import Camera
from event3r_stream.sim.esim import EventSimulator, SensorConfig
from event3r_stream.sim.motion import Trajectory
from event3r_stream.sim.render import Renderer
from event3r_stream.sim.scenes import Primitive, Scene
from event3r_stream.sim.textures import TextureSpec

W, H = 64, 48
CLEAN = SensorConfig.preset("clean")


def _sim(config: SensorConfig, speed: float = 1.0, seed: int = 0, duration: float = 1.0) -> EventSimulator:
    wall = Primitive("rect", [0, 0, 2.0], [30, 30, 0], texture=0, tex_scale=4.0, contrast=1.5)
    scene = Scene("t", [wall], [TextureSpec("bricks", 5)])
    pos = np.array([[0, 0, 0], [0.2 * speed, 0.02, 0], [0.4 * speed, 0.0, 0], [0.6 * speed, 0.04, 0]])
    traj = Trajectory(duration, pos, base_rotation=np.eye(3))
    return EventSimulator(Renderer(scene, Camera.default_for(W, H, 60)), traj, config, seed=seed)


def _static(config: SensorConfig, seed: int = 0) -> EventSimulator:
    sim = _sim(replace(config, base_rate_hz=20.0), seed=seed)
    sim.trajectory = Trajectory(10.0, np.zeros((4, 3)), base_rotation=np.eye(3))
    return sim


def test_summed_events_reproduce_log_intensity_change_within_one_threshold():
    config = replace(CLEAN, C_sigma=0.03)
    sim = _sim(config)
    sim.start(0.0)
    L0 = sim._L.clone().numpy()
    ev = sim.run(0.0, 0.25)
    L1 = sim._L.numpy()
    assert len(ev) > 5000
    idx = ev.y.astype(np.int64) * W + ev.x
    C = np.where(ev.p > 0, sim.C_pos.numpy()[idx], sim.C_neg.numpy()[idx])
    total = np.bincount(idx, weights=ev.p * C, minlength=W * H)
    change = L1 - L0
    err = change - total
    assert np.all(err < sim.C_pos.numpy() + 1e-4) and np.all(err > -sim.C_neg.numpy() - 1e-4)
    assert np.abs(change).max() > 1.0  # pixels crossed several thresholds
    assert np.all(np.diff(ev.t) >= 0) and ev.t.min() >= 0 and ev.t.max() <= 250000


def test_threshold_mismatch_matches_setting():
    sim = _sim(replace(CLEAN, C_pos=0.3, C_neg=0.2, C_sigma=0.04))
    for C, nominal in ((sim.C_pos.numpy(), 0.3), (sim.C_neg.numpy(), 0.2)):
        assert C.mean() == pytest.approx(nominal, abs=0.003)
        assert C.std() == pytest.approx(0.04, rel=0.08)


def test_refractory_period_separates_events_of_a_pixel():
    def gaps(refractory_us):
        sim = _sim(replace(CLEAN, C_pos=0.05, C_neg=0.05, refractory_us=refractory_us), speed=2.0)
        sim.start(0.0)
        ev = sim.run(0.0, 0.05)
        idx = ev.y.astype(np.int64) * W + ev.x
        order = np.lexsort((ev.t, idx))
        same = np.diff(idx[order]) == 0
        return np.diff(ev.t[order])[same], len(ev)

    free, n_free = gaps(0.0)
    held, n_held = gaps(2000.0)
    assert (free < 2000).mean() > 0.2  # without it, events of a pixel come closer than 2 ms
    assert held.min() >= 1999  # timestamps are floored to microseconds
    assert n_held < n_free


def test_shot_noise_and_hot_pixel_rates_match_settings():
    sim = _static(replace(CLEAN, shot_rate_hz=4.0, hot_fraction=0.01, hot_rate_hz=80.0))
    sim.start(0.0)
    ev = sim.run(0.0, 2.0)
    idx = ev.y.astype(np.int64) * W + ev.x
    hot = np.isin(idx, sim.hot_pixels)
    n_hot = len(sim.hot_pixels)
    assert n_hot == round(0.01 * W * H)
    assert (~hot).sum() / ((W * H - n_hot) * 2.0) == pytest.approx(4.0, rel=0.05)
    assert hot.sum() / (n_hot * 2.0) == pytest.approx(80.0 + 4.0, rel=0.08)
    assert abs((ev.p > 0).mean() - 0.5) < 0.03


def test_leak_rate_matches_setting():
    sim = _static(replace(CLEAN, leak_rate_hz=3.0))
    sim.start(0.0, random_state=True)
    ev = sim.run(0.0, 2.0)
    assert np.all(ev.p > 0)  # the reference drifts down: ON events
    # from a uniform start inside the band (-C, C), a pixel fires rate * T - 1/2 times on average
    assert len(ev) / (W * H) == pytest.approx(3.0 * 2.0 - 0.5, rel=0.03)


def test_low_light_loses_bandwidth_and_same_seed_same_events():
    bright = _sim(CLEAN)
    dark = _sim(replace(CLEAN, exposure=0.05, lowpass_hz=100.0))
    for sim in (bright, dark):
        sim.start(0.0)
    n_bright, n_dark = len(bright.run(0.0, 0.1)), len(dark.run(0.0, 0.1))
    assert n_dark < 0.7 * n_bright
    a = _sim(SensorConfig(), seed=4)
    b = _sim(SensorConfig(), seed=4)
    for sim in (a, b):
        sim.start(0.0)
    ea, eb = a.run(0.0, 0.1), b.run(0.0, 0.1)
    for f in "xytp":
        np.testing.assert_array_equal(getattr(ea, f), getattr(eb, f))


def test_adaptive_sampling_follows_motion():
    config = replace(CLEAN, max_flow_px=0.1, max_dlog=0.2)
    slow, fast = _sim(config, speed=0.2), _sim(config, speed=30.0)
    for sim in (slow, fast):
        sim.start(0.0)
        sim.run(0.0, 0.01)
    assert fast.samples > 2 * slow.samples
