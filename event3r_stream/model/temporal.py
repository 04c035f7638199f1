"""The Event3R temporal encoder: attention over the T time bins of each spatial patch.

As the paper's implementation details give it: each bin ``V_t`` (B,1,H,W) is embedded by one
``Conv2d(1, C_e, p, stride p)`` (p = 8, C_e = 32) into patch tokens; the T tokens of a patch,
plus a learned temporal embedding, go through L pre-norm transformer layers (4 heads, MLP ratio
4) that attend over the bins of that patch only. The backbone takes the centre bin's output
(index ``(T-1)/2``, 0-based), which in the last layer is exactly attention with the centre bin as
query and all bins as keys and values. All T outputs are returned too: Masked Bin Modeling
reconstructs them.

For MBM a boolean mask ``(B, N, T)`` replaces the chosen bins' patch embeddings by a learned
mask token before the attention layers.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import Block, LayerNorm


class TemporalEncoder(nn.Module):
    """Voxels ``(B, T, H, W)`` -> per-bin patch features ``(B, N, T, C)``, N = (H/p)(W/p)."""

    def __init__(self, bins: int = 5, patch: int = 8, dim: int = 32, depth: int = 2, heads: int = 4,
                 mlp_ratio: float = 4.0):
        super().__init__()
        if depth < 1:
            raise ValueError("the temporal encoder needs at least one layer")
        if bins < 1 or bins % 2 == 0:
            raise ValueError(f"the temporal encoder needs an odd number of bins, got {bins}")
        self.bins, self.patch, self.dim = bins, patch, dim
        self.centre_bin = (bins - 1) // 2
        self.patch_embed = nn.Conv2d(1, dim, patch, stride=patch)
        self.time_embed = nn.Parameter(torch.zeros(bins, dim))
        self.mask_token = nn.Parameter(torch.zeros(dim))
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = LayerNorm(dim)
        nn.init.trunc_normal_(self.time_embed, std=0.02)
        nn.init.trunc_normal_(self.mask_token, std=0.02)

    def embed(self, vox: torch.Tensor) -> torch.Tensor:
        """Per-bin patch embeddings ``(B, N, T, C)`` (before any masking or attention)."""
        B, T, H, W = vox.shape
        if T != self.bins:
            raise ValueError(f"temporal encoder built for {self.bins} bins, got {T}")
        f = self.patch_embed(vox.reshape(B * T, 1, H, W))  # (B*T, C, h, w)
        return f.flatten(2).view(B, T, self.dim, -1).permute(0, 3, 1, 2)

    def forward(self, vox: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """All bins' outputs ``(B, N, T, C)``; ``mask`` ``(B, N, T)`` marks bins to hide (MBM)."""
        x = self._attend(vox, mask, self.blocks)
        return self.norm(x).view(vox.shape[0], -1, self.bins, self.dim)

    def centre_features(self, vox: torch.Tensor) -> torch.Tensor:
        """The centre bin's output ``(B, N, C)`` alone: equal to ``forward(vox)[:, :, centre]``.

        The last layer is computed for the centre query only (keys and values from all bins).
        """
        B = vox.shape[0]
        x = self._attend(vox, None, self.blocks[:-1])
        last = self.blocks[-1]
        q = x[:, self.centre_bin : self.centre_bin + 1]
        h = last.norm1(x)
        q = q + last.attn(h, query=self.centre_bin)
        q = q + last.mlp(last.norm2(q))
        return self.norm(q).view(B, -1, self.dim)

    def _attend(self, vox: torch.Tensor, mask: torch.Tensor | None, blocks) -> torch.Tensor:
        """Embedded (and masked) bins through ``blocks``: ``(B*N, T, C)``."""
        x = self.embed(vox)
        if mask is not None:
            x = torch.where(mask[..., None], self.mask_token.to(x.dtype), x)
        B, N, T, C = x.shape
        x = (x + self.time_embed.to(x.dtype)).reshape(B * N, T, C)
        for blk in blocks:
            x = blk(x)
        return x

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """The patch grid ``(h, w)`` of an input of ``height x width`` pixels."""
        return height // self.patch, width // self.patch
