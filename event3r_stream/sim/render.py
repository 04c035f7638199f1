"""Vectorized ray casting of analytic scenes in torch: intensity and z-depth for batches of poses.

Rays go through every pixel's *undistorted* direction (the camera's undistortion lookup table),
so a distorted sensor sees the scene through its lens model; z-depth is along the camera's
optical axis, 0 where a ray hits nothing (sky). Each primitive is tested only on the pixel
rectangle its bounding sphere can cover in the batch of frames (screen-space culling), so the
cost is about the number of pixels each object covers, not pixels x objects.

Shading: Lambertian albedo from the texture bank (trilinear mip-mapping: the level of detail
follows the pixel footprint on the surface, so distant textures do not alias), a sun and an
ambient term, emission for lamps and windows, and a textured sky. Intensity is linear
radiance in arbitrary units (about 0.02-1 indoors); the event simulator takes its logarithm.

The per-primitive arithmetic lives in small kernels (:func:`kernels`) that take tensors only;
with ``compile=True`` they go through ``torch.compile`` (about 10x faster on CPU: one fused
loop instead of dozens of passes over memory), falling back to eager mode when compiling fails.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from ..camera import Camera
from .scenes import Primitive, Scene
from .textures import TextureBank

_EPS = 1e-4
BATCH = 8  # frames per call of the compiled kernels
_LOD_BIAS = 0.5  # a little blur: lenses and pixels integrate, they do not point-sample
_SKY_TILES = 4.0  # sky texture repeats per full turn of azimuth
_KIND_CODE = {"box": 0, "inside_box": 0, "sphere": 1, "cylinder": 2, "rect": 3}


@dataclass
class Frames:
    """A batch of rendered frames: ``depth (B,H,W)`` metres (0 = nothing), ``intensity`` or None."""

    depth: torch.Tensor
    intensity: torch.Tensor | None


class Renderer:
    """Renders one scene through one camera, any batch of camera-to-world poses at a time."""

    def __init__(self, scene: Scene, camera: Camera, device: torch.device | str = "cpu",
                 textures: TextureBank | None = None, compile: bool = False):
        self.scene, self.camera = scene, camera
        self.device = torch.device(device)
        self.textures = textures if textures is not None else TextureBank.from_specs(scene.textures, self.device)
        self.kernels = kernels(compile)
        if compile:
            self.textures.compile()
        if camera.is_distorted:
            lut = camera.undistortion_lut.astype(np.float64)
            xn, yn = (lut[..., 0] - camera.cx) / camera.fx, (lut[..., 1] - camera.cy) / camera.fy
        else:
            v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
            xn, yn = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
        self._col_lo, self._col_hi = xn.min(axis=0), xn.max(axis=0)
        self._row_lo, self._row_hi = yn.min(axis=1), yn.max(axis=1)
        dirs = np.stack([xn, yn, np.ones_like(xn)], axis=0)
        self.dirs = torch.as_tensor(dirs, dtype=torch.float32, device=self.device)  # (3, H, W), z = 1
        self.focal = 0.5 * (camera.fx + camera.fy)
        self._prims = scene.primitives
        f32 = dict(dtype=torch.float32, device=self.device)
        self._R = [torch.as_tensor(p.rotation, **f32) for p in self._prims]
        self._centre = [torch.as_tensor(p.center, **f32) for p in self._prims]
        self._size = [torch.as_tensor(p.size, **f32) for p in self._prims]
        self._params = [torch.as_tensor(_shade_params(p, scene, self.textures.size, self.focal), **f32)
                        for p in self._prims]

    @property
    def shape(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    def render(self, T_wc: np.ndarray, intensity: bool = True) -> Frames:
        """Render ``(B,4,4)`` camera-to-world poses (numpy, float64).

        Compiled kernels see batches of exactly ``BATCH`` frames (the last one padded), so that
        shapes stay stable and nothing recompiles.
        """
        T_wc = np.asarray(T_wc, dtype=np.float64).reshape(-1, 4, 4)
        n = len(T_wc)
        if n != BATCH and self.kernels is not kernels(False):
            parts = []
            for i in range(0, n, BATCH):
                chunk = T_wc[i : i + BATCH]
                pad = np.concatenate([chunk, np.repeat(chunk[-1:], BATCH - len(chunk), axis=0)])
                parts.append((self._render(pad, intensity), len(chunk)))
            depth = torch.cat([f.depth[:k] for f, k in parts])
            image = torch.cat([f.intensity[:k] for f, k in parts]) if intensity else None
            return Frames(depth, image)
        return self._render(T_wc, intensity)

    def _render(self, T_wc: np.ndarray, intensity: bool) -> Frames:
        B, (H, W) = len(T_wc), self.shape
        dev = self.device
        R_wc = torch.as_tensor(T_wc[:, :3, :3], dtype=torch.float32, device=dev)
        origin = torch.as_tensor(T_wc[:, :3, 3], dtype=torch.float32, device=dev)
        t_best = torch.full((B, H, W), float("inf"), device=dev)
        owner = torch.full((B, H, W), -1, dtype=torch.int16, device=dev)
        visible = []
        for i, p in enumerate(self._prims):
            crop = self._crop(p, T_wc)
            if crop is None:
                continue
            r0, r1, c0, c1 = crop
            o_l, d_l = self._local_rays(i, R_wc, origin, crop)
            tb = t_best[:, r0:r1, c0:c1]
            new, closer = self.kernels["hit"][_KIND_CODE[p.kind]](o_l, d_l, self._size[i], tb.reshape(B, -1))
            tb.copy_(new.view_as(tb))
            owner[:, r0:r1, c0:c1].masked_fill_(closer.view_as(tb), i)
            visible.append((i, crop, o_l, d_l))
        depth = torch.where(owner >= 0, t_best, torch.zeros((), device=dev))
        if not intensity:
            return Frames(depth, None)
        return Frames(depth, self._shade(R_wc, t_best, owner, visible))

    # --- geometry --------------------------------------------------------------------------

    def _crop(self, p: Primitive, T_wc: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel rectangle ``(r0, r1, c0, c1)`` the primitive can cover in any of the frames."""
        H, W = self.shape
        if p.kind == "inside_box":
            return 0, H, 0, W
        c = np.einsum("bji,bj->bi", T_wc[:, :3, :3], p.center[None] - T_wc[:, :3, 3])  # camera frame
        rad = p.radius * 1.01 + 1e-3
        if np.all(c[:, 2] < -rad):
            return None
        xr = _tan_range(c[:, 0], c[:, 2], rad)
        yr = _tan_range(c[:, 1], c[:, 2], rad)
        if xr is None or yr is None:
            return None
        cols = np.nonzero((self._col_hi >= xr[0]) & (self._col_lo <= xr[1]))[0]
        rows = np.nonzero((self._row_hi >= yr[0]) & (self._row_lo <= yr[1]))[0]
        if len(cols) == 0 or len(rows) == 0:
            return None
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    def _local_rays(self, i: int, R_wc: torch.Tensor, origin: torch.Tensor, crop) -> tuple[torch.Tensor, torch.Tensor]:
        """Ray origins ``(B,3)`` and directions ``(B,3,N)`` of a crop in primitive ``i``'s frame."""
        r0, r1, c0, c1 = crop
        Rp = self._R[i]
        dirs = self.dirs[:, r0:r1, c0:c1].reshape(3, -1)
        return (origin - self._centre[i]) @ Rp, (Rp.T @ R_wc) @ dirs

    # --- shading ---------------------------------------------------------------------------

    def _shade(self, R_wc, t_best, owner, visible) -> torch.Tensor:
        """Texture coordinates, level of detail and irradiance of each pixel's surface, then colour."""
        B, H, W = t_best.shape
        dev = self.device
        u, v, lod, radiance, contrast, emission, tex = (torch.zeros(B, H, W, device=dev) for _ in range(7))
        for i, crop, o_l, d_l in visible:
            p = self._prims[i]
            r0, r1, c0, c1 = crop
            mine = owner[:, r0:r1, c0:c1] == i
            if not bool(mine.any()):
                continue
            shape = (B, -1)
            views = [buf[:, r0:r1, c0:c1] for buf in (u, v, lod, radiance)]
            t = t_best[:, r0:r1, c0:c1].reshape(shape)
            new = self.kernels["shade"][_KIND_CODE[p.kind]](
                o_l, d_l, t, mine.reshape(shape), *(view.reshape(shape) for view in views),
                self._size[i], self._params[i])
            for view, val in zip(views, new):
                view.copy_(val.view_as(view))
            contrast[:, r0:r1, c0:c1].masked_fill_(mine, p.contrast)
            tex[:, r0:r1, c0:c1].masked_fill_(mine, float(p.texture))
            if p.emission:
                emission[:, r0:r1, c0:c1].masked_fill_(mine, p.emission)
        out = self.kernels["colour"](radiance, contrast, self.textures.sample(tex, u, v, lod), emission)
        miss = owner < 0
        if bool(miss.any()):
            out[miss] = self._sky(R_wc, miss)
        return out

    def _sky(self, R_wc: torch.Tensor, miss: torch.Tensor) -> torch.Tensor:
        light = self.scene.lighting
        b, rr, cc = miss.nonzero().unbind(1)
        d = torch.einsum("kij,jk->ki", R_wc[b], self.dirs[:, rr, cc])
        d = d / d.norm(dim=-1, keepdim=True)
        elev = torch.asin(d[:, 2].clamp(-1, 1))
        base = light.sky * (0.55 + 0.45 * elev.clamp(min=0) / (np.pi / 2)) * torch.where(elev < 0, 0.3, 1.0)
        if light.sky_texture < 0:
            return base
        S = self.textures.size
        per_rad = _SKY_TILES * S / (2 * np.pi)
        az = torch.atan2(d[:, 1], d[:, 0])
        tex = torch.full_like(elev, float(light.sky_texture))
        lod = torch.full_like(elev, float(np.log2(per_rad / self.focal)) + _LOD_BIAS)
        clouds = self.textures.sample(tex, az * per_rad, elev * per_rad, lod)
        return base * torch.exp(0.35 * (2 * clouds - 1))


