import numpy as np
import pytest
from conftest import random_events
from scipy.spatial.transform import Rotation

from event3r_stream.camera import Camera
from event3r_stream.eventframe import KINDS, EventFrames, angular_velocity, to_uint8
from event3r_stream.events import Events

DIST = Camera(np.array([[100.0, 0, 59.5], [0, 100.0, 44.5], [0, 0, 1]]), 120, 90,
              np.array([-0.3, 0.08, 0.001, -0.001, 0.0]))
PIN = Camera.pinhole(100.0, 100.0, 59.5, 44.5, 120, 90)


def repeat_at(x: int, y: int, n: int, w: int = 120, h: int = 90, t: int = 0) -> Events:
    return Events.from_arrays(np.full(n, x), np.full(n, y), np.full(n, t), np.ones(n), w, h)


def centroid(img: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(img)
    wts = img[v, u]
    return np.array([(u * wts).sum(), (v * wts).sum()]) / wts.sum()


def test_event_lands_at_its_undistorted_position():
    raw = np.array([25.0, 20.0])  # towards a corner: the lens moves it by 2.5 px
    want = DIST.undistort_pixels(raw[None])[0]
    assert np.hypot(*(want - raw)) > 2
    ev = repeat_at(25, 20, 1)
    for kind in ("count", "compensated"):
        fr = EventFrames(DIST, kind=kind, splat="bilinear")
        acc = fr.accumulate(ev, 0, 50_000, np.array([0.0, 0.0, 0.0]))
        assert acc.sum() == pytest.approx(1.0, abs=1e-5)
        assert np.allclose(centroid(acc), want, atol=1e-3)
    near = EventFrames(DIST, kind="count", splat="nearest").accumulate(ev, 0, 50_000)
    assert np.argwhere(near == 1).tolist() == [[round(want[1]), round(want[0])]]
    cam = EventFrames(DIST).camera
    assert not cam.is_distorted and np.array_equal(cam.K, DIST.K) and (cam.width, cam.height) == (120, 90)


def test_rectify_map_replaces_undistortion():
    lut = np.zeros((90, 120, 2), np.float32)
    lut[..., 0], lut[..., 1] = 119 - np.arange(120)[None, :], np.arange(90)[:, None]  # a mirror
    lut[0, 0] = np.nan  # unmapped pixels are dropped
    fr = EventFrames(PIN, kind="count", rectify_map=lut)
    acc = fr.accumulate(Events.from_arrays([5, 0], [7, 0], [0, 0], [1, 1], 120, 90), 0, 100)
    assert acc[7, 114] == 1 and acc.sum() == 1


def test_uint8_and_a_hot_pixel_does_not_flatten_the_rest():
    rng = np.random.default_rng(0)
    xs, ys = rng.integers(0, 120, 3000), rng.integers(0, 90, 3000)
    x = np.concatenate([xs, np.full(5000, 60)])  # one pixel fires 5000 times
    y = np.concatenate([ys, np.full(5000, 40)])
    ev = Events.from_arrays(x, y, np.zeros(len(x)), np.ones(len(x)), 120, 90)
    img = EventFrames(PIN, kind="count", sigma=0.0)(ev, 0, 50_000)
    assert img.dtype == np.uint8 and img.shape == (90, 120)
    assert img.max() == 255 and img[40, 60] == 255
    assert np.median(img[img > 0]) >= 60  # a max-normalized frame would put them at 0 or 1
    blurred = EventFrames(PIN, kind="count", sigma=1.0)(ev, 0, 50_000)
    assert blurred.max() == 255 and np.median(blurred[blurred > 0]) >= 30
    assert to_uint8(np.array([[0.0, 2.0], [4.0, 1000.0]]), 50).tolist() == [[0, 128], [255, 255]]


@pytest.mark.parametrize("kind", KINDS)
def test_empty_window_gives_zeros(kind):
    img = EventFrames(DIST, kind=kind)(Events.empty(120, 90), 0, 50_000, np.array([1.0, 2.0, 3.0]))
    assert img.dtype == np.uint8 and img.shape == (90, 120) and not img.any()


def test_time_surface_recent_is_brighter():
    ev = Events.from_arrays([10, 20, 30], [10, 10, 10], [0, 30_000, 49_000], [1, -1, 1], 120, 90)
    acc = EventFrames(PIN, kind="time_surface", tau_us=10_000).accumulate(ev, 0, 50_000)
    assert acc[10, 30] == pytest.approx(np.exp(-0.1), rel=1e-5)
    assert acc[10, 20] == pytest.approx(np.exp(-2.0), rel=1e-5)
    assert acc[10, 10] == pytest.approx(np.exp(-5.0), rel=1e-4)
    assert np.count_nonzero(acc) == 3


def test_compensated_without_rotation_equals_count():
    ev = random_events(20_000, 120, 90, span_us=50_000, seed=3)
    count = EventFrames(DIST, kind="count")(ev, 0, 50_000)
    comp = EventFrames(DIST, kind="compensated")
    assert np.array_equal(comp(ev, 0, 50_000), count)
    assert np.array_equal(comp(ev, 0, 50_000, np.zeros(3)), count)
    tiny = comp(ev, 0, 50_000, np.array([1e-9, -1e-9, 1e-9]))  # the rotation path, a no-op rotation
    assert np.abs(tiny.astype(int) - count).max() <= 1


GRID_U, GRID_V = np.meshgrid(np.arange(15, 110, 12), np.arange(12, 80, 12))  # the pattern at t_ref (pinhole px)


def rotating_pattern(w: np.ndarray, camera: Camera, t0: int = 1_000_000, dt: int = 50_000) -> Events:
    """Events of a static grid of points seen by a camera turning at ``w`` (body rates):
    ``R_wc(t) = exp([w]x (t - t_ref))``, world frame = the camera at ``t_ref``."""
    u, v = GRID_U.astype(float), GRID_V.astype(float)
    bearings = np.column_stack([(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy,
                                np.ones(u.size)])
    xs, ys, ts = [], [], []
    t_ref = t0 + dt / 2
    for t in np.linspace(t0, t0 + dt - 1, 100).astype(np.int64):
        R_wc = Rotation.from_rotvec(w * (t - t_ref) * 1e-6).as_matrix()
        pix = camera.project(bearings @ R_wc)  # X_c = R_wc^T X_w, row-wise
        keep = (pix[:, 0] > 0) & (pix[:, 0] < camera.width - 1) & (pix[:, 1] > 0) & (pix[:, 1] < camera.height - 1)
        xs.append(np.rint(pix[keep, 0])), ys.append(np.rint(pix[keep, 1])), ts.append(np.full(keep.sum(), t))
    n = sum(len(a) for a in xs)
    return Events.from_arrays(np.concatenate(xs), np.concatenate(ys), np.concatenate(ts), np.ones(n),
                              camera.width, camera.height)


@pytest.mark.parametrize("splat", ["bilinear", "nearest"])
@pytest.mark.parametrize("camera", [PIN, DIST], ids=["pinhole", "distorted"])
def test_compensation_with_the_true_rotation_sharpens(camera, splat):
    w_true = np.array([0.8, -2.0, 1.5])  # rad/s: streaks of ~10 px over the window
    t0, dt = 1_000_000, 50_000
    ev = rotating_pattern(w_true, camera, t0, dt)
    # the motion estimate as the pipeline would have it: the poses at the window's bounds
    R = [Rotation.from_rotvec(w_true * s).as_matrix() for s in (-dt / 2e6, dt / 2e6)]
    w = angular_velocity(R[0], R[1], dt * 1e-6)
    assert np.allclose(w, w_true, atol=1e-9)
    fr = EventFrames(camera, kind="compensated", splat=splat, sigma=0.0)
    plain = fr.accumulate(ev, t0, dt).copy()
    sharp = fr.accumulate(ev, t0, dt, w).copy()
    wrong = fr.accumulate(ev, t0, dt, -w).copy()
    assert sharp.sum() == pytest.approx(plain.sum(), rel=0.02)
    assert sharp.max() > 4 * plain.max()
    assert np.median(sharp[GRID_V, GRID_U]) > 0.3 * sharp.max()  # the dots sit where they were at t_ref
    contrast = [float((a.astype(np.float64) ** 2).sum()) for a in (sharp, plain, wrong)]  # CMax's objective
    assert contrast[0] > 4 * contrast[1] and contrast[1] > contrast[2]
    bright = [np.count_nonzero(fr(ev, t0, dt, a) > 128) for a in (w, None)]
    assert bright[0] < 0.3 * bright[1]


@pytest.mark.parametrize("splat", ["bilinear", "nearest"])
def test_warps_past_the_frame_edge_stay_inside_the_buffer(monkeypatch, splat):
    """Events turned far past the bottom-right corner are clamped onto the frame's border, and
    every write stays inside the accumulator (run as plain Python, where numpy checks bounds)."""
    import event3r_stream.eventframe as ef

    monkeypatch.setattr(ef, "_compensated", ef._compensated.py_func)
    monkeypatch.setattr(ef, "_rotate_project", ef._rotate_project.py_func)
    frames = EventFrames(PIN, kind="compensated", splat=splat)
    ev = Events(np.full(200, 119, np.uint16), np.full(200, 89, np.uint16), np.linspace(0, 50_000, 200).astype(np.int64),
                np.ones(200, np.int8), 120, 90)
    for w in ([-30.0, 30.0, 0.0], [30.0, -30.0, 0.0]):  # warps far past both corners
        img = frames.accumulate(ev, 0, 50_000, angular_velocity=np.array(w))
        assert np.isfinite(img).all()
