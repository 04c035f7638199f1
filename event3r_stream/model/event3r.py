"""Event3R: temporal encoder + CroCo/DUSt3R spatial encoder, two cross-attending decoders, heads.

Voxels ``(B, T, H, W)`` of two windows -> per view ``{"pts3d": (B,H,W,3), "conf": (B,H,W)}``,
both in view 1's camera frame (DUSt3R's ``pts3d`` / ``pts3d_in_other_view``).

The bridge from the temporal encoder (stride-8 tokens, 32 wide) to the stride-16 spatial encoder
(the paper leaves it open) is one of:

- ``conv`` (``tiny``): a strided conv stem on the voxels (strides 2, 4, 8); its stride-8 map is
  concatenated with the temporal encoder's centre-bin map and a 3x3 stride-2 convolution makes
  the stride-16 encoder tokens. The stem's maps are the fusion head's skips at strides 8/4/2.
  Convolutions learn much faster than a plain ViT on a 2-core CPU (shared/TRAINING-NOTES.md).
- ``merge`` (``base``, ``dust3r-large``): 2x2 patch merge of the stride-8 centre-bin tokens
  (``pixel_unshuffle``, channel ``c*4 + row*2 + col``) and ``Linear(4*C_e, enc_dim)``; everything
  after it has DUSt3R's names and shapes, so DUSt3R/CroCo weights fit.

Without the temporal encoder (ablation ``temporal.enabled = false``) the voxels go straight into
the spatial part: the conv stem alone, or a ``Conv2d(T, enc_dim, 16, 16)`` patch embedding.

Submodule names of the spatial part are DUSt3R's: ``enc_blocks``, ``enc_norm``, ``decoder_embed``,
``dec_blocks``, ``dec_blocks2``, ``dec_norm``, ``downstream_head1``, ``downstream_head2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import Block, DecoderBlock, LayerNorm
from .config import ModelConfig
from .heads import FusionHead, HookSkips, LinearHead, postprocess, tokens_to_map
from .rope import RoPE2D, grid_positions
from .temporal import TemporalEncoder

ViewOutput = dict[str, torch.Tensor]


@dataclass
class Encoded:
    """One batch of encoded windows: what the decoders and heads need, and the retrieval feature."""

    tokens: torch.Tensor  # (B, N, enc_dim) after enc_norm, stride-16 grid, row-major
    grid: tuple[int, int]  # (h, w) of the stride-16 token grid
    size: tuple[int, int]  # (H, W) input pixels
    skips: list[torch.Tensor]  # stem skip maps, strides 8, 4, 2 (empty for the merge bridge)
    bins: torch.Tensor | None = None  # temporal encoder's per-bin features (B, N8, T, C_e)

    def take(self, index: torch.Tensor | slice) -> Encoded:
        """The samples ``index`` of the batch."""
        return Encoded(self.tokens[index], self.grid, self.size, [s[index] for s in self.skips],
                       None if self.bins is None else self.bins[index])

    @staticmethod
    def cat(parts: list[Encoded]) -> Encoded:
        """Concatenate batches of the same grid."""
        first = parts[0]
        return Encoded(
            torch.cat([p.tokens for p in parts]), first.grid, first.size,
            [torch.cat(s) for s in zip(*[p.skips for p in parts])],
            None if first.bins is None else torch.cat([p.bins for p in parts]),
        )


def signed_log1p(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) log(1 + |x|)``: compresses event counts of very different rates alike."""
    return torch.sign(x) * torch.log1p(x.abs())


class ConvStem(nn.Module):
    """Stride-2 stages (3x3 conv s2, ReLU, 3x3 conv, ReLU); returns every stage's map."""

    def __init__(self, in_ch: int, channels: list[int]):
        super().__init__()
        stages, c_prev = [], in_ch
        for c in channels:
            stages.append(nn.Sequential(
                nn.Conv2d(c_prev, c, 3, stride=2, padding=1), nn.ReLU(inplace=True),
                nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
            ))
            c_prev = c
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        maps = []
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        return maps


