import numpy as np
import pytest
import torch
from conftest import random_events

from event3r_stream.camera import Camera
from event3r_stream.events import Events
from event3r_stream.voxel import Voxelizer, normalize_voxels, reference_voxels

CAM = Camera(np.array([[200.0, 0, 172.5], [0, 200.0, 129.5], [0, 0, 1]]), 346, 260,
             np.array([-0.25, 0.06, 0.001, -0.001, 0.0]))


def reference(vox, ev, t0, dt):
    return reference_voxels(ev, t0, dt, vox.bins, vox.pixel_index, vox.width, vox.height)


@pytest.mark.parametrize("size", [None, (128, 96), (96, 96)])
@pytest.mark.parametrize("bins", [2, 5, 9])
def test_matches_reference(size, bins):
    ev = random_events(50_000, 346, 260, t0=10_000, span_us=50_000, seed=bins)
    vox = Voxelizer(CAM, bins, size)
    got = vox(ev, 10_000, 50_000)
    assert got.shape == (bins, vox.height, vox.width) and got.dtype == np.float32
    assert np.allclose(got, reference(vox, ev, 10_000, 50_000), rtol=1e-5, atol=1e-5)


def test_window_bounds_not_event_bounds():
    ev = Events.from_arrays([10, 10], [20, 20], [1_000, 1_250], [1, 1], 346, 260)
    vox = Voxelizer(Camera.default_for(346, 260), 5)
    grid = vox(ev, 0, 2_000)  # t* = 4 * t / 2000: 2.0 and 2.5
    assert grid[:, 20, 10].tolist() == pytest.approx([0, 0, 1.5, 0.5, 0])
    # events outside the window follow the formula: one at t0 - dt/8 still gives bin 0 a half
    ev = Events.from_arrays([10], [20], [-250], [-1], 346, 260)
    assert vox(ev, 0, 2_000)[:, 20, 10].tolist() == pytest.approx([-0.5, 0, 0, 0, 0])


def test_rectify_map_replaces_undistortion():
    cam = Camera.default_for(64, 48)
    lut = np.zeros((48, 64, 2), np.float32)
    lut[..., 0], lut[..., 1] = 63 - np.arange(64)[None, :], np.arange(48)[:, None]  # a mirror
    lut[0, 0] = np.nan  # unmapped pixels are dropped
    vox = Voxelizer(cam, 3, rectify_map=lut)
    ev = Events.from_arrays([5, 0], [7, 0], [0, 0], [1, 1], 64, 48)
    grid = vox(ev, 0, 100)
    assert grid[0, 7, 58] == 1 and grid.sum() == 1


def test_torch_path_matches_cpu_and_runs_on_cuda_when_present():
    ev = random_events(30_000, 346, 260, span_us=50_000, seed=7)
    vox = Voxelizer(CAM, 5, (128, 96))
    cpu = vox(ev, 0, 50_000)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        got = vox.torch(ev, 0, 50_000, device)
        assert got.device.type == device
        assert np.allclose(got.cpu().numpy(), cpu, rtol=1e-5, atol=1e-5)


def test_nonzero_normalization():
    ev = random_events(20_000, 346, 260, span_us=50_000)
    vox = Voxelizer(CAM, 5, normalize="nonzero")
    grid = vox(ev, 0, 50_000)
    nz = grid[grid != 0]
    assert abs(nz.mean()) < 1e-5 and abs(nz.std() - 1) < 1e-4
    raw = Voxelizer(CAM, 5)(ev, 0, 50_000)
    assert np.array_equal(grid != 0, raw != 0) and np.allclose(grid, normalize_voxels(raw))
    t = vox.torch(ev, 0, 50_000).numpy()
    assert np.allclose(t, grid, rtol=1e-4, atol=1e-4)


def test_wrong_sensor_is_refused():
    with pytest.raises(ValueError, match="sensor"):
        Voxelizer(CAM, 5)(random_events(10, 64, 48), 0, 1000)
