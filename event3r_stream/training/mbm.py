"""Masked Bin Modeling (MBM): self-supervision of the temporal encoder on unlabeled windows.

Three terms (paper, Sec. "Masked Bin Modeling"), computed from three temporal-encoder passes:

- **reconstruction** ``L_MBM``: per sample 1..``max_bins`` bins are chosen and, in a fraction
  ``mask_ratio`` of the patches, their embeddings are replaced by the mask token (the mask
  ``M_t`` of the paper, bin-level); a lightweight decoder (one temporal transformer layer and a
  linear map) predicts those bins' features from the masked pass; L1 against the clean pass's
  features of the same bins, stop-gradient and layer-normalized (so shrinking features does not
  lower the loss).
- **contrastive** ``L_contrastive``: InfoNCE with cosine similarity and temperature ``tau`` over
  ``patches`` random patches x all bins per sample: the positive of feature ``f_{i,t}`` (clean)
  is the same patch and bin under event augmentation; the other patches and bins of that sample
  are the negatives (the denominator sums over ``j, t''``). This also keeps features from
  collapsing, which the two other terms alone would reward.
- **consistency** ``L_consistency``: mean squared difference of the clean and augmented features.

The total is ``L_MBM + lambda1 L_contrastive + lambda2 L_consistency`` (pretraining) and enters
fine-tuning as ``alpha L_MBM + lambda1 L_contrastive + lambda2 L_consistency``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..model.blocks import Block, LayerNorm
from ..model.temporal import TemporalEncoder


@dataclass(frozen=True)
class MBMSettings:
    """Config table ``[mbm]``."""

    mask_ratio: float = 0.75
    max_bins: int = 2
    patches: int = 64
    tau: float = 0.1
    decoder_heads: int = 4
    crop: float = 1.0  # side fraction of the patch grid the MBM passes see (a random window)


class MaskedBinModeling(nn.Module):
    """The MBM decoder and losses for one :class:`TemporalEncoder`."""

    def __init__(self, te: TemporalEncoder, settings: MBMSettings = MBMSettings()):
        super().__init__()
        if not 1 <= settings.max_bins < te.bins:
            raise ValueError(f"mbm.max_bins must be in [1, {te.bins - 1}], got {settings.max_bins}")
        self.settings = settings
        self.bins = te.bins
        self.decoder = Block(te.dim, settings.decoder_heads, mlp_ratio=2.0)
        self.decoder_norm = LayerNorm(te.dim)
        self.predict = nn.Linear(te.dim, te.dim)

    def sample_mask(self, B: int, N: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(B, N, T)`` bool: for each sample 1..max_bins bins, hidden in ``mask_ratio`` of the patches."""
        T, s = self.bins, self.settings
        count = torch.randint(1, s.max_bins + 1, (B, 1), device=device, generator=generator)
        rank = torch.rand(B, T, device=device, generator=generator).argsort(dim=1).argsort(dim=1)
        chosen = rank < count  # (B, T): `count` random bins
        patches = torch.rand(B, N, 1, device=device, generator=generator) < s.mask_ratio
        return chosen[:, None, :] & patches

    def reconstruct(self, masked: torch.Tensor) -> torch.Tensor:
        """Decoder: masked-pass features ``(B, N, T, C)`` -> predicted features, same shape."""
        B, N, T, C = masked.shape
        x = self.decoder(masked.reshape(B * N, T, C))
        return self.predict(self.decoder_norm(x)).view(B, N, T, C)

    def losses(
        self, te: TemporalEncoder, x: torch.Tensor, x_aug: torch.Tensor, clean: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """The three MBM terms for model inputs ``x`` and their augmentation ``x_aug`` ``(B,T,H,W)``.

        ``clean`` are ``te(x)``'s per-bin features when the caller already has them (fine-tuning).
        """
        x, x_aug, clean = self.crop(te, x, x_aug, clean, generator)
        if clean is None:
            clean = te(x)
        B, N, T, C = clean.shape
        mask = self.sample_mask(B, N, x.device, generator)
        pred = self.reconstruct(te(x, mask))
        target = F.layer_norm(clean.detach().float(), (C,))
        recon = (pred.float() - target).abs().mean(dim=-1)[mask].mean()
        aug = te(x_aug)
        consistency = (clean.float() - aug.float()).square().mean()
        return {"mbm": recon, "contrastive": self.info_nce(clean, aug, generator), "consistency": consistency}

    def crop(
        self, te: TemporalEncoder, x: torch.Tensor, x_aug: torch.Tensor, clean: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """A random patch-aligned window of ``crop`` of each side (the same for the whole batch).

        The temporal encoder works patch by patch, so the clean features of the window are
        exactly the window of the full clean features: the MBM passes cost only the window.
        """
        gh, gw = te.grid(x.shape[-2], x.shape[-1])
        ch, cw = max(1, round(gh * self.settings.crop)), max(1, round(gw * self.settings.crop))
        if (ch, cw) == (gh, gw):
            return x, x_aug, clean
        y0 = int(torch.randint(0, gh - ch + 1, (1,), generator=generator, device=x.device))
        x0 = int(torch.randint(0, gw - cw + 1, (1,), generator=generator, device=x.device))
        p = te.patch
        rows, cols = slice(y0 * p, (y0 + ch) * p), slice(x0 * p, (x0 + cw) * p)
        if clean is not None:
            B, _, T, C = clean.shape
            clean = clean.view(B, gh, gw, T, C)[:, y0 : y0 + ch, x0 : x0 + cw].reshape(B, ch * cw, T, C)
        return x[..., rows, cols], x_aug[..., rows, cols], clean

    def info_nce(self, clean: torch.Tensor, aug: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """InfoNCE over ``patches`` random patches x T bins per sample, positives at the same place."""
        B, N, T, C = clean.shape
        P = min(self.settings.patches, N)
        idx = torch.rand(B, N, device=clean.device, generator=generator).argsort(dim=1)[:, :P]
        take = idx[:, :, None, None].expand(B, P, T, C)
        a = F.normalize(torch.take_along_dim(clean, take, dim=1).reshape(B, P * T, C).float(), dim=-1)
        k = F.normalize(torch.take_along_dim(aug, take, dim=1).reshape(B, P * T, C).float(), dim=-1)
        logits = a @ k.transpose(1, 2) / self.settings.tau
        labels = torch.arange(P * T, device=clean.device).expand(B, -1)
        return F.cross_entropy(logits.reshape(B * P * T, P * T), labels.reshape(-1))
