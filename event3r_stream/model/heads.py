"""Output heads: decoder tokens -> per-pixel 3D points and confidence.

- :class:`LinearHead` is DUSt3R's ``LinearPts3d``: ``Linear(dec, 4*p*p)`` on the last decoder
  output, then pixel-shuffle by the patch size p (output channel index ``c*p*p + row*p + col``).
- :class:`FusionHead` is DPT-like: the last decoder output as a stride-16 map, fused coarse to
  fine with skip features at strides 8, 4, ... (from the conv stem in ``tiny``, from reassembled
  decoder layers in ``base``), each stage upsample x2 + projected skip + residual conv unit, and a
  final pixel-shuffle to full resolution.

Both end in :func:`postprocess`: DUSt3R's depth mode ``exp`` (``X = x/|x| * expm1(|x|)``) and
confidence ``C = 1 + exp(c)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def postprocess(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    """``raw`` (B, 4, H, W) -> ``{"pts3d": (B,H,W,3), "conf": (B,H,W)}`` in float32."""
    raw = raw.float()
    xyz = raw[:, :3]
    d = xyz.square().sum(dim=1, keepdim=True).sqrt()
    pts = xyz * (torch.expm1(d) / d.clamp(min=1e-8))
    return {"pts3d": pts.permute(0, 2, 3, 1), "conf": 1.0 + raw[:, 3].exp()}


def tokens_to_map(tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(B, h*w, C) row-major tokens -> (B, C, h, w)."""
    B, N, C = tokens.shape
    return tokens.transpose(1, 2).reshape(B, C, grid[0], grid[1])


class LinearHead(nn.Module):
    """DUSt3R ``LinearPts3d``: one linear layer per token, pixel-shuffled to the patch pixels."""

    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(dim, 4 * patch * patch)

    def forward(self, decout: list[torch.Tensor], grid: tuple[int, int], skips: list[torch.Tensor]) -> torch.Tensor:
        return F.pixel_shuffle(tokens_to_map(self.proj(decout[-1]), grid), self.patch)


class ResidualConvUnit(nn.Module):
    """``x + conv(ReLU(conv(ReLU(x))))`` with 3x3 convolutions (DPT's RCU)."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionHead(nn.Module):
    """DPT-like coarse-to-fine head over skip features at halving strides.

    The skips are the encoder's (``skip_channels``) or, when ``hooks`` is given, reassembled
    from those decoder outputs by this head's own :class:`HookSkips`.
    """

    def __init__(self, dim: int, patch: int, channels: list[int], skip_channels: list[int],
                 hooks: HookSkips | None = None):
        super().__init__()
        self.hooks = hooks
        if len(channels) != len(skip_channels) + 1:
            raise ValueError(f"head needs {len(skip_channels) + 1} channel widths, got {len(channels)}")
        self.out_stride = patch // 2 ** len(skip_channels)
        if self.out_stride < 1 or patch % 2 ** len(skip_channels):
            raise ValueError(f"{len(skip_channels)} skip levels do not fit patch size {patch}")
        self.inp = nn.Conv2d(dim, channels[0], 1)
        self.rcu0 = ResidualConvUnit(channels[0])
        self.up = nn.ModuleList(nn.Conv2d(cin, cout, 1) for cin, cout in zip(channels[:-1], channels[1:]))
        self.skip = nn.ModuleList(nn.Conv2d(cs, c, 1) for cs, c in zip(skip_channels, channels[1:]))
        self.rcu = nn.ModuleList(ResidualConvUnit(c) for c in channels[1:])
        self.out = nn.Conv2d(channels[-1], 4 * self.out_stride**2, 3, padding=1)

    def forward(self, decout: list[torch.Tensor], grid: tuple[int, int], skips: list[torch.Tensor]) -> torch.Tensor:
        if self.hooks is not None:
            skips = self.hooks(decout, grid)
        x = self.rcu0(self.inp(tokens_to_map(decout[-1], grid)))
        for up, proj, rcu, s in zip(self.up, self.skip, self.rcu, skips):
            x = F.interpolate(up(x), size=s.shape[-2:], mode="bilinear", align_corners=False)
            x = rcu(x + proj(s))
        x = self.out(F.relu(x))
        return F.pixel_shuffle(x, self.out_stride) if self.out_stride > 1 else x


class HookSkips(nn.Module):
    """Skip features for a :class:`FusionHead` from earlier decoder outputs (DPT's reassemble).

    Hook ``k`` (an index into the decoder output list, 0 = encoder output) is projected and
    upsampled by a transposed convolution to stride ``patch / 2^(k+1)``.
    """

    def __init__(self, hooks: list[int], in_dims: list[int], channels: list[int]):
        super().__init__()
        self.hooks = list(hooks)
        self.reassemble = nn.ModuleList(
            nn.ConvTranspose2d(din, c, 2 ** (i + 1), stride=2 ** (i + 1))
            for i, (din, c) in enumerate(zip(in_dims, channels))
        )

    def forward(self, decout: list[torch.Tensor], grid: tuple[int, int]) -> list[torch.Tensor]:
        return [r(tokens_to_map(decout[k], grid)) for k, r in zip(self.hooks, self.reassemble)]
