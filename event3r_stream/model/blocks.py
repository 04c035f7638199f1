"""Transformer building blocks of the CroCo/DUSt3R backbone, with DUSt3R's parameter names.

Pre-norm blocks (``x += attn(LN(x)); x += mlp(LN(x))``), LayerNorm eps 1e-6, GELU MLPs, one
``qkv`` Linear whose output is ordered ``[q; k; v]`` (each ``heads x head_dim``), and 2D RoPE on
queries and keys. The names (``norm1``, ``attn.qkv``, ``attn.proj``, ``cross_attn.projq`` ...,
``norm_y``, ``mlp.fc1``) are DUSt3R's, so its state dicts load without renaming.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from .rope import Angles, apply_rope

LayerNorm = partial(nn.LayerNorm, eps=1e-6)


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))``."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, heads*d) -> (B, heads, N, d)."""
    B, N, C = x.shape
    return x.view(B, N, heads, C // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, N, d) -> (B, N, heads*d)."""
    B, H, N, d = x.shape
    return x.transpose(1, 2).reshape(B, N, H * d)


class Attention(nn.Module):
    """Multi-head self-attention; ``pos`` (RoPE angles) rotates q and k when given."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, pos: Angles | None = None, query: int | None = None) -> torch.Tensor:
        """``query`` restricts the output to that one token (all tokens still serve as keys)."""
        B, N, C = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        v = qkv[2]
        if pos is not None:  # q and k rotated in one call
            q, k = apply_rope(qkv[:2].reshape(2 * B, self.heads, N, -1), pos).view(2, B, self.heads, N, -1)
        else:
            q, k = qkv[0], qkv[1]
        if query is not None:
            q = q[:, :, query : query + 1]
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Multi-head attention of queries ``x`` on keys/values ``y`` (RoPE with each side's positions)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self, x: torch.Tensor, y: torch.Tensor, xpos: Angles | None, ypos: Angles | None
    ) -> torch.Tensor:
        q = split_heads(self.projq(x), self.heads)
        k = split_heads(self.projk(y), self.heads)
        v = split_heads(self.projv(y), self.heads)
        if xpos is not None:
            q, k = apply_rope(q, xpos), apply_rope(k, ypos)
        return self.proj(merge_heads(F.scaled_dot_product_attention(q, k, v)))


class Block(nn.Module):
    """Pre-norm ViT block (CroCo ``Block``)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: Angles | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """CroCo ``DecoderBlock``: self-attention, cross-attention on the other view, MLP; all pre-norm."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.cross_attn = CrossAttention(dim, heads)
        self.norm2 = LayerNorm(dim)
        self.norm3 = LayerNorm(dim)
        self.norm_y = LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(
        self, x: torch.Tensor, y: torch.Tensor, xpos: Angles | None, ypos: Angles | None
    ) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), xpos)
        y_ = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y_, xpos, ypos)
        return x + self.mlp(self.norm3(x))
