"""Rendered depth against analytic ray casting; motion continuity; texture tiling."""

import numpy as np
import pytest

from event3r_stream.camera import Camera
from event3r_stream.sim.motion import MOTION_KINDS, Trajectory, make_trajectory
from event3r_stream.sim.render import Renderer
from event3r_stream.sim.scenes import Primitive, Scene, rot_x, rot_z
from event3r_stream.sim.textures import TextureBank, TextureSpec, make_texture

W, H = 80, 60


def _scene(*prims):
    return Scene("test", list(prims), [TextureSpec("noise", 1), TextureSpec("bricks", 2)])


def _rays(cam: Camera) -> np.ndarray:
    """Undistorted ray directions (z = 1) of every pixel, computed independently of the renderer."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    und = cam.undistort_pixels(np.stack([u, v], -1))
    return np.stack([(und[..., 0] - cam.cx) / cam.fx, (und[..., 1] - cam.cy) / cam.fy, np.ones_like(u)], -1)


CAMERAS = {
    "pinhole": Camera.default_for(W, H, 70),
    "distorted": Camera(Camera.default_for(W, H, 70).K, W, H, np.array([-0.2, 0.04, 0.001, -0.001, 0.0])),
}


@pytest.mark.parametrize("cam", CAMERAS.values(), ids=CAMERAS.keys())
def test_tilted_plane_depth_is_analytic(cam):
    R = rot_x(np.radians(25)) @ rot_z(0.3)
    c = np.array([0.2, -0.1, 3.0])
    plane = Primitive("rect", c, [50, 50, 0], R)
    depth = Renderer(_scene(plane), cam).render(np.eye(4)[None]).depth[0].numpy()
    n = R[:, 2]
    d = _rays(cam)
    expected = (n @ c) / (d @ n)  # ray parameter = z-depth because d_z = 1
    np.testing.assert_allclose(depth, expected, rtol=2e-5)


def test_box_depth_is_analytic():
    cam = CAMERAS["pinhole"]
    R = rot_z(0.4) @ rot_x(0.3)
    box = Primitive("box", [0.3, 0.1, 4.0], [0.8, 0.6, 0.5], R)
    wall = Primitive("rect", [0, 0, 9.0], [100, 100, 0])
    depth = Renderer(_scene(box, wall), cam).render(np.eye(4)[None]).depth[0].numpy()
    # independent float64 slab test in the box frame
    d = _rays(cam).reshape(-1, 3) @ R
    o = (np.zeros(3) - box.center) @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-box.size - o) / d, (box.size - o) / d
    near, far = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    hit = (near <= far) & (near > 0)
    expected = np.where(hit, near, 9.0).reshape(H, W)
    assert 0.1 < hit.mean() < 0.9  # the box covers part of the image
    np.testing.assert_allclose(depth, expected, rtol=2e-5)


def test_sphere_cylinder_and_sky():
    cam = CAMERAS["pinhole"]
    sphere = Primitive("sphere", [-0.5, 0, 3.0], [0.5] * 3)
    cyl = Primitive("cylinder", [0.8, 0, 4.0], [0.3, 0.3, 0.6], rot_x(np.pi / 2))
    frames = Renderer(_scene(sphere, cyl), cam).render(np.eye(4)[None])
    depth, image = frames.depth[0].numpy(), frames.intensity[0].numpy()
    # centre of the sphere's silhouette: depth 3 - r; the cylinder's side seen face-on: 4 - r
    u, v = cam.project(np.array([[-0.5, 0, 2.5], [0.8, 0, 3.7]])).round().astype(int).T
    np.testing.assert_allclose(depth[v, u], [2.5, 3.7], atol=2e-3)
    assert (depth == 0).any() and (depth > 0).any()  # sky where nothing is hit
    assert np.isfinite(image).all() and (image > 0).all()


def test_batch_equals_single_frames_and_texture_tiles():
    traj = make_trajectory("handheld", np.random.default_rng(0), (np.full(3, -0.3), np.full(3, 0.3)),
                           (np.array([-2, -2, 2.0]), np.array([2, 2, 3.0])), 1.0)
    wall = Primitive("rect", [0, 0, 4.0], [20, 20, 0], texture=1, tex_scale=0.5, contrast=1.0)
    r = Renderer(_scene(wall), CAMERAS["pinhole"])
    T = traj.poses(np.linspace(0, 1, 5))
    batch = r.render(T).intensity.numpy()
    single = np.stack([r.render(T[k:k + 1]).intensity[0].numpy() for k in range(5)])
    np.testing.assert_allclose(batch, single, rtol=1e-5)
    img = make_texture(TextureSpec("bricks", 3), 64)
    bank = TextureBank([img])
    import torch

    u = torch.tensor([0.5, 64.5, 10.25, 74.25])
    v = torch.tensor([3.5, 67.5, 20.0, 20.0])
    vals = bank.sample(torch.zeros(4), u, v, torch.zeros(4)).numpy()
    assert vals[0] == pytest.approx(vals[1], abs=1e-6) and vals[2] == pytest.approx(vals[3], abs=1e-6)
    assert vals[0] == pytest.approx(img[3, 0], abs=1e-6)  # texel centres hold the texel


@pytest.mark.parametrize("kind", MOTION_KINDS)
def test_trajectories_are_smooth_rigid_and_stay_in_the_box(kind):
    lo, hi = np.array([-1.0, -1, 1]), np.array([1.0, 1, 2])
    traj = make_trajectory(kind, np.random.default_rng(3), (lo, hi), (lo * 3, hi * 3), 2.0, speed=2.0, shake=1.0,
                           pauses=1)
    t = np.linspace(0, 2, 4001)
    T = traj.poses(t)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    turn = np.linalg.norm(np.diff(R, axis=0), axis=(1, 2))
    assert step.max() < 0.01 and turn.max() < 0.02  # no jumps between samples 0.5 ms apart
    assert np.all(T[:, :3, 3] >= lo - 0.05) and np.all(T[:, :3, 3] <= hi + 0.05)


def test_pause_stands_still():
    traj = Trajectory(2.0, np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]), pauses=((0.8, 1.2),))
    T = traj.poses(np.array([0.85, 1.0, 1.15]))
    np.testing.assert_allclose(T[0], T[2], atol=1e-9)
    assert traj.poses(np.array([1.8]))[0, 0, 3] > T[0, 0, 3] + 0.3  # moves again after the pause
