"""Training configuration: ``configs/train/*.toml`` as one validated dataclass.

Tables: ``[optim]`` (lr, min_lr_ratio, weight_decay, betas, warmup_steps, grad_clip),
``[loop]`` (batch_size, steps, minutes, log_every, val_every, val_batches, val_fraction,
ckpt_every, workers, seed), ``[loss]`` (:class:`~.objectives.LossWeights` plus swap_prob,
hflip_prob, mbm = on/off), ``[mbm]`` (:class:`~.mbm.MBMSettings`), ``[augment]``
(:class:`~.augment.EventAugment`). Top level: ``stage`` ("pretrain" | "finetune"), ``model``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from ..config import build, load_config
from ..errors import InputError
from .augment import EventAugment
from .mbm import MBMSettings
from .objectives import LossWeights

STAGES = ("pretrain", "finetune")


@dataclass(frozen=True)
class Optim:
    lr: float = 3e-4
    min_lr_ratio: float = 0.02
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 100
    grad_clip: float = 1.0


@dataclass(frozen=True)
class Loop:
    batch_size: int = 8
    steps: int = 0  # 0: no step limit (then minutes must be set)
    minutes: float = 0.0  # 0: no time limit
    log_every: int = 10
    val_every: int = 250
    val_batches: int = 8
    val_fraction: float = 0.05  # held out of --data when no --val is given
    ckpt_every: int = 500
    workers: int = 0
    seed: int = 0
    # 0: uniform draws. > 0: pairs drawn with probability proportional to their parallax
    # (baseline / depth) clipped to [0.02, parallax_cap], so that translation is seen often
    # (the simulated pairs' median parallax is 0.05: a model may learn to predict none).
    parallax_cap: float = 0.0


@dataclass(frozen=True)
class Pairing:
    """Batch-level geometric augmentation of labeled pairs (part of table ``[loss]``)."""

    swap_prob: float = 0.5  # DUSt3R's symmetrized pairs: each sample seen in both orders
    hflip_prob: float = 0.5
    mbm: bool = True  # MBM terms during fine-tuning


@dataclass(frozen=True)
class TrainConfig:
    stage: str = "finetune"
    model: str = "tiny"
    optim: Optim = field(default_factory=Optim)
    loop: Loop = field(default_factory=Loop)
    loss: LossWeights = field(default_factory=LossWeights)
    pairing: Pairing = field(default_factory=Pairing)
    mbm: MBMSettings = field(default_factory=MBMSettings)
    augment: EventAugment = field(default_factory=EventAugment)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["loss"].update(d.pop("pairing"))
        return d


def train_config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Parse the nested TOML form; unknown tables and keys are errors."""
    data = dict(data)
    loss = dict(data.pop("loss", {}))
    pairing = {k: loss.pop(k) for k in [f.name for f in fields(Pairing)] if k in loss}
    out: dict[str, Any] = {
        "loss": build(LossWeights, loss, "loss"),
        "pairing": build(Pairing, pairing, "loss"),
    }
    for name, cls in (("optim", Optim), ("loop", Loop), ("mbm", MBMSettings), ("augment", EventAugment)):
        out[name] = build(cls, data.pop(name, {}), name)
    for key in ("stage", "model"):
        if key in data:
            out[key] = str(data.pop(key))
    if data:
        raise ValueError(f"unknown table(s) or key(s): {', '.join(sorted(data))}")
    cfg = TrainConfig(**out)
    if cfg.stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {cfg.stage!r}")
    return cfg


def load_train_config(name_or_path: str | Path) -> TrainConfig:
    """A shipped train config (``pretrain``, ``finetune``, ...) or a TOML file, validated."""
    data = load_config("train", name_or_path)
    try:
        return train_config_from_dict(data)
    except (ValueError, TypeError) as exc:
        raise InputError(str(name_or_path), str(exc)) from None