def _shade_params(p: Primitive, scene: Scene, tex_size: int, focal: float) -> list[float]:
    """Per-primitive constants of the shading kernel (a tensor, so kernels never recompile)."""
    light = scene.lighting
    sun = p.rotation.T @ light.sun_dir
    ring = _ring(float(p.size[0]), p.tex_scale)
    texels = tex_size / p.tex_scale
    return [*sun, p.albedo * light.sun, p.albedo * light.ambient, texels, p.tex_offset[0] * tex_size,
            p.tex_offset[1] * tex_size, float(np.log2(texels / focal)) + _LOD_BIAS, ring]


def _tan_range(a: np.ndarray, z: np.ndarray, rad: float) -> tuple[float, float] | None:
    """Range of ``a/z`` over spheres of radius ``rad`` at ``(a, z)`` (union over frames)."""
    rho = np.hypot(a, z)
    if np.any(rho <= rad):
        return -np.inf, np.inf
    phi = np.arctan2(a, z)
    half = np.arcsin(rad / rho)
    lo, hi = phi - half, phi + half
    if np.any(lo <= -np.pi / 2) or np.any(hi >= np.pi / 2):
        if np.all(hi <= -np.pi / 2) or np.all(lo >= np.pi / 2):
            return None
        return -np.inf, np.inf
    return float(np.tan(lo).min()), float(np.tan(hi).max())


