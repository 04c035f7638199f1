"""Mapping DUSt3R / CroCo state dicts onto an :class:`~event3r_stream.model.Event3R`.

The spatial parts of ``base`` and ``dust3r-large`` carry DUSt3R's names and shapes, so the map is
by name: a source tensor is *consumed* when the model has a tensor of that name and shape, a
*mismatch* when the name exists with another shape (reported by name, not loaded), and *skipped*
(with the reason) otherwise. A CroCo checkpoint has no ``dec_blocks2``: the second decoder gets a
copy of ``dec_blocks``, as DUSt3R does. A ``module.`` prefix (DDP) is removed. Nothing else of
the checkpoint is read (its ``args`` string is never evaluated).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

SKIP_REASONS = {
    "patch_embed.": "RGB patch embedding: the temporal encoder and its bridge replace it",
    "mask_token": "CroCo's masking token, unused by DUSt3R and Event3R",
    "enc_pos_embed": "absolute position embedding (this model uses 2D RoPE)",
    "dec_pos_embed": "absolute position embedding (this model uses 2D RoPE)",
    "prediction_head.": "CroCo's pretraining pixel head",
}


@dataclass
class ImportReport:
    """What happened to every source tensor, and which model tensors kept their initialisation."""

    consumed: list[str] = field(default_factory=list)
    copied: list[str] = field(default_factory=list)  # dec_blocks2.* made from dec_blocks.*
    skipped: dict[str, str] = field(default_factory=dict)  # source key -> reason
    mismatched: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)  # key -> (source, model)
    kept: list[str] = field(default_factory=list)  # model keys the checkpoint did not provide

    def accounted(self) -> set[str]:
        """Every source key this report has a verdict for (copies excluded)."""
        return (set(self.consumed) | set(self.skipped) | set(self.mismatched)) - set(self.copied)

    def lines(self) -> list[str]:
        """A human-readable account, one line per tensor group."""
        out = [f"consumed {len(self.consumed)} tensors" + (f" ({len(self.copied)} of them dec_blocks2 copied "
                                                            "from dec_blocks)" if self.copied else "")]
        out += [f"skipped {k}: {why}" for k, why in sorted(self.skipped.items())]
        out += [f"shape mismatch {k}: checkpoint {src}, model {dst}" for k, (src, dst) in sorted(self.mismatched.items())]
        out.append(f"kept initialisation for {len(self.kept)} model tensors"
                   + (f" ({', '.join(sorted({k.split('.')[0] for k in self.kept}))})" if self.kept else ""))
        return out


def skip_reason(key: str) -> str:
    for prefix, why in SKIP_REASONS.items():
        if key.startswith(prefix):
            return why
    return "no tensor of that name in this model"


def map_dust3r_state(
    source: dict[str, torch.Tensor], target: dict[str, torch.Size | tuple[int, ...]]
) -> tuple[dict[str, torch.Tensor], ImportReport]:
    """Tensors of ``source`` to load into a model whose tensors are ``target`` (name -> shape)."""
    src = {k.removeprefix("module."): v for k, v in source.items()}
    report = ImportReport()
    if not any(k.startswith("dec_blocks2.") for k in src):
        for k in [k for k in src if k.startswith("dec_blocks.")]:
            twin = "dec_blocks2." + k.removeprefix("dec_blocks.")
            src[twin] = src[k]
            report.copied.append(twin)
    mapped: dict[str, torch.Tensor] = {}
    for key, value in src.items():
        if not isinstance(value, torch.Tensor):
            report.skipped[key] = f"not a tensor ({type(value).__name__})"
        elif key not in target:
            report.skipped[key] = skip_reason(key)
        elif tuple(value.shape) != tuple(target[key]):
            report.mismatched[key] = (list(value.shape), list(target[key]))
        else:
            mapped[key] = value
            report.consumed.append(key)
    report.kept = [k for k in target if k not in mapped]
    return mapped, report
