import numpy as np
import pytest

from event3r_stream.camera import Camera, GridFit
from event3r_stream.errors import InputError

K = np.array([[220.0, 0, 171.3], [0, 218.0, 128.7], [0, 0, 1]])


def grid_points(n=7):
    X, Y = np.meshgrid(np.linspace(-0.6, 0.6, n), np.linspace(-0.45, 0.45, n))
    return np.stack([X.ravel(), Y.ravel(), np.ones(n * n)], axis=1) * 2.0


@pytest.mark.parametrize(
    "dist, model",
    [([-0.28, 0.07, 0.0012, -0.0008, 0.0], "radtan"), ([-0.1, 0.02, 0.0, 0.0, 0.01], "radtan"),
     ([0.02, -0.01, 0.003, -0.001, 0.0], "equidistant")],
)
def test_undistort_recovers_ideal_projection(dist, model):
    cam = Camera(K, 346, 260, np.array(dist), model)
    pts = grid_points()
    ideal = Camera(K, 346, 260).project(pts)
    distorted = cam.project(pts)
    assert np.abs(distorted - ideal).max() > 1.0  # the distortion is real
    assert np.allclose(cam.undistort_pixels(distorted), ideal, atol=1e-6)


def test_known_radtan_point():
    # k1 only: a point at normalized (0.5, 0) moves to 0.5 * (1 + k1 * 0.25)
    cam = Camera(K, 346, 260, np.array([-0.2, 0, 0, 0, 0]))
    uv = cam.project(np.array([[0.5, 0.0, 1.0]]))
    assert uv[0, 0] == pytest.approx(171.3 + 220.0 * 0.5 * (1 - 0.2 * 0.25))
    assert uv[0, 1] == pytest.approx(128.7)


def test_lut_matches_undistort_pixels():
    cam = Camera(K, 40, 30, np.array([-0.3, 0.1, 0, 0, 0]))
    lut = cam.undistortion_lut
    assert lut.shape == (30, 40, 2) and lut.dtype == np.float32
    assert np.allclose(lut[7, 11], cam.undistort_pixels(np.array([11.0, 7.0])), atol=1e-4)


def test_grid_fit_covers_and_keeps_aspect():
    g = GridFit.cover(346, 260, 128, 96)
    assert g.scale == pytest.approx(max(128 / 346, 96 / 260))
    u, v = g.apply(np.array([-0.5, 345.5]), np.array([-0.5, 259.5]))  # outer pixel edges
    assert u == pytest.approx([-0.5, 127.5])  # the width fits exactly
    assert v[0] <= -0.5 and v[1] >= 95.5 and (v[1] - v[0]) / 96 < 1.01  # the height is cropped a little


def test_on_grid_camera_projects_like_scaled_sensor():
    cam = Camera(K, 346, 260)
    g = cam.fit(128, 96)
    small = cam.on_grid(g)
    pts = grid_points()
    u, v = g.apply(*cam.project(pts).T)
    assert np.allclose(small.project(pts), np.stack([u, v], 1), atol=1e-9)


def test_bad_calibration():
    with pytest.raises(InputError, match="positive focals"):
        Camera(np.eye(3) * 0, 10, 10)
    with pytest.raises(InputError, match="unknown distortion model"):
        Camera(K, 10, 10, model="fisheye62")
