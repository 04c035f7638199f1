"""Procedural and photographic textures with natural-image statistics, and their mip-mapped bank.

Every texture is a periodic ``S x S`` float32 image in ``[0, 1]`` (tileable, so that surfaces of
any size can be covered without seams). Families:

- ``noise``: fractal noise with a ``1/f^beta`` power spectrum (natural images: beta about 2);
- ``stripes``, ``checker``, ``bricks``, ``tiles``, ``wood``: man-made patterns with edges;
- ``text``: lines of glyph-like strokes (posters, labels, book spines);
- ``blobs``: scattered discs of varied size (gravel, foliage at a distance);
- ``cells``: a Voronoi pattern (stone walls, cracked paint);
- ``photo``: crops of the sample photographs and terrain maps matplotlib ships, mirrored to
  tile (reserved for the validation set, see :data:`VALIDATION_FAMILIES`).

:class:`TextureBank` stacks textures with their mip pyramids in one flat tensor so that the
renderer samples any texture at any level of detail with a few gathers (trilinear filtering:
no aliasing flicker, which would otherwise produce spurious events at a distance).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

TEXTURE_SIZE = 256
TRAIN_FAMILIES = ("noise", "stripes", "checker", "bricks", "tiles", "wood", "text", "blobs")
VALIDATION_FAMILIES = ("photo", "cells")
FAMILIES = TRAIN_FAMILIES + VALIDATION_FAMILIES


@dataclass(frozen=True)
class TextureSpec:
    """A texture, fully determined by its family and seed (scenes store specs, not pixels)."""

    family: str
    seed: int
    params: tuple = field(default=())

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown texture family {self.family!r} (expected one of {FAMILIES})")


def make_texture(spec: TextureSpec, size: int = TEXTURE_SIZE) -> np.ndarray:
    """The ``size x size`` float32 image in ``[0, 1]`` of ``spec`` (deterministic)."""
    rng = np.random.default_rng(spec.seed)
    img = _GENERATORS[spec.family](rng, size)
    # A little fractal noise on every man-made pattern: real surfaces are never perfectly flat.
    if spec.family not in ("noise", "photo"):
        img = 0.85 * img + 0.15 * _fractal(rng, size, rng.uniform(1.6, 2.4))
    return _normalize(img)


def _normalize(img: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(img, [0.5, 99.5])
    return np.clip((img - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def _fractal(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Periodic noise with power spectrum ``1/f^beta`` (random phases)."""
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    radius = np.hypot(fx, fy)
    radius[0, 0] = 1.0
    amp = radius ** (-beta / 2)
    amp[0, 0] = 0.0
    spec = amp * np.exp(2j * np.pi * rng.random((size, size)))
    img = np.fft.ifft2(spec).real
    return (img - img.mean()) / (img.std() + 1e-9)


def _noise(rng, size):
    img = _fractal(rng, size, rng.uniform(1.4, 2.6))
    if rng.random() < 0.3:  # ridged variant: sharp creases
        img = -np.abs(img)
    return img


def _grid(size):
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) / size
    return x, y


def _stripes(rng, size):
    x, y = _grid(size)
    kx, ky = rng.integers(-6, 7, 2)
    if kx == 0 and ky == 0:
        kx = 3
    warp = 0.15 * _fractal(rng, size, 2.5) * rng.uniform(0, 1)
    phase = 2 * np.pi * (kx * x + ky * y) + warp
    wave = np.sin(phase)
    hardness = rng.uniform(0.5, 8.0)
    return np.tanh(hardness * wave)


def _checker(rng, size):
    x, y = _grid(size)
    n = int(rng.choice([2, 4, 8, 16]))
    board = ((np.floor(x * n) + np.floor(y * n)) % 2) * 2 - 1.0
    if rng.random() < 0.5:
        m = n * 2
        board = board + 0.5 * (((np.floor(x * m) + np.floor(y * m)) % 2) * 2 - 1)
    return board


