"""DUSt3R 3D regression loss, depth metrics, and the geometry-keeping batch augmentations."""

from __future__ import annotations

import pytest
import torch

from event3r_stream.training.augment import EventAugment, hflip, swap_views, time_shift
from event3r_stream.training.losses import (avg_dis_normalize, conf_regr3d_loss, correspondence_loss, regr3d,
                                            scale_invariant_depth_loss)
from synthetic_pairs import PlanePairs


@pytest.fixture(scope="module")
def batch():
    ds = PlanePairs(3, width=32, height=16)
    return {k: torch.stack([ds[i][k] for i in range(3)]) for k in ds[0]}


def outputs(pts1, pts2, conf=2.0):
    c = torch.full(pts1.shape[:-1], conf)
    return {"pts3d": pts1, "conf": c}, {"pts3d": pts2, "conf": c.clone()}


def test_perfect_prediction_has_zero_regression_error_at_any_global_scale(batch):
    for scale in (1.0, 0.01, 37.0):
        l1, l2 = regr3d(scale * batch["pts1"], scale * batch["pts2"], batch["pts1"], batch["pts2"],
                        batch["valid1"], batch["valid2"])
        assert float(l1.max()) < 1e-5 and float(l2.max()) < 1e-5
        loss, parts = conf_regr3d_loss(*outputs(scale * batch["pts1"], scale * batch["pts2"]), batch, alpha=0.2)
        assert float(parts["regr"]) < 1e-5
        # C*0 - alpha*log C, averaged over both views
        assert float(loss) == pytest.approx(2 * -0.2 * torch.log(torch.tensor(2.0)).item(), abs=1e-5)


def test_loss_is_unchanged_by_a_global_scale_and_grows_with_error(batch):
    noisy1 = batch["pts1"] + 0.05 * torch.randn_like(batch["pts1"])
    noisy2 = batch["pts2"] + 0.05 * torch.randn_like(batch["pts2"])
    a, _ = conf_regr3d_loss(*outputs(noisy1, noisy2), batch)
    b, _ = conf_regr3d_loss(*outputs(5.0 * noisy1, 5.0 * noisy2), batch)
    assert float(a) == pytest.approx(float(b), rel=1e-5)
    worse, _ = conf_regr3d_loss(*outputs(noisy1 + 0.3, noisy2), batch)
    assert float(worse) > float(a)


def test_invalid_pixels_do_not_count(batch):
    b = dict(batch)
    b["valid1"] = batch["valid1"].clone()
    b["valid1"][:, :, :8] = False
    wrong = batch["pts1"].clone()
    wrong[:, :, :8] = 100.0  # garbage only where invalid
    l1, _ = regr3d(wrong, batch["pts2"], batch["pts1"], batch["pts2"], b["valid1"], b["valid2"])
    assert float(l1.max()) < 1e-5


def test_avg_dis_normalization_gives_unit_mean_distance(batch):
    n1, n2 = avg_dis_normalize(3 * batch["pts1"], 3 * batch["pts2"], batch["valid1"], batch["valid2"])
    d = torch.cat([n1.norm(dim=-1).flatten(1), n2.norm(dim=-1).flatten(1)], 1)
    torch.testing.assert_close(d.mean(1), torch.ones(3))