def _ring(radius: float, tex_scale: float) -> float:
    """Metres per radian of a circle, rounded so a whole number of texture tiles fits (no seam)."""
    tiles = max(1, round(2 * np.pi * radius / tex_scale))
    return tiles * tex_scale / (2 * np.pi)


# --- kernels: tensors in, tensors out ------------------------------------------------------
# o: (B,3) local ray origins; d: (B,3,N) local directions (unnormalized, camera z = 1, so the ray
# parameter is the z-depth); size: (3,) half extents.


def _split(o: torch.Tensor, d: torch.Tensor):
    return (o[:, 0:1], o[:, 1:2], o[:, 2:3]), (d[:, 0], d[:, 1], d[:, 2])


def _hit_box(o, d, size):
    (ox, oy, oz), (dx, dy, dz) = _split(o, d)
    t_near = t_far = None
    for oc, dc, k in ((ox, dx, 0), (oy, dy, 1), (oz, dz, 2)):
        inv = 1.0 / dc
        t1 = (-size[k] - oc) * inv
        t2 = (size[k] - oc) * inv
        lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_near = lo if t_near is None else torch.maximum(t_near, lo)
        t_far = hi if t_far is None else torch.minimum(t_far, hi)
    t = torch.where(t_near > _EPS, t_near, t_far)  # from inside (room walls): the far side
    return torch.where((t_near <= t_far) & (t > _EPS), t, float("inf"))