class ConvBridge(nn.Module):
    """Conv stem fused with the temporal encoder's centre-bin map at stride 8 -> stride-16 tokens."""

    def __init__(self, bins: int, stem_channels: list[int], te_dim: int, enc_dim: int):
        super().__init__()
        self.stem = ConvStem(bins, stem_channels)
        self.fused_channels = stem_channels[-1] + te_dim
        self.proj = nn.Conv2d(self.fused_channels, enc_dim, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor, te_map: torch.Tensor | None) -> tuple[torch.Tensor, list[torch.Tensor]]:
        maps = self.stem(x)
        s8 = maps[-1] if te_map is None else torch.cat([maps[-1], te_map], dim=1)
        skips = [s8] + maps[-2::-1]  # strides 8, 4, 2
        return self.proj(s8).flatten(2).transpose(1, 2), skips


class MergeBridge(nn.Module):
    """2x2 patch merge of stride-8 temporal tokens and a linear map to the encoder width."""

    def __init__(self, te_dim: int, enc_dim: int):
        super().__init__()
        self.proj = nn.Linear(4 * te_dim, enc_dim)

    def forward(self, te_map: torch.Tensor) -> torch.Tensor:
        return self.proj(F.pixel_unshuffle(te_map, 2).flatten(2).transpose(1, 2))


