"""Augmentations on batched tensors (no per-sample Python on the hot path).

Event augmentations act on voxel grids ``(B, T, H, W)`` and keep the geometry: random event drop,
time jitter (a fractional shift along the bins), polarity flips, hot pixels, sparse noise events.
Geometric ones act on whole training batches and transform the ground truth with them: the
horizontal flip (x negated, principal point mirrored, pose conjugated) and the view swap
(DUSt3R's symmetrized pairs: ground truth moved into view 2's frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

Batch = dict[str, torch.Tensor]


@dataclass(frozen=True)
class EventAugment:
    """Probabilities and strengths of the voxel augmentations (config table ``[augment]``)."""

    drop_max: float = 0.3  # fraction of cells dropped, drawn in [0, drop_max] per sample
    jitter_max: float = 0.5  # time shift in bins, drawn in [-jitter_max, jitter_max]
    polarity_flip: float = 0.5  # probability of negating a sample
    hot_pixels: float = 1e-3  # fraction of pixels stuck at a constant value in every bin
    noise: float = 2e-3  # fraction of cells receiving a +-1 noise event

    def __call__(self, vox: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        B, T, H, W = vox.shape
        dev, g = vox.device, generator

        def rand(*shape: int) -> torch.Tensor:
            return torch.rand(*shape, device=dev, generator=g)

        out = time_shift(vox, (rand(B) * 2 - 1) * self.jitter_max)
        keep = rand(B, T, H, W) >= rand(B, 1, 1, 1) * self.drop_max
        out = out * keep
        sign = torch.where(rand(B, 1, 1, 1) < self.polarity_flip, -1.0, 1.0).to(out.dtype)
        out = out * sign
        noise = (rand(B, T, H, W) < self.noise) * torch.where(rand(B, T, H, W) < 0.5, -1.0, 1.0)
        out = out + noise.to(out.dtype)
        scale = vox.abs().amax(dim=(1, 2, 3), keepdim=True).clamp(min=1.0)
        hot = rand(B, 1, H, W) < self.hot_pixels
        return torch.where(hot, scale.expand(B, T, 1, 1) * sign, out)


def time_shift(vox: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Shift each sample's bins by ``shift[b]`` bins (linear interpolation, zeros shifted in)."""
    B, T = vox.shape[:2]
    src = torch.arange(T, device=vox.device, dtype=vox.dtype)[None] - shift[:, None].to(vox.dtype)  # (B, T)
    lo = src.floor()
    frac = (src - lo)[..., None, None]
    lo = lo.long()
    padded = torch.cat([vox.new_zeros(B, 1, *vox.shape[2:]), vox, vox.new_zeros(B, 1, *vox.shape[2:])], dim=1)
    idx0 = (lo + 1).clamp(0, T + 1)
    idx1 = (lo + 2).clamp(0, T + 1)

    def gather(idx: torch.Tensor) -> torch.Tensor:
        return torch.take_along_dim(padded, idx[..., None, None], dim=1)

    return gather(idx0) * (1 - frac) + gather(idx1) * frac


def hflip(batch: Batch, mask: torch.Tensor) -> Batch:
    """Mirror the samples ``mask`` (B,) left-right, ground truth included (x negated)."""
    out = dict(batch)
    m = mask.to(torch.bool)
    for key in ("vox1", "vox2", "valid1", "valid2", "depth1", "depth2", "pts1", "pts2"):
        if key in batch:
            x = batch[key]
            w_dim = x.dim() - 1 if key.startswith(("vox", "valid", "depth")) else x.dim() - 2
            flipped = x.flip(w_dim)
            if key.startswith("pts"):
                flipped = flipped * flipped.new_tensor([-1.0, 1.0, 1.0])
            out[key] = torch.where(m.view(-1, *[1] * (x.dim() - 1)), flipped, x)
    if "K" in batch:
        K = batch["K"].clone()
        W = batch["vox1"].shape[-1]
        K[m, 0, 2] = (W - 1) - K[m, 0, 2]
        out["K"] = K
    if "T_12" in batch:
        F = torch.diag(batch["T_12"].new_tensor([-1.0, 1.0, 1.0, 1.0]))
        out["T_12"] = torch.where(m[:, None, None], F @ batch["T_12"] @ F, batch["T_12"])
    return out


def swap_views(batch: Batch, mask: torch.Tensor) -> Batch:
    """Exchange view 1 and view 2 of the samples ``mask``; points move into the new view 1's frame."""
    m = mask.to(torch.bool)
    out = dict(batch)

    def pick(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.where(m.view(-1, *[1] * (a.dim() - 1)), b, a)

    for a, b in (("vox1", "vox2"), ("valid1", "valid2"), ("depth1", "depth2")):
        if a in batch:
            out[a], out[b] = pick(batch[a], batch[b]), pick(batch[b], batch[a])
    if "pts1" in batch:
        T = batch["T_12"].to(batch["pts1"].dtype)
        R, t = T[:, :3, :3], T[:, :3, 3]

        def to_view2(p: torch.Tensor) -> torch.Tensor:  # p1 = R p2 + t  =>  p2 = R^T (p1 - t)
            return torch.einsum("bji,bhwj->bhwi", R, p - t[:, None, None, :])

        out["pts1"] = pick(batch["pts1"], to_view2(batch["pts2"]))
        out["pts2"] = pick(batch["pts2"], to_view2(batch["pts1"]))
        out["T_12"] = pick(batch["T_12"], torch.linalg.inv(batch["T_12"]))
    return out
