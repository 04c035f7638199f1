"""Model configuration: the TOML tables of ``configs/model/*.toml`` as one validated dataclass.

Tables and keys (all optional, defaults are ``tiny``'s)::

    [input]    bins, width, height, transform ("log1p" | "none")
    [temporal] enabled, patch, dim, depth, heads, mlp_ratio
    [bridge]   kind ("conv" | "merge"), stem_channels
    [encoder]  patch, dim, depth, heads, mlp_ratio, rope_base
    [decoder]  dim, depth, heads, mlp_ratio
    [head]     kind ("fusion" | "linear"), channels, hooks

The dict form (:meth:`ModelConfig.to_dict`) is what checkpoints store next to the weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..config import load_config
from ..errors import InputError

# TOML table -> {key: dataclass field}
TABLES: dict[str, dict[str, str]] = {
    "input": {"bins": "bins", "width": "width", "height": "height", "transform": "input_transform"},
    "temporal": {"enabled": "temporal", "patch": "te_patch", "dim": "te_dim", "depth": "te_depth",
                 "heads": "te_heads", "mlp_ratio": "te_mlp_ratio"},
    "bridge": {"kind": "bridge", "stem_channels": "stem_channels"},
    "encoder": {"patch": "patch", "dim": "enc_dim", "depth": "enc_depth", "heads": "enc_heads",
                "mlp_ratio": "enc_mlp_ratio", "rope_base": "rope_base"},
    "decoder": {"dim": "dec_dim", "depth": "dec_depth", "heads": "dec_heads", "mlp_ratio": "dec_mlp_ratio"},
    "head": {"kind": "head", "channels": "head_channels", "hooks": "head_hooks"},
}


@dataclass(frozen=True)
class ModelConfig:
    """Every size and switch of an :class:`~event3r_stream.model.Event3R`."""

    name: str = "tiny"
    bins: int = 5
    width: int = 128
    height: int = 96
    input_transform: str = "log1p"
    temporal: bool = True
    te_patch: int = 8
    te_dim: int = 32
    te_depth: int = 2
    te_heads: int = 4
    te_mlp_ratio: float = 4.0
    bridge: str = "conv"
    stem_channels: tuple[int, ...] = (16, 32, 64)
    patch: int = 16
    enc_dim: int = 256
    enc_depth: int = 4
    enc_heads: int = 4
    enc_mlp_ratio: float = 4.0
    rope_base: float = 100.0
    dec_dim: int = 128
    dec_depth: int = 3
    dec_heads: int = 4
    dec_mlp_ratio: float = 4.0
    head: str = "fusion"
    head_channels: tuple[int, ...] = (64, 48, 32, 16)
    head_hooks: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        checks = [
            (self.bins % 2 == 1, f"input.bins must be odd (a centre bin), got {self.bins}"),
            (self.input_transform in ("log1p", "none"), f"input.transform: unknown {self.input_transform!r}"),
            (self.bridge in ("conv", "merge"), f"bridge.kind: unknown {self.bridge!r}"),
            (self.head in ("fusion", "linear"), f"head.kind: unknown {self.head!r}"),
            (self.width % self.patch == 0 and self.height % self.patch == 0,
             f"input {self.width}x{self.height} is not a multiple of the patch size {self.patch}"),
            (not self.temporal or self.patch == 2 * self.te_patch,
             f"encoder.patch ({self.patch}) must be twice temporal.patch ({self.te_patch})"),
            (self.bridge != "conv" or 2 ** len(self.stem_channels) * 2 == self.patch,
             f"bridge.stem_channels: {len(self.stem_channels)} stride-2 stages do not reach patch {self.patch}/2"),
            (self.head != "fusion" or self.bridge == "conv" or len(self.head_hooks) == len(self.head_channels) - 1,
             "head.hooks: a fusion head on a merge bridge needs one hook per skip level"),
        ]
        for ok, problem in checks:
            if not ok:
                raise ValueError(f"model config {self.name!r}: {problem}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Parse the nested TOML form; unknown tables or keys are errors."""
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key == "name":
                kwargs["name"] = str(value)
                continue
            if key not in TABLES or not isinstance(value, dict):
                raise ValueError(f"model config: unknown table [{key}] (known: {', '.join(TABLES)})")
            for k, v in value.items():
                if k not in TABLES[key]:
                    raise ValueError(f"model config: unknown key {key}.{k} (known: {', '.join(TABLES[key])})")
                kwargs[TABLES[key][k]] = tuple(v) if isinstance(v, list) else v
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """The nested, JSON-able form (inverse of :meth:`from_dict`)."""
        flat = asdict(self)
        out: dict[str, Any] = {"name": flat["name"]}
        for table, keys in TABLES.items():
            out[table] = {k: list(flat[f]) if isinstance(flat[f], tuple) else flat[f] for k, f in keys.items()}
        return out


def load_model_config(name_or_path: str | Path) -> ModelConfig:
    """A shipped model config by name (``tiny``, ``base``, ...) or a TOML file, validated."""
    data = load_config("model", name_or_path)
    try:
        return ModelConfig.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise InputError(str(name_or_path), str(exc)) from None
