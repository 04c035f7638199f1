"""Ground-truth resampling and pose interpolation used by the evaluation."""

import json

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


# --- the layout test: a model that reads depth from the events against one that paints a layout ---

W, H, BINS, RATE = 32, 24, 5, 16.0  # a pixel fires RATE / depth events a window (parallax-like)


def _layout_recording(path):
    """12 windows of 50 ms: depth near at the bottom, far at the top, a near box moving right;
    every pixel fires round(RATE / depth) events spread over each window."""
    from event3r_stream.events import Events
    from event3r_stream.io.project_h5 import write_project_h5

    cam = Camera.pinhole(30.0, 30.0, (W - 1) / 2, (H - 1) / 2, W, H)
    v, u = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(0)
    depths, xs, ys, ts = [], [], [], []
    for k in range(12):
        d = 1.0 + 3.0 * (1 - v / (H - 1))
        d[6:14, 2 * k : 2 * k + 8] = 0.8
        depths.append(d)
        n = np.rint(RATE / d).astype(int).ravel()
        xs.append(np.repeat(u.ravel(), n))
        ys.append(np.repeat(v.ravel(), n))
        ts.append(k * 50_000 + rng.integers(0, 50_000, n.sum()))
    x, y, t = (np.concatenate(a) for a in (xs, ys, ts))
    order = np.argsort(t, kind="stable")
    events = Events.from_arrays(x[order], y[order], t[order], np.ones(len(t)), W, H)
    T = np.tile(np.eye(4), (61, 1, 1))
    T[:, 0, 3] = np.linspace(0, 0.3, 61)  # a slow slide along x
    rows = poses.tum_rows(np.linspace(0, 0.6, 61), T)
    return write_project_h5(path, events, cam, rows, np.stack(depths).astype(np.float32), 0.025 + 0.05 * np.arange(12))


class _DepthModel:
    """A predictor with the model interface whose view depths come from ``depth_of(voxels)``."""

    def __init__(self, depth_of, K):
        from types import SimpleNamespace

        self.config = SimpleNamespace(bins=BINS, width=W, height=H)
        self.depth_of, self.K = depth_of, K

    def _points(self, vox):
        import torch

        d = self.depth_of(np.asarray(vox))
        v, u = np.mgrid[0:H, 0:W]
        pts = np.stack([(u - self.K[0, 2]) / self.K[0, 0] * d, (v - self.K[1, 2]) / self.K[1, 1] * d, d], -1)
        return torch.as_tensor(pts[None], dtype=torch.float32)

    def predict(self, vox1, vox2):
        import torch

        from event3r_stream.model.predictor import PairPrediction

        p1, p2 = self._points(vox1), self._points(vox2)
        one = torch.ones(p1.shape[:-1])
        return PairPrediction(p1, one, p2, one, p2, one, p1, one)


@pytest.fixture(scope="module")
def layout_results(tmp_path_factory):
    from event3r_stream.evaluation import PairSpec, evaluate_pairs
    from event3r_stream.io import open_recording

    path = _layout_recording(tmp_path_factory.mktemp("layout") / "layout.h5")
    spec = PairSpec(gaps=(1, 2), stride=1, min_events=100, layout=True)
    with open_recording(path) as rec:
        K = rec.camera.K
        mean_depth = np.mean([rec.groundtruth.load_depth(i) for i in range(len(rec.groundtruth.depth_t))], axis=0)

        def oracle(vox):  # depth read from the events: a pixel's event count is RATE / depth
            count = vox.sum(axis=0)
            return np.where(count > 0, RATE / np.maximum(count, 1e-9), 1.0)

        return {name: evaluate_pairs(_DepthModel(fn, K), rec, spec)["layout"]
                for name, fn in (("oracle", oracle), ("layout", lambda vox: mean_depth))}


def test_layout_test_keeps_a_geometry_reader_under_flips_and_ruins_it_without_events(layout_results):
    r = layout_results["oracle"]
    assert r["abs_rel_upright"] < 0.1 * r["abs_rel_constant"], r
    for turned in ("flip_v", "rot180", "shuffled"):  # counts do not depend on the time order
        assert r[f"abs_rel_{turned}"] <= 1.15 * r["abs_rel_upright"] + 1e-9, (turned, r)
    assert r["abs_rel_empty"] == pytest.approx(r["abs_rel_constant"])  # nothing to read: a constant
    assert r["log_corr_upright"] > 0.95 and r["log_corr_flip_v"] > 0.95, r


def test_layout_test_exposes_a_fixed_layout(layout_results):
    r = layout_results["layout"]
    assert r["abs_rel_upright"] < 0.5 * r["abs_rel_constant"], r  # upright it looks like a good model
    assert r["abs_rel_empty"] == pytest.approx(r["abs_rel_upright"])  # but it needs no events
    for turned in ("flip_v", "rot180"):
        assert r[f"abs_rel_{turned}"] > 3 * r["abs_rel_upright"], (turned, r)
        assert r[f"log_corr_{turned}"] < 0, (turned, r)  # upside down: near where it is far


def test_shuffle_time_keeps_pixels_polarities_and_the_bin_sum(events):
    from event3r_stream.evaluation import shuffle_time
    from event3r_stream.voxel import Voxelizer

    cam = Camera.pinhole(50.0, 50.0, 31.5, 23.5, events.width, events.height)
    vox = Voxelizer(cam, bins=5)
    t0, dt = int(events.t[0]), int(events.t[-1] - events.t[0]) + 1
    shuffled = shuffle_time(events, np.random.default_rng(1))
    np.testing.assert_array_equal(shuffled.t, events.t)
    assert sorted(zip(shuffled.x, shuffled.y, shuffled.p)) == sorted(zip(events.x, events.y, events.p))
    a, b = vox(events, t0, dt), vox(shuffled, t0, dt)
    np.testing.assert_allclose(a.sum(0), b.sum(0), atol=1e-3)
    assert np.abs(a - b).max() > 0.5  # but the bins differ


def test_eval_model_prints_the_layout_table(tmp_path, capsys):
    from event3r_stream.cli import main

    path = _layout_recording(tmp_path / "layout.h5")
    assert main(["eval-model", str(path), "--out", str(tmp_path / "report"), "--gaps", "1"]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert table[0].startswith("| sequence | AbsRel | AbsRel flip_v | AbsRel rot180 | AbsRel shuffled | AbsRel empty")
    assert [row.split(" | ")[0] for row in table[2:]] == ["| layout", "| mean"]
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["mean"]["layout.abs_rel_flip_v"] == report["layout"]["layout"]["abs_rel_flip_v"]
