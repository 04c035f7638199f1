"""Ground-truth resampling and pose interpolation used by the evaluation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from event3r_stream import poses
from event3r_stream.camera import Camera, GridFit


def test_grid_inverse_undoes_apply():
    g = GridFit.cover(346, 260, 128, 96)
    u, v = np.meshgrid(np.linspace(0, 345, 7), np.linspace(0, 259, 5))
    back = g.inverse(*g.apply(u, v))
    np.testing.assert_allclose(back[0], u, atol=1e-9)
    np.testing.assert_allclose(back[1], v, atol=1e-9)


def test_sample_raw_undoes_the_lens():
    cam = Camera(np.array([[200.0, 0, 120], [0, 200.0, 90], [0, 0, 1]]), 240, 180, np.array([-0.3, 0.08, 0.001, -0.002, 0]))
    v, u = np.mgrid[0:180, 0:240]
    raw_u = u.astype(np.float32)  # an image whose value is its own raw column
    grid = GridFit.cover(240, 180, 240, 180)
    out = cam.sample_raw(raw_u, grid)
    vg, ug = np.mgrid[0:180, 0:240].astype(float)
    expect = cam.distort_pixels(np.stack([ug, vg], -1))[..., 0]
    ok = np.isfinite(out)
    assert ok.mean() > 0.8
    assert np.max(np.abs(out[ok] - expect[ok])) <= 0.5 + 1e-6
    pinhole = Camera.pinhole(200, 200, 120, 90, 240, 180)
    np.testing.assert_array_equal(pinhole.sample_raw(raw_u, grid), raw_u)


def test_interpolate_poses_midway_and_clamped():
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T[1, :3, 3] = [2, 0, 0]
    rows = poses.tum_rows([0.0, 1.0], T)
    mid = poses.interpolate(rows, [0.5, 7.0])
    np.testing.assert_allclose(mid[0, :3, 3], [1, 0, 0])
    assert Rotation.from_matrix(mid[0, :3, :3]).magnitude() == pytest.approx(np.radians(45))
    np.testing.assert_allclose(mid[1], T[1], atol=1e-12)
