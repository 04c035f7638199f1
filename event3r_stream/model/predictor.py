"""Inference: a loaded Event3R that turns pairs of voxel grids into pointmaps, confidence, depth.

Both orders of a pair come out of one call (the runner needs each view in its own frame and in
the other's): the two windows are encoded once, and the decoders and heads run on the batch
``[(1, 2), (2, 1)]``. Keyframes can be encoded once and reused (:meth:`Predictor.encode`,
:meth:`Predictor.predict_encoded`). Everything runs under ``torch.inference_mode``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .config import ModelConfig
from .event3r import Encoded, Event3R

Voxels = np.ndarray | torch.Tensor


def pick_device(device: str | torch.device | None = "auto") -> torch.device:
    """``"auto"``/None: CUDA when present, else CPU."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass
class PairPrediction:
    """Outputs for a batch of pairs (view 1 = first argument), float32, batch first.

    ``pts1``/``conf1``: view 1 in its own frame; ``pts2_in_1``/``conf2_in_1``: view 2 in view 1's
    frame (order 1-2). ``pts2``/``conf2``: view 2 in its own frame; ``pts1_in_2``/``conf1_in_2``:
    view 1 in view 2's frame (order 2-1). ``depth1``, ``depth2``: z of ``pts1``, ``pts2``.
    """

    pts1: torch.Tensor
    conf1: torch.Tensor
    pts2_in_1: torch.Tensor
    conf2_in_1: torch.Tensor
    pts2: torch.Tensor
    conf2: torch.Tensor
    pts1_in_2: torch.Tensor
    conf1_in_2: torch.Tensor

    @property
    def depth1(self) -> torch.Tensor:
        return self.pts1[..., 2]

    @property
    def depth2(self) -> torch.Tensor:
        return self.pts2[..., 2]

    def numpy(self) -> dict[str, np.ndarray]:
        """All fields (and both depths) as CPU numpy arrays."""
        out = {f.name: getattr(self, f.name).cpu().numpy() for f in fields(self)}
        out["depth1"], out["depth2"] = out["pts1"][..., 2], out["pts2"][..., 2]
        return out


class Predictor:
    """An :class:`Event3R` in evaluation mode on one device."""

    def __init__(self, model: Event3R, device: str | torch.device | None = "auto", autocast: bool | None = None,
                 compile: bool = False):
        """``autocast``: bf16 autocast (default: on CUDA with bf16 support, off on CPU).

        ``compile``: ``torch.compile`` the encoder and the pair decoder (on this CPU about 3x
        faster per pair after a start-up compile of minutes; inductor caches it across runs).
        """
        self.device = pick_device(device)
        self.model = model.to(self.device).eval()
        self.config: ModelConfig = model.config
        if autocast is None:
            autocast = self.device.type == "cuda" and torch.cuda.is_bf16_supported()
        self.autocast = autocast
        if self.device.type == "cpu":
            torch.set_flush_denormal(True)  # denormal floats slow CPU kernels down many times
        self._encode, self._pair = model.encode, model.pair
        if compile:
            self._encode, self._pair = torch.compile(model.encode), torch.compile(model.pair)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device | None = "auto",
                        sha256: str | None = None) -> Predictor:
        """Load a checkpoint (weights only, SHA-256 checked) with the config stored in it."""
        data = load_checkpoint(path, sha256=sha256)
        model = Event3R(ModelConfig.from_dict(data["model_config"]))
        model.load_state_dict(data["model"])
        return cls(model, device)

    def _batch(self, vox: Voxels) -> torch.Tensor:
        v = torch.as_tensor(vox, dtype=torch.float32)
        if v.dim() == 3:
            v = v[None]
        c = self.config
        if v.dim() != 4 or v.shape[1] != c.bins:
            raise ValueError(f"voxels must be (T, H, W) or (B, T, H, W) with T = {c.bins}, got {tuple(v.shape)}")
        if v.shape[2] % c.patch or v.shape[3] % c.patch:
            raise ValueError(f"voxel grid {v.shape[3]}x{v.shape[2]} is not a multiple of the patch size {c.patch}")
        return v.to(self.device, non_blocking=True)

    def _amp(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.autocast)

    @torch.inference_mode()
    def encode(self, vox: Voxels) -> Encoded:
        """Encode windows ``(T,H,W)`` or ``(B,T,H,W)`` once, e.g. a keyframe to pair many times."""
        with self._amp():
            return self._encode(self._batch(vox))

    @torch.inference_mode()
    def descriptor(self, enc: Encoded) -> torch.Tensor:
        """Global retrieval descriptor ``(B, D)`` (unit norm) of encoded windows."""
        return self.model.descriptor(enc)

    @torch.inference_mode()
    def predict_encoded(self, e1: Encoded, e2: Encoded) -> PairPrediction:
        """Both orders of the pairs ``(e1[i], e2[i])``."""
        B = e1.tokens.shape[0]
        with self._amp():
            first, second = self._pair(Encoded.cat([e1, e2]), Encoded.cat([e2, e1]))
        return PairPrediction(
            pts1=first["pts3d"][:B], conf1=first["conf"][:B],
            pts2_in_1=second["pts3d"][:B], conf2_in_1=second["conf"][:B],
            pts2=first["pts3d"][B:], conf2=first["conf"][B:],
            pts1_in_2=second["pts3d"][B:], conf1_in_2=second["conf"][B:],
        )

    @torch.inference_mode()
    def predict(self, vox1: Voxels, vox2: Voxels) -> PairPrediction:
        """Both orders of the pairs ``(vox1[i], vox2[i])``; one encoder pass for both windows."""
        v1, v2 = self._batch(vox1), self._batch(vox2)
        if v1.shape != v2.shape:
            raise ValueError(f"pair of different shapes {tuple(v1.shape)} and {tuple(v2.shape)}")
        with self._amp():
            both = self._encode(torch.cat([v1, v2]))
        B = v1.shape[0]
        return self.predict_encoded(both.take(slice(0, B)), both.take(slice(B, None)))
