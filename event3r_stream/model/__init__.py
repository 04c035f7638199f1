"""The Event3R model: temporal encoder, CroCo/DUSt3R spatial backbone, heads, inference.

Public API: :class:`ModelConfig` / :func:`load_model_config` (``configs/model/*.toml``),
:class:`Event3R` / :func:`build_model`, :class:`Encoded` (an encoded window batch with its
retrieval descriptor via :meth:`Event3R.descriptor`), :class:`Predictor` and
:class:`PairPrediction` (both orders of a pair), :func:`load_checkpoint`.
"""

from .checkpoint import load_checkpoint
from .config import ModelConfig, load_model_config
from .event3r import Encoded, Event3R, build_model
from .predictor import PairPrediction, Predictor, pick_device

__all__ = [
    "Encoded", "Event3R", "ModelConfig", "PairPrediction", "Predictor", "build_model",
    "load_checkpoint", "load_model_config", "pick_device",
]
