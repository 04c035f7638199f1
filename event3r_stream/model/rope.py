"""2D rotary position embedding (CroCo ``RoPE2D``, base 100).

Each head's channels are split into a y half and an x half; each half of width ``D'`` is rotated
by 1D RoPE with ``inv_freq_i = 1 / base^(2i/D')`` and the integer patch row (y half) or column
(x half): ``rope(t) = t*cos + rotate_half(t)*sin``. Applied to queries and keys only, so the
attention score of two tokens depends on their position difference alone.

The angles are computed once per forward (:meth:`RoPE2D.angles`) and handed to every block as a
``(cos, sin)`` pair; :func:`apply_rope` rotates a ``(B, heads, N, D)`` tensor with them.
"""

from __future__ import annotations

import torch

Angles = tuple[torch.Tensor, torch.Tensor]


def grid_positions(h: int, w: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Integer ``(y, x)`` of every token of an ``h x w`` patch grid, row-major: ``(h*w, 2)``."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij"
    )
    return torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1)


class RoPE2D:
    """Angle tables of 2D RoPE for a head width divisible by 4."""

    def __init__(self, base: float = 100.0):
        self.base = float(base)

    def angles(self, positions: torch.Tensor, head_dim: int, dtype: torch.dtype = torch.float32) -> Angles:
        """``(cos, sin)`` of shape ``(B|1, 1, N, head_dim)`` for ``positions`` ``(N, 2)`` or ``(B, N, 2)``."""
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs a head width divisible by 4, got {head_dim}")
        half = head_dim // 2
        inv_freq = 1.0 / self.base ** (
            torch.arange(0, half, 2, device=positions.device, dtype=torch.float32) / half
        )
        pos = positions.to(torch.float32)
        if pos.dim() == 2:
            pos = pos[None]
        # (B, N, 2, half/2): per axis angle; duplicated to fill each half as CroCo's cat(freqs, freqs).
        ang = pos[..., None] * inv_freq
        ang = torch.cat([ang, ang], dim=-1).flatten(-2)  # (B, N, head_dim): [y half | x half]
        return ang.cos()[:, None].to(dtype), ang.sin()[:, None].to(dtype)


def apply_rope(t: torch.Tensor, angles: Angles) -> torch.Tensor:
    """Rotate ``t`` ``(B, heads, N, D)`` by ``angles``: each quarter pair ``(a, b) -> (-b, a)``."""
    cos, sin = angles
    B, H, N, D = t.shape
    q = t.reshape(B, H, N, 2, 2, D // 4)
    rotated = torch.stack([-q[..., 1, :], q[..., 0, :]], dim=-2).reshape(B, H, N, D)
    return t * cos.to(t.dtype) + rotated * sin.to(t.dtype)