def _bricks(rng, size):
    x, y = _grid(size)
    rows = int(rng.choice([4, 6, 8, 12, 16]))
    cols = max(1, rows // int(rng.choice([1, 2])))
    row = np.floor(y * rows)
    xs = x * cols + 0.5 * (row % 2)
    col = np.floor(xs) % cols
    shade = rng.normal(0, 1, (rows, cols))[row.astype(int) % rows, col.astype(int)]
    fy, fx = (y * rows) % 1.0, xs % 1.0
    mortar_w = rng.uniform(0.04, 0.12)
    mortar = (fy < mortar_w) | (fx < mortar_w * rows / cols / 2)
    return np.where(mortar, rng.uniform(1.5, 3.0) * np.sign(rng.normal()), 0.5 * shade)


def _tiles(rng, size):
    x, y = _grid(size)
    n = int(rng.choice([4, 8, 16]))
    cell = np.floor(x * n) * n + np.floor(y * n)
    values = rng.normal(0, 1, n * n)
    gx, gy = (x * n) % 1.0, (y * n) % 1.0
    grout = (np.minimum(gx, 1 - gx) < 0.04) | (np.minimum(gy, 1 - gy) < 0.04)
    return np.where(grout, -2.0, 0.6 * values[cell.astype(int)])


def _wood(rng, size):
    x, y = _grid(size)
    k = int(rng.integers(4, 20))
    turb = _fractal(rng, size, 2.2)
    return np.sin(2 * np.pi * k * y + rng.uniform(1, 4) * turb) + 0.3 * np.sin(2 * np.pi * 3 * k * y)


def _text(rng, size):
    """Rows of glyph-like marks: short strokes and bars inside character cells."""
    img = np.zeros((size, size))
    line_h = int(rng.integers(10, 28))
    char_w = max(4, int(line_h * rng.uniform(0.45, 0.8)))
    stroke = max(1, line_h // 8)
    for top in range(0, size - line_h, int(line_h * rng.uniform(1.2, 1.8))):
        xpos = int(rng.integers(0, char_w))
        while xpos < size - char_w:
            if rng.random() < 0.18:  # word gap
                xpos += char_w
                continue
            for _ in range(int(rng.integers(1, 4))):
                if rng.random() < 0.5:  # vertical stroke
                    c = xpos + int(rng.integers(0, char_w - stroke + 1))
                    r0, r1 = sorted(rng.integers(0, line_h, 2))
                    img[top + r0 : top + max(r1, r0 + line_h // 2), c : c + stroke] = 1
                else:  # horizontal stroke
                    r = top + int(rng.integers(0, line_h - stroke + 1))
                    img[r : r + stroke, xpos : xpos + char_w - 1] = 1
            xpos += char_w
    return -img if rng.random() < 0.7 else img  # dark ink on light paper, mostly


def _blobs(rng, size):
    x, y = _grid(size)
    img = np.zeros((size, size))
    for _ in range(int(rng.integers(20, 120))):
        cx, cy, r = rng.random(), rng.random(), rng.uniform(0.01, 0.12) * rng.random() ** 0.5
        dx = (x - cx + 0.5) % 1.0 - 0.5  # periodic distance
        dy = (y - cy + 0.5) % 1.0 - 0.5
        img = np.where(dx * dx + dy * dy < r * r, rng.normal(0, 1), img)
    return img


def _cells(rng, size):
    x, y = _grid(size)
    n = int(rng.integers(12, 60))
    pts = rng.random((n, 2))
    best = np.full((size, size), np.inf)
    second = np.full((size, size), np.inf)
    owner = np.zeros((size, size), dtype=int)
    for i, (px, py) in enumerate(pts):
        dx = (x - px + 0.5) % 1.0 - 0.5
        dy = (y - py + 0.5) % 1.0 - 0.5
        d = dx * dx + dy * dy
        closer = d < best
        second = np.where(closer, best, np.minimum(second, d))
        owner = np.where(closer, i, owner)
        best = np.minimum(best, d)
    edge = np.sqrt(second) - np.sqrt(best) < 0.01
    return np.where(edge, -2.0, rng.normal(0, 1, n)[owner])


@lru_cache(maxsize=1)
def _photo_sources() -> tuple[np.ndarray, ...]:
    """Grey-scale photographs and hill-shaded terrain maps from matplotlib's sample data."""
    import matplotlib
    from PIL import Image

    root = Path(matplotlib.get_data_path()) / "sample_data"
    out = []
    for name in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png"):
        if (root / name).is_file():
            with Image.open(root / name) as im:
                out.append(np.asarray(im.convert("L"), dtype=np.float64) / 255.0)
    for name, key in (("jacksboro_fault_dem.npz", "elevation"), ("topobathy.npz", "topo")):
        if (root / name).is_file():
            with np.load(root / name) as data:
                if key in data:
                    out.append(_hillshade(np.asarray(data[key], dtype=np.float64)))
    return tuple(out)


def _hillshade(z: np.ndarray) -> np.ndarray:
    gy, gx = np.gradient(z / (np.std(z) + 1e-9) * 20.0)
    return (1 - gx + gy) / np.sqrt(1 + gx * gx + gy * gy)


def _photo(rng, size):
    sources = _photo_sources()
    if not sources:  # no sample data installed: fall back to natural noise
        return _fractal(rng, size, 2.0)
    src = sources[int(rng.integers(len(sources)))]
    half = size // 2
    side = min(src.shape)
    crop = int(rng.integers(min(half, side), side + 1))  # never larger than the source
    r0 = int(rng.integers(0, src.shape[0] - crop + 1))
    c0 = int(rng.integers(0, src.shape[1] - crop + 1))
    patch = _resize(src[r0 : r0 + crop, c0 : c0 + crop], half)
    top = np.concatenate([patch, patch[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1]], axis=0)  # mirrored: periodic


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    t = torch.from_numpy(np.ascontiguousarray(img))[None, None].float()
    return torch.nn.functional.interpolate(t, size=(size, size), mode="area").numpy()[0, 0].astype(np.float64)


_GENERATORS = {
    "noise": _noise,
    "stripes": _stripes,
    "checker": _checker,
    "bricks": _bricks,
    "tiles": _tiles,
    "wood": _wood,
    "text": _text,
    "blobs": _blobs,
    "cells": _cells,
    "photo": _photo,
}


def _atlas_coords(tex, u, v, lod, cst):
    """Normalized atlas coordinates ``(1, 2, N, 2)`` of both mip levels around ``lod``, and the blend."""
    S, levels, W, H = cst[0], cst[1], cst[2], cst[3]
    lod = lod.clamp(min=0).minimum(levels - 1.001)
    l0 = lod.floor()
    scale = torch.exp2(-l0)
    out = []
    for k in range(2):
        s = S * scale
        xu, yv = u * scale, v * scale
        x = xu - torch.floor(xu / s) * s + (tex * (S + 2) + 1)  # periodic wrap, then the tile's column
        y = yv - torch.floor(yv / s) * s + (2 * S + 1 + 2 * (l0 + k) - 2 * s)  # the level's row
        out.append(torch.stack([x * (2.0 / W) - 1, y * (2.0 / H) - 1], dim=-1))
        scale = scale * 0.5
    return torch.stack(out)[None], lod - l0


@lru_cache(maxsize=1)
def _compiled_coords():
    return torch.compile(_atlas_coords, dynamic=True)


class TextureBank:
    """Textures and their mip pyramids packed in one atlas, sampled with trilinear filtering.

    Texture ``k``'s level ``l`` (size ``s = S >> l``) sits at column ``k (S + 2)`` and row
    ``2S - 2s + 2l`` with a one-texel wrapped border, so bilinear lookups by ``grid_sample``
    tile seamlessly and the position of any level follows from arithmetic alone.
    """

    def __init__(self, images: list[np.ndarray], device: torch.device | str = "cpu"):
        sizes = {img.shape for img in images}
        if len(sizes) != 1:
            raise ValueError(f"all textures must have one size, got {sorted(sizes)}")
        size = images[0].shape[0]
        if size & (size - 1) or images[0].shape[1] != size:
            raise ValueError(f"texture size must be a square power of two, got {images[0].shape}")
        self.size = size
        self.levels = int(np.log2(size)) + 1
        atlas = np.zeros((2 * size + 2 * self.levels, len(images) * (size + 2)), dtype=np.float32)
        for k, img in enumerate(images):
            for level, data in enumerate(_pyramid(np.asarray(img, dtype=np.float32))):
                s = size >> level
                y0 = 2 * size - 2 * s + 2 * level
                atlas[y0 : y0 + s + 2, k * (size + 2) : k * (size + 2) + s + 2] = np.pad(data, 1, mode="wrap")
        self.atlas = torch.from_numpy(atlas).to(device)[None, None]

    @classmethod
    def from_specs(cls, specs: list[TextureSpec], device: torch.device | str = "cpu",
                   size: int = TEXTURE_SIZE) -> "TextureBank":
        return cls([make_texture(s, size) for s in specs], device)

    def sample(self, tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor, lod: torch.Tensor) -> torch.Tensor:
        """Texture values at level-0 texel coordinates ``(u, v)`` (periodic), level of detail ``lod``."""
        _, _, H, W = self.atlas.shape
        grid, frac = self._coords(tex.reshape(-1), u.reshape(-1), v.reshape(-1), lod.reshape(-1),
                                  torch.tensor([self.size, self.levels, W, H], dtype=u.dtype, device=u.device))
        both = torch.nn.functional.grid_sample(self.atlas, grid, mode="bilinear", padding_mode="border",
                                               align_corners=False).view(2, -1)
        return torch.lerp(both[0], both[1], frac).view(u.shape)

    def compile(self) -> None:
        """Use ``torch.compile`` for the coordinate arithmetic (CPU: several times faster)."""
        self._coords = _compiled_coords()

    _coords = staticmethod(_atlas_coords)


def _pyramid(img: np.ndarray) -> list[np.ndarray]:
    levels = [img]
    while levels[-1].shape[0] > 1:
        a = levels[-1]
        levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    return levels