class PatchEmbed(nn.Module):
    """``Conv2d(T, enc_dim, p, stride p)`` on the voxels (the no-temporal-encoder ablation)."""

    def __init__(self, bins: int, enc_dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(bins, enc_dim, patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Event3R(nn.Module):
    """The two-view model; see the module docstring for the parts."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        c = self.config = config
        self.rope = RoPE2D(c.rope_base)
        self.temporal = (
            TemporalEncoder(c.bins, c.te_patch, c.te_dim, c.te_depth, c.te_heads, c.te_mlp_ratio)
            if c.temporal else None
        )
        te_dim = c.te_dim if c.temporal else 0
        if c.bridge == "conv":
            self.bridge = ConvBridge(c.bins, list(c.stem_channels), te_dim, c.enc_dim)
            skip_channels = [self.bridge.fused_channels, *reversed(c.stem_channels[:-1])]
        elif c.temporal:
            self.bridge = MergeBridge(c.te_dim, c.enc_dim)
            skip_channels = []
        else:
            self.patch_embed = PatchEmbed(c.bins, c.enc_dim, c.patch)
            skip_channels = []
        self.enc_blocks = nn.ModuleList(Block(c.enc_dim, c.enc_heads, c.enc_mlp_ratio) for _ in range(c.enc_depth))
        self.enc_norm = LayerNorm(c.enc_dim)
        self.decoder_embed = nn.Linear(c.enc_dim, c.dec_dim)
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(c.dec_dim, c.dec_heads, c.dec_mlp_ratio) for _ in range(c.dec_depth))
        self.dec_blocks2 = nn.ModuleList(
            DecoderBlock(c.dec_dim, c.dec_heads, c.dec_mlp_ratio) for _ in range(c.dec_depth))
        self.dec_norm = LayerNorm(c.dec_dim)
        self.downstream_head1 = self._make_head(skip_channels)
        self.downstream_head2 = self._make_head(skip_channels)
        self.apply(_init_weights)
        for head in (self.downstream_head1, self.downstream_head2):
            _init_depth_bias(head)

    def _make_head(self, skip_channels: list[int]) -> nn.Module:
        c = self.config
        if c.head == "linear":
            return LinearHead(c.dec_dim, c.patch)
        hooks = None
        if c.bridge != "conv":
            dims = [c.enc_dim if k == 0 else c.dec_dim for k in c.head_hooks]
            hooks = HookSkips(list(c.head_hooks), dims, list(c.head_channels[1:]))
            skip_channels = list(c.head_channels[1:])
        return FusionHead(c.dec_dim, c.patch, list(c.head_channels), skip_channels, hooks)

    # -- encoder -------------------------------------------------------------------------------

    def encode(self, vox: torch.Tensor, keep_bins: bool = False) -> Encoded:
        """Encode ``vox`` ``(B, T, H, W)``; ``keep_bins`` also returns the per-bin features (MBM)."""
        c = self.config
        B, T, H, W = vox.shape
        if T != c.bins:
            raise ValueError(f"model {c.name!r} takes {c.bins} time bins, got {T}")
        if H % c.patch or W % c.patch:
            raise ValueError(f"input {W}x{H} is not a multiple of the patch size {c.patch}")
        x = self.prepare(vox)
        bins = te_map = None
        if self.temporal is not None:
            if keep_bins:
                bins = self.temporal(x)
                centre = bins[:, :, self.temporal.centre_bin]
            else:
                centre = self.temporal.centre_features(x)
            te_map = tokens_to_map(centre, self.temporal.grid(H, W))
        skips: list[torch.Tensor] = []
        if c.bridge == "conv":
            tokens, skips = self.bridge(x, te_map)
        elif te_map is not None:
            tokens = self.bridge(te_map)
        else:
            tokens = self.patch_embed(x)
        grid = (H // c.patch, W // c.patch)
        angles = self.rope.angles(grid_positions(*grid, device=vox.device), c.enc_dim // c.enc_heads, tokens.dtype)
        for blk in self.enc_blocks:
            tokens = blk(tokens, angles)
        return Encoded(self.enc_norm(tokens), grid, (H, W), skips, bins)

    def prepare(self, vox: torch.Tensor) -> torch.Tensor:
        """The input transform of the config applied to raw voxels (what the encoders see)."""
        return signed_log1p(vox) if self.config.input_transform == "log1p" else vox

    # -- decoder and heads ---------------------------------------------------------------------

    def decode(self, e1: Encoded, e2: Encoded) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """DUSt3R ``_decoder``: per layer ``f1 = dec_blocks[l](f1, f2)``, ``f2 = dec_blocks2[l](f2, f1)``.

        Returns both views' output lists ``[encoder tokens, layer 1, ..., layer L (dec_norm)]``.
        """
        c = self.config
        angles = self.rope.angles(grid_positions(*e1.grid, device=e1.tokens.device), c.dec_dim // c.dec_heads,
                                  e1.tokens.dtype)
        out1, out2 = [e1.tokens], [e2.tokens]
        f1, f2 = self.decoder_embed(e1.tokens), self.decoder_embed(e2.tokens)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2):
            f1, f2 = blk1(f1, f2, angles, angles), blk2(f2, f1, angles, angles)
            out1.append(f1)
            out2.append(f2)
        out1[-1], out2[-1] = self.dec_norm(out1[-1]), self.dec_norm(out2[-1])
        return out1, out2

    def pair(self, e1: Encoded, e2: Encoded) -> tuple[ViewOutput, ViewOutput]:
        """Both views' pointmaps (in view 1's frame) and confidences from two encodings."""
        d1, d2 = self.decode(e1, e2)
        r1 = self.downstream_head1(d1, e1.grid, e1.skips)
        r2 = self.downstream_head2(d2, e2.grid, e2.skips)
        return postprocess(r1), postprocess(r2)

    def forward(self, vox1: torch.Tensor, vox2: torch.Tensor) -> tuple[ViewOutput, ViewOutput]:
        """``vox1``, ``vox2`` ``(B, T, H, W)`` -> (view 1 output, view 2 output in view 1's frame)."""
        e1, e2 = self.encode_views(vox1, vox2)
        return self.pair(e1, e2)

    def encode_views(self, vox1: torch.Tensor, vox2: torch.Tensor, keep_bins: bool = False) -> tuple[Encoded, Encoded]:
        """Encode two views in one batched pass (same shapes required)."""
        B = vox1.shape[0]
        both = self.encode(torch.cat([vox1, vox2]), keep_bins)
        return both.take(slice(0, B)), both.take(slice(B, None))

    @staticmethod
    def descriptor(enc: Encoded) -> torch.Tensor:
        """Global retrieval descriptor ``(B, enc_dim)``: L2-normalized mean of the encoder tokens."""
        return F.normalize(enc.tokens.float().mean(dim=1), dim=-1)


def _init_weights(m: nn.Module) -> None:
    """CroCo's initialisation: xavier-uniform linear layers, zero biases, unit LayerNorms."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


def _init_depth_bias(head: nn.Module) -> None:
    """Start every pixel at positive z (a fronto-parallel guess) instead of at the origin."""
    last = head.proj if isinstance(head, LinearHead) else head.out
    r2 = last.bias.shape[0] // 4
    with torch.no_grad():
        last.bias[2 * r2 : 3 * r2] = 1.0


def build_model(config: ModelConfig | dict) -> Event3R:
    """An :class:`Event3R` from a :class:`ModelConfig` or its nested dict form."""
    return Event3R(config if isinstance(config, ModelConfig) else ModelConfig.from_dict(config))