def _hit_sphere(o, d, size):
    (ox, oy, oz), (dx, dy, dz) = _split(o, d)
    r = size[0]
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - r * r
    disc = b * b - a * c
    sq = disc.clamp(min=0).sqrt()
    t = (-b - sq) / a
    t = torch.where(t > _EPS, t, (-b + sq) / a)
    return torch.where((disc >= 0) & (t > _EPS), t, float("inf"))


def _hit_cylinder(o, d, size):
    (ox, oy, oz), (dx, dy, dz) = _split(o, d)
    r, hz = size[0], size[2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    sq = disc.clamp(min=0).sqrt()
    t_side = (-b - sq) / a.clamp(min=1e-12)
    z_side = oz + t_side * dz
    best = torch.where((disc >= 0) & (t_side > _EPS) & (z_side.abs() <= hz), t_side, float("inf"))
    for sign in (1.0, -1.0):
        tc = (sign * hz - oz) / dz
        xc, yc = ox + tc * dx, oy + tc * dy
        ok = (tc > _EPS) & (xc * xc + yc * yc <= r * r)
        best = torch.minimum(best, torch.where(ok, tc, float("inf")))
    return best


def _hit_rect(o, d, size):
    (ox, oy, oz), (dx, dy, dz) = _split(o, d)
    t = -oz / dz
    ok = (t > _EPS) & ((ox + t * dx).abs() <= size[0]) & ((oy + t * dy).abs() <= size[1])
    return torch.where(ok, t, float("inf"))


def _surface_box(x, y, z, size, ring):
    ax, ay, az = (x / size[0]).abs(), (y / size[1]).abs(), (z / size[2]).abs()
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    on_z = ~on_x & ~on_y
    zero = torch.zeros_like(x)
    n = (torch.where(on_x, torch.sign(x), zero), torch.where(on_y, torch.sign(y), zero),
         torch.where(on_z, torch.sign(z), zero))
    face = on_y * 7.3 + on_z * 14.6 + (n[0] + n[1] + n[2] > 0) * 3.1  # each face its own patch
    return n, torch.where(on_x, y, x) + face, torch.where(on_z, y, z) + face * 0.7


def _surface_sphere(x, y, z, size, ring):
    r = size[0]
    return (x / r, y / r, z / r), torch.atan2(y, x) * ring, torch.acos((z / r).clamp(-1, 1)) * r


def _surface_cylinder(x, y, z, size, ring):
    r, hz = size[0], size[2]
    zero = torch.zeros_like(x)
    cap = z.abs() * r > torch.sqrt(x * x + y * y) * hz
    n = (torch.where(cap, zero, x / r), torch.where(cap, zero, y / r), torch.where(cap, torch.sign(z), zero))
    return n, torch.where(cap, x + 5.0, torch.atan2(y, x) * ring), torch.where(cap, y + 5.0, z)


def _surface_rect(x, y, z, size, ring):
    zero = torch.zeros_like(x)
    return (zero, zero, torch.ones_like(x)), x, y


def _shade(surface, o, d, t, mine, u, v, lod, rad, size, prm):
    """New ``u, v, lod, radiance`` where ``mine``: texture coordinates and irradiance."""
    (ox, oy, oz), (dx, dy, dz) = _split(o, d)
    x, y, z = ox + t * dx, oy + t * dy, oz + t * dz
    n, su, sv = surface(x, y, z, size, prm[9])
    n_dot_d = n[0] * dx + n[1] * dy + n[2] * dz
    n_dot_sun = n[0] * prm[0] + n[1] * prm[1] + n[2] * prm[2]
    n_dot_sun = torch.where(n_dot_d > 0, -n_dot_sun, n_dot_sun)  # the side facing the camera
    irr = n_dot_sun.clamp(min=0) * prm[3] + prm[4]
    # log2 of texels per pixel: depth / (focal |n.d|) metres per pixel, times texels per metre
    new_lod = torch.log2(t / n_dot_d.abs().clamp(min=0.2)) + prm[8]
    return (torch.where(mine, su * prm[5] + prm[6], u), torch.where(mine, sv * prm[5] + prm[7], v),
            torch.where(mine, new_lod, lod), torch.where(mine, irr, rad))


def _zbuffer(t, t_best):
    """The z-buffer after testing a primitive at ray parameters ``t``, and where it is in front."""
    closer = t < t_best
    return torch.where(closer, t, t_best), closer


def _colour(radiance, contrast, value, emission):
    return radiance * torch.exp(contrast * (2 * value - 1)) + emission


# One plain function per primitive kind: torch.compile caches compiled code per function object.
def _zb_box(o, d, size, t_best):
    return _zbuffer(_hit_box(o, d, size), t_best)


def _zb_sphere(o, d, size, t_best):
    return _zbuffer(_hit_sphere(o, d, size), t_best)


def _zb_cylinder(o, d, size, t_best):
    return _zbuffer(_hit_cylinder(o, d, size), t_best)


def _zb_rect(o, d, size, t_best):
    return _zbuffer(_hit_rect(o, d, size), t_best)


def _shade_box(*args):
    return _shade(_surface_box, *args)


def _shade_sphere(*args):
    return _shade(_surface_sphere, *args)


def _shade_cylinder(*args):
    return _shade(_surface_cylinder, *args)


def _shade_rect(*args):
    return _shade(_surface_rect, *args)


_HITS = (_zb_box, _zb_sphere, _zb_cylinder, _zb_rect)
_SHADES = (_shade_box, _shade_sphere, _shade_cylinder, _shade_rect)


@lru_cache(maxsize=2)
def kernels(compile: bool) -> dict[str, tuple]:
    """The hit and shade kernels per primitive code, compiled with ``torch.compile`` if asked."""
    eager = {"hit": _HITS, "shade": _SHADES, "colour": _colour}
    if not compile:
        return eager
    try:
        wrap = lambda f: _Fallback(torch.compile(f, dynamic=True), f)  # noqa: E731
        return {"hit": tuple(map(wrap, _HITS)), "shade": tuple(map(wrap, _SHADES)), "colour": wrap(_colour)}
    except Exception as exc:  # pragma: no cover - depends on the platform's compiler
        warnings.warn(f"torch.compile unavailable ({exc}); rendering in eager mode", stacklevel=2)
        return eager


class _Fallback:
    """Calls the compiled kernel; on a compiler failure warns once and keeps to eager mode."""

    def __init__(self, compiled, eager):
        self.compiled, self.eager = compiled, eager

    def __call__(self, *args):
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except Exception as exc:  # pragma: no cover - depends on the platform's compiler
                warnings.warn(f"torch.compile failed ({type(exc).__name__}); rendering in eager mode", stacklevel=2)
                self.compiled = None
        return self.eager(*args)
