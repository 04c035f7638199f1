"""DUSt3R's 3D regression loss: ``ConfLoss(Regr3D(L21, norm_mode='avg_dis'), alpha)``.

Ground truth is in view 1's camera frame. Prediction and ground truth are each divided by their
own mean point distance over the valid pixels of both views (per sample), so the loss does not
see a global scale. The per-pixel error ``l`` is the Euclidean distance; with confidence ``C``
each view contributes ``mean over valid pixels of (C*l - alpha*log C)``.

:func:`scale_invariant_depth_loss` is an optional extra term on view 1's depth (Eigen et al.'s
scale-invariant log error): the 3D regression is dominated by far points, while the depth
metrics (median-scaled AbsRel) weigh every pixel by its relative error.

:func:`correspondence_loss` is an optional term on view 2's pointmap (MASt3R's matching idea,
with the simulator's exact correspondences): where each view-2 pixel lands when its point is
projected into view 1. The projection does not see the scale, and it is what the relative pose
and the depth of the pair decide together, which the 3D regression's far points drown.
"""

from __future__ import annotations

import torch


def avg_dis_normalize(
    pts1: torch.Tensor, pts2: torch.Tensor, valid1: torch.Tensor, valid2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Divide both views' points ``(B,H,W,3)`` by the mean distance of the valid ones, per sample."""
    d1 = pts1.norm(dim=-1) * valid1
    d2 = pts2.norm(dim=-1) * valid2
    count = valid1.flatten(1).sum(1) + valid2.flatten(1).sum(1)
    factor = (d1.flatten(1).sum(1) + d2.flatten(1).sum(1)) / (count + 1e-8)
    factor = factor.clamp(min=1e-8)[:, None, None, None]
    return pts1 / factor, pts2 / factor


def regr3d(
    pred1: torch.Tensor, pred2: torch.Tensor, gt1: torch.Tensor, gt2: torch.Tensor,
    valid1: torch.Tensor, valid2: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel L2 distances ``(B,H,W)`` of the normalized pointmaps (zero where invalid)."""
    p1, p2 = avg_dis_normalize(pred1.float(), pred2.float(), valid1, valid2)
    g1, g2 = avg_dis_normalize(gt1.float(), gt2.float(), valid1, valid2)
    return (p1 - g1).norm(dim=-1) * valid1, (p2 - g2).norm(dim=-1) * valid2


def conf_regr3d_loss(
    out1: dict[str, torch.Tensor], out2: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
    alpha: float = 0.2,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """DUSt3R's training loss of one batch and its parts (``regr``: unweighted mean distance)."""
    v1, v2 = batch["valid1"].bool(), batch["valid2"].bool()
    l1, l2 = regr3d(out1["pts3d"], out2["pts3d"], batch["pts1"], batch["pts2"], v1, v2)
    total = l1.new_zeros(())
    regr = l1.new_zeros(())
    for err, out, valid in ((l1, out1, v1), (l2, out2, v2)):
        conf = out["conf"].float()
        e, c = err[valid], conf[valid]
        if e.numel():
            total = total + (c * e - alpha * c.log()).mean()
            regr = regr + e.mean()
    return total, {"regr": regr.detach()}


def scale_invariant_depth_loss(
    pred_depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor, min_depth: float = 1e-3
) -> torch.Tensor:
    """Mean over samples of the variance of ``log(pred) - log(gt)`` over valid pixels ``(B,H,W)``.

    Zero for any prediction that is the ground truth times a per-sample scale. Predicted depths
    under ``min_depth`` (points behind the camera early in training) are clamped; the 3D
    regression still pulls them forward.
    """
    valid = valid.bool() & (gt_depth > 0)
    diff = torch.log(pred_depth.float().clamp(min=min_depth)) - torch.log(gt_depth.float().clamp(min=min_depth))
    diff, valid = (diff * valid).flatten(1), valid.flatten(1)
    n = valid.sum(1).clamp(min=1)
    mean = diff.sum(1, keepdim=True) / n[:, None]
    var = (((diff - mean) * valid) ** 2).sum(1) / n
    has = valid.any(1)
    return var[has].mean() if bool(has.any()) else pred_depth.new_zeros(())


def correspondence_loss(
    pred2: torch.Tensor, gt2: torch.Tensor, valid2: torch.Tensor, K: torch.Tensor, min_depth: float = 0.05,
) -> torch.Tensor:
    """Mean distance, in image widths and capped at 1, between view 2's predicted and true points
    ``(B,H,W,3)`` (view 1's frame) projected into view 1 with ``K`` ``(B,3,3)``.

    Both pointmaps are first normalised by their mean distance (so ``min_depth`` is relative to
    the scene); pixels whose true point is not in front of view 1 have no correspondence there
    and are left out; predicted depths under ``min_depth`` are clamped (the cap bounds them).
    """
    pred, gt = pred2.float(), gt2.float()
    valid = valid2.bool()
    _, pred = avg_dis_normalize(pred, pred, valid, valid)
    _, gt = avg_dis_normalize(gt, gt, valid, valid)
    valid = valid & (gt[..., 2] > min_depth)
    if not bool(valid.any()):
        return pred2.new_zeros(())
    Kf = K.float()[:, None, None]  # (B,1,1,3,3)

    def project(X: torch.Tensor) -> torch.Tensor:
        z = X[..., 2].clamp(min=min_depth)
        return torch.stack([Kf[..., 0, 0] * X[..., 0] / z + Kf[..., 0, 2], Kf[..., 1, 1] * X[..., 1] / z + Kf[..., 1, 2]], -1)

    err = (project(pred) - project(gt)).norm(dim=-1) / pred2.shape[-2]
    return err.clamp(max=1.0)[valid].mean()
