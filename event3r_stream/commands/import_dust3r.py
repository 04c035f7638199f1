"""``event3r-stream import-dust3r CKPT.pth --config base|dust3r-large --out init.pt``.

Reads a DUSt3R or CroCo checkpoint with ``torch.load(weights_only=True)``, takes its ``['model']``
state dict (the ``args`` string is never evaluated), maps encoder, decoders and heads into a
freshly initialised Event3R of the chosen config and writes an Event3R checkpoint (hash beside
it) for ``train --init``. Every source tensor is reported as consumed, skipped (with the reason)
or mismatched (by name, with both shapes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..errors import InputError
from ..model.config import load_model_config
from ..model.dust3r import map_dust3r_state
from ..model.event3r import Event3R
from ..training.checkpoint import save_checkpoint

HELP = "initialise an Event3R model from a DUSt3R/CroCo checkpoint"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", type=Path, help="DUSt3R or CroCo .pth file")
    p.add_argument("--config", default="dust3r-large", help="model config name or TOML file (default dust3r-large)")
    p.add_argument("--out", type=Path, required=True, help="Event3R checkpoint to write")
    p.add_argument("--strict", action="store_true", help="fail on any shape mismatch")


def load_weights_only(path: Path) -> object:
    """``torch.load(weights_only=True)`` that also accepts the ``argparse.Namespace`` DUSt3R and
    CroCo store their arguments in (it only holds attributes; nothing of it is evaluated)."""
    safe = [argparse.Namespace]
    scoped = getattr(torch.serialization, "safe_globals", None)  # torch >= 2.5
    if scoped is None:
        torch.serialization.add_safe_globals(safe)
        return torch.load(path, map_location="cpu", weights_only=True)
    with scoped(safe):
        return torch.load(path, map_location="cpu", weights_only=True)


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The ``['model']`` state dict of a DUSt3R/CroCo checkpoint (or a bare state dict)."""
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        data = load_weights_only(path)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is bad input
        raise InputError(path, f"cannot be read with weights_only=True ({type(exc).__name__}: {exc})") from None
    state = data.get("model", data) if isinstance(data, dict) else None
    if not isinstance(state, dict) or not state:
        raise InputError(path, "no state dict (expected a dict with a 'model' entry)")
    return state


def run(args: argparse.Namespace) -> int:
    source = read_state_dict(args.checkpoint)
    config = load_model_config(args.config)
    model = Event3R(config)
    target = {k: v.shape for k, v in model.state_dict().items()}
    mapped, report = map_dust3r_state(source, target)
    for line in report.lines():
        print(line)
    if args.strict and report.mismatched:
        raise InputError(args.checkpoint, f"{len(report.mismatched)} shape mismatches (see above)")
    if not report.consumed:
        raise InputError(args.checkpoint, f"no tensor fits model config {config.name!r}")
    model.load_state_dict(mapped, strict=False)
    digest = save_checkpoint(args.out, {
        "model_config": config.to_dict(), "model": model.state_dict(), "step": 0,
        "metrics": {}, "source": {"file": args.checkpoint.name, "consumed": len(report.consumed),
                                  "skipped": len(report.skipped), "mismatched": len(report.mismatched)},
    })
    print(f"wrote {args.out} (sha256 {digest})")
    return 0
