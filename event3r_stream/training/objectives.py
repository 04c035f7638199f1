"""The two training stages as modules ``forward(batch) -> (loss, logged terms)``.

- :class:`PretrainObjective` (stage 1): MBM on unlabeled windows; only the temporal encoder and
  the MBM decoder learn (everything else is frozen, so DDP sees only those parameters).
- :class:`FinetuneObjective` (stage 2): DUSt3R's confidence-weighted 3D regression on both
  views, optionally a scale-invariant log-depth term on view 1 (``depth_weight``), plus
  ``alpha L_MBM + lambda1 L_contrastive + lambda2 L_consistency`` when MBM is on (the paper's
  joint loss); the clean temporal-encoder pass is shared with the main forward.

Batches are dicts as ARCHITECTURE.md "Internal interfaces" gives them, already on the device.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..model.event3r import Event3R
from .augment import EventAugment
from .losses import conf_regr3d_loss, correspondence_loss, scale_invariant_depth_loss
from .mbm import MaskedBinModeling

Logs = dict[str, torch.Tensor]


@dataclass(frozen=True)
class LossWeights:
    """Config table ``[loss]``: DUSt3R's confidence alpha and the MBM weights of the paper."""

    conf_alpha: float = 0.2
    mbm_alpha: float = 0.1  # weight of L_MBM in fine-tuning (1 in pretraining)
    lambda1: float = 1.0  # contrastive
    lambda2: float = 1.0  # consistency
    depth_weight: float = 0.0  # scale-invariant log-depth term on view 1 (0: DUSt3R's loss alone)
    correspondence_weight: float = 0.0  # view 2's points projected into view 1 (0: none)

    def mbm_total(self, terms: Logs, alpha: float) -> torch.Tensor:
        return alpha * terms["mbm"] + self.lambda1 * terms["contrastive"] + self.lambda2 * terms["consistency"]


def both_views(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The batch's windows stacked ``(2B, T, H, W)`` (view 1s, then view 2s)."""
    return torch.cat([batch["vox1"], batch["vox2"]]) if "vox2" in batch else batch["vox1"]


class PretrainObjective(nn.Module):
    """Stage 1: Masked Bin Modeling of the temporal encoder."""

    def __init__(self, model: Event3R, mbm: MaskedBinModeling, weights: LossWeights, augment: EventAugment):
        super().__init__()
        if model.temporal is None:
            raise ValueError("MBM pretraining needs a model with a temporal encoder")
        self.model, self.mbm, self.weights, self.augment = model, mbm, weights, augment
        for p in model.parameters():
            p.requires_grad_(False)
        for p in model.temporal.parameters():
            p.requires_grad_(True)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Logs]:
        vox = both_views(batch)
        x, x_aug = self.model.prepare(vox), self.model.prepare(self.augment(vox))
        terms = self.mbm.losses(self.model.temporal, x, x_aug)
        loss = self.weights.mbm_total(terms, 1.0)
        return loss, {k: v.detach() for k, v in terms.items()}


class FinetuneObjective(nn.Module):
    """Stage 2: 3D regression with confidence, MBM as an auxiliary loss when ``mbm`` is given."""

    def __init__(self, model: Event3R, mbm: MaskedBinModeling | None, weights: LossWeights, augment: EventAugment):
        super().__init__()
        if mbm is not None and model.temporal is None:
            raise ValueError("MBM terms need a model with a temporal encoder")
        self.model, self.mbm, self.weights, self.augment = model, mbm, weights, augment

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Logs]:
        e1, e2 = self.model.encode_views(batch["vox1"], batch["vox2"], keep_bins=self.mbm is not None)
        out1, out2 = self.model.pair(e1, e2)
        loss, logs = conf_regr3d_loss(out1, out2, batch, self.weights.conf_alpha)
        logs["conf_loss"] = loss.detach()
        if self.weights.depth_weight:
            silog = scale_invariant_depth_loss(out1["pts3d"][..., 2], batch["depth1"], batch["valid1"])
            loss = loss + self.weights.depth_weight * silog
            logs["silog"] = silog.detach()
        if self.weights.correspondence_weight:
            corr = correspondence_loss(out2["pts3d"], batch["pts2"], batch["valid2"], batch["K"])
            loss = loss + self.weights.correspondence_weight * corr
            logs["corr"] = corr.detach()
        if self.mbm is not None:
            vox = both_views(batch)
            terms = self.mbm.losses(
                self.model.temporal, self.model.prepare(vox), self.model.prepare(self.augment(vox)),
                clean=torch.cat([e1.bins, e2.bins]),
            )
            loss = loss + self.weights.mbm_total(terms, self.weights.mbm_alpha)
            logs.update({k: v.detach() for k, v in terms.items()})
        return loss, logs