def test_swap_views_moves_ground_truth_into_view_2s_frame(batch):
    every = torch.ones(3, dtype=torch.bool)
    s = swap_views(batch, every)
    # view 2 is now first: its points in its own frame have z = its depth
    torch.testing.assert_close(s["pts1"][..., 2], batch["depth2"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(s["vox1"], batch["vox2"])
    back = swap_views(s, every)
    for key in ("pts1", "pts2", "T_12", "vox1", "depth1"):
        torch.testing.assert_close(back[key], batch[key], atol=1e-4, rtol=1e-4)
    none = swap_views(batch, torch.zeros(3, dtype=torch.bool))
    torch.testing.assert_close(none["pts1"], batch["pts1"])


def test_hflip_keeps_projection_consistent(batch):
    f = hflip(batch, torch.tensor([True, False, True]))
    K, p = f["K"][0], f["pts1"][0]
    uvw = p.reshape(-1, 3) @ K.T
    u = (uvw[:, 0] / uvw[:, 2]).reshape(p.shape[:2])
    cols = torch.arange(p.shape[1], dtype=torch.float32).expand_as(u)
    torch.testing.assert_close(u, cols, atol=1e-3, rtol=0)
    torch.testing.assert_close(f["pts1"][1], batch["pts1"][1])
    torch.testing.assert_close(f["vox1"][0], batch["vox1"][0].flip(-1))
    # view 2's points still follow T_12 from view 2's own frame
    R, t = f["T_12"][0, :3, :3], f["T_12"][0, :3, 3]
    own = f["depth2"][0]
    back = (f["pts2"][0] - t) @ R
    torch.testing.assert_close(back[..., 2], own, atol=1e-4, rtol=1e-4)


def test_time_shift_by_whole_bins_moves_bins_and_brings_zeros():
    vox = torch.arange(5.0)[None, :, None, None].expand(2, 5, 3, 3)
    out = time_shift(vox, torch.tensor([1.0, -2.0]))
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor([0.0, 0.0, 1.0, 2.0, 3.0]))
    torch.testing.assert_close(out[1, :, 0, 0], torch.tensor([2.0, 3.0, 4.0, 0.0, 0.0]))
    half = time_shift(vox, torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(half[0, 1:, 0, 0], torch.tensor([0.5, 1.5, 2.5, 3.5]))


def test_event_augment_is_seeded_and_changes_voxels_moderately():
    vox = torch.randn(4, 5, 16, 16)
    aug = EventAugment()
    a = aug(vox, torch.Generator().manual_seed(1))
    b = aug(vox, torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    assert a.shape == vox.shape
    assert not torch.equal(a, vox)
    off = EventAugment(drop_max=0, jitter_max=0, polarity_flip=0, hot_pixels=0, noise=0)
    torch.testing.assert_close(off(vox), vox)


def test_scale_invariant_depth_loss_ignores_scale_and_invalid_pixels_and_grows_with_error(batch):
    depth, valid = batch["depth1"], batch["valid1"].bool()
    assert float(scale_invariant_depth_loss(7.0 * depth, depth, valid)) < 1e-8
    per_sample = torch.tensor([0.5, 2.0, 30.0])[:, None, None]
    assert float(scale_invariant_depth_loss(per_sample * depth, depth, valid)) < 1e-8
    wrong = depth.clone()
    wrong[:, :, :8] = 100.0
    masked = valid.clone()
    masked[:, :, :8] = False
    assert float(scale_invariant_depth_loss(wrong, depth, masked)) < 1e-8
    assert float(scale_invariant_depth_loss(wrong, depth, valid)) > 0.1
    noise = torch.exp(0.1 * torch.randn_like(depth))
    small = float(scale_invariant_depth_loss(depth * noise, depth, valid))
    assert small == pytest.approx(0.01, rel=0.3)  # variance of the log error: 0.1^2
    assert float(scale_invariant_depth_loss(depth * noise**3, depth, valid)) > 5 * small


def _own_points(batch):
    """View 2's points in its own frame: what a prediction that saw no motion would give."""
    z, K = batch["depth2"], batch["K"]
    H, W = z.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    x = (u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    y = (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return torch.stack([x * z, y * z, z], -1), u, v


def test_correspondence_loss_is_the_mean_flow_error_in_widths_and_blind_to_scale(batch):
    gt2, valid2, K = batch["pts2"], batch["valid2"], batch["K"]
    for scale in (1.0, 0.02, 50.0):
        assert float(correspondence_loss(scale * gt2, gt2, valid2, K)) < 1e-6
    # predicting no motion: each view-2 pixel lands on itself, the true one where T_12 takes it
    own, u, v = _own_points(batch)
    uv_true = torch.stack([K[:, 0, 0, None, None] * gt2[..., 0] / gt2[..., 2] + K[:, 0, 2, None, None],
                           K[:, 1, 1, None, None] * gt2[..., 1] / gt2[..., 2] + K[:, 1, 2, None, None]], -1)
    flow = (uv_true - torch.stack([u, v], -1)).norm(dim=-1) / gt2.shape[-2]
    expected = flow.clamp(max=1.0)[valid2.bool() & (gt2[..., 2] > 0)].mean()
    assert float(expected) > 0.02  # the pairs move
    assert float(correspondence_loss(3.0 * own, gt2, valid2, K)) == pytest.approx(float(expected), rel=1e-4)


def test_correspondence_loss_follows_the_horizontal_flip(batch):
    own, _, _ = _own_points(batch)
    flipped = hflip({**batch, "pts1": batch["pts1"], "pts2": own}, torch.ones(3, dtype=torch.bool))
    truth = hflip(batch, torch.ones(3, dtype=torch.bool))
    assert float(correspondence_loss(flipped["pts2"], truth["pts2"], truth["valid2"], truth["K"])) == pytest.approx(
        float(correspondence_loss(own, batch["pts2"], batch["valid2"], batch["K"])), rel=1e-4)
