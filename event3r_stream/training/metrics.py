"""Depth metrics: AbsRel after per-frame median scaling, and the constant-depth baseline.

A model has learned something only when its AbsRel is clearly below that of a constant depth on
the same frames (whose median-scaled AbsRel is ``mean |median(gt) - gt| / gt``).
"""

from __future__ import annotations

import torch


def abs_rel(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-frame AbsRel ``(B,)`` of ``pred`` scaled by ``median(gt)/median(pred)`` over ``valid``."""
    out = []
    for p, g, v in zip(pred.float(), gt.float(), valid.bool()):
        v = v & (g > 0) & torch.isfinite(g)
        if not v.any():
            out.append(torch.tensor(float("nan"), device=pred.device))
            continue
        pv, gv = p[v].clamp(min=1e-6), g[v]
        scaled = pv * (gv.median() / pv.median())
        out.append(((scaled - gv).abs() / gv).mean())
    return torch.stack(out)


def constant_depth_abs_rel(gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-frame AbsRel ``(B,)`` of a constant depth after median scaling."""
    return abs_rel(torch.ones_like(gt), gt, valid)
