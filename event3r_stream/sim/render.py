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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..camera import Camera
from .scenes import Scene
from .textures import TextureBank

_EPS = 1e-4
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
                 textures: TextureBank | None = None):
        self.scene, self.camera = scene, camera
        self.device = torch.device(device)
        self.textures = textures if textures is not None else TextureBank.from_specs(scene.textures, self.device)
        if camera.is_distorted:
            lut = camera.undistortion_lut.astype(np.float64)
            xn, yn = (lut[..., 0] - camera.cx) / camera.fx, (lut[..., 1] - camera.cy) / camera.fy
        else:
            v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
            xn, yn = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
        self._col_lo, self._col_hi = xn.min(axis=0), xn.max(axis=0)
        self._row_lo, self._row_hi = yn.min(axis=1), yn.max(axis=1)
        dirs = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
        self.dirs = torch.as_tensor(dirs, dtype=torch.float32, device=self.device)  # (H, W, 3), z = 1
        self.focal = 0.5 * (camera.fx + camera.fy)
        self._prims = scene.primitives
        self._R = [torch.as_tensor(p.rotation, dtype=torch.float32, device=self.device) for p in self._prims]

    @property
    def shape(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    def render(self, T_wc: np.ndarray, intensity: bool = True) -> Frames:
        """Render ``(B,4,4)`` camera-to-world poses (numpy, float64)."""
        T_wc = np.asarray(T_wc, dtype=np.float64).reshape(-1, 4, 4)
        B, (H, W) = len(T_wc), self.shape
        dev = self.device
        R_wc = torch.as_tensor(T_wc[:, :3, :3], dtype=torch.float32, device=dev)
        origin = torch.as_tensor(T_wc[:, :3, 3], dtype=torch.float32, device=dev)
        t_best = torch.full((B, H, W), float("inf"), device=dev)
        owner = torch.full((B, H, W), -1, dtype=torch.int32, device=dev)
        crops = [self._crop(p, T_wc) for p in self._prims]
        for i, (p, crop) in enumerate(zip(self._prims, crops)):
            if crop is None:
                continue
            (r0, r1, c0, c1) = crop
            o_l, d_l = self._local_rays(i, R_wc, origin, crop)
            t = _intersect(p.kind, p.size, o_l, d_l).view(B, r1 - r0, c1 - c0)
            tb = t_best[:, r0:r1, c0:c1]
            closer = t < tb
            tb.copy_(torch.where(closer, t, tb))
            owner[:, r0:r1, c0:c1].masked_fill_(closer, i)
        hit = owner >= 0
        depth = torch.where(hit, t_best, torch.zeros((), device=dev))
        if not intensity:
            return Frames(depth, None)
        return Frames(depth, self._shade(R_wc, origin, t_best, owner, crops))

    # --- geometry --------------------------------------------------------------------------

    def _crop(self, p, T_wc: np.ndarray) -> tuple[int, int, int, int] | None:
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
        """Ray origins ``(B,1,3)`` and directions ``(B,N,3)`` of a crop in primitive ``i``'s frame."""
        r0, r1, c0, c1 = crop
        p = self._prims[i]
        Rp = self._R[i]
        centre = torch.as_tensor(p.center, dtype=torch.float32, device=self.device)
        M = Rp.T @ R_wc  # (B,3,3): camera -> local
        dirs = self.dirs[r0:r1, c0:c1].reshape(-1, 3)
        d_l = torch.einsum("bij,nj->bni", M, dirs)
        o_l = ((origin - centre) @ Rp)[:, None, :]
        return o_l, d_l

    # --- shading ---------------------------------------------------------------------------

    def _shade(self, R_wc, origin, t_best, owner, crops) -> torch.Tensor:
        B, H, W = t_best.shape
        dev = self.device
        light = self.scene.lighting
        n_px = B * H * W
        flat_owner = owner.view(-1)
        u = torch.zeros(n_px, device=dev)
        v = torch.zeros(n_px, device=dev)
        lod = torch.zeros(n_px, device=dev)
        radiance = torch.zeros(n_px, device=dev)  # irradiance * albedo, before the texture
        contrast = torch.zeros(n_px, device=dev)
        emission = torch.zeros(n_px, device=dev)
        tex = torch.zeros(n_px, dtype=torch.long, device=dev)
        sun_dir = torch.as_tensor(light.sun_dir, dtype=torch.float32, device=dev)
        S = self.textures.size
        for i, (p, crop) in enumerate(zip(self._prims, crops)):
            if crop is None:
                continue
            r0, r1, c0, c1 = crop
            sub = owner[:, r0:r1, c0:c1]
            sel = (sub == i).nonzero()  # (K, 3): b, row, col within the crop
            if len(sel) == 0:
                continue
            b, rr, cc = sel[:, 0], sel[:, 1] + r0, sel[:, 2] + c0
            flat = (b * H + rr) * W + cc
            Rp = self._R[i]
            centre = torch.as_tensor(p.center, dtype=torch.float32, device=dev)
            d_c = self.dirs[rr, cc]  # (K,3)
            d_w = torch.einsum("kij,kj->ki", R_wc[b], d_c)
            t = t_best[b, rr, cc]
            local = (origin[b] + t[:, None] * d_w - centre) @ Rp
            n_l, su, sv = _surface(p, local)
            n_w = n_l @ Rp.T
            facing = (n_w * d_w).sum(-1)
            n_w = n_w * torch.where(facing > 0, -1.0, 1.0)[:, None]
            cos_view = (n_w * d_w).sum(-1).abs().clamp(min=0.2)  # |n . d_c| with d_c z = 1
            irr = light.ambient + light.sun * (n_w @ sun_dir).clamp(min=0)
            u[flat] = (su / p.tex_scale + p.tex_offset[0]) * S
            v[flat] = (sv / p.tex_scale + p.tex_offset[1]) * S
            lod[flat] = torch.log2((t / (self.focal * cos_view)) / p.tex_scale * S) + _LOD_BIAS
            radiance[flat] = p.albedo * irr
            contrast[flat] = p.contrast
            emission[flat] = p.emission
            tex[flat] = p.texture
        value = self.textures.sample(tex, u, v, lod)
        out = radiance * torch.exp(contrast * (2 * value - 1)) + emission
        miss = flat_owner < 0
        if bool(miss.any()):
            out[miss] = self._sky(R_wc, miss.view(B, H, W))
        return out.view(B, H, W)

    def _sky(self, R_wc: torch.Tensor, miss: torch.Tensor) -> torch.Tensor:
        light = self.scene.lighting
        b, rr, cc = miss.nonzero().unbind(1)
        d = torch.einsum("kij,kj->ki", R_wc[b], self.dirs[rr, cc])
        d = d / d.norm(dim=-1, keepdim=True)
        elev = torch.asin(d[:, 2].clamp(-1, 1))
        base = light.sky * (0.55 + 0.45 * elev.clamp(min=0) / (np.pi / 2)) * torch.where(elev < 0, 0.3, 1.0)
        if light.sky_texture < 0:
            return base
        S = self.textures.size
        per_rad = _SKY_TILES * S / (2 * np.pi)
        az = torch.atan2(d[:, 1], d[:, 0])
        tex = torch.full_like(b, light.sky_texture)
        lod = torch.full_like(elev, float(np.log2(per_rad / self.focal)) + _LOD_BIAS)
        clouds = self.textures.sample(tex, az * per_rad, elev * per_rad, lod)
        return base * torch.exp(0.35 * (2 * clouds - 1))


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


def _intersect(kind: str, size: np.ndarray, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Ray parameter of the first hit (``inf`` for a miss) for local rays ``o + t d``."""
    inf = torch.tensor(float("inf"), device=d.device)
    code = _KIND_CODE[kind]
    if code == 0:  # box (from outside or inside): slabs
        h = torch.as_tensor(size, dtype=d.dtype, device=d.device)
        inv = 1.0 / d
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
        t_near = torch.minimum(t1, t2).amax(-1)
        t_far = torch.maximum(t1, t2).amin(-1)
        t = torch.where(t_near > _EPS, t_near, t_far)
        return torch.where((t_near <= t_far) & (t > _EPS), t, inf)
    if code == 1:  # sphere
        r = float(size[0])
        a = (d * d).sum(-1)
        b = (o * d).sum(-1)
        c = (o * o).sum(-1) - r * r
        disc = b * b - a * c
        sq = disc.clamp(min=0).sqrt()
        t = (-b - sq) / a
        t = torch.where(t > _EPS, t, (-b + sq) / a)
        return torch.where((disc >= 0) & (t > _EPS), t, inf)
    if code == 2:  # capped cylinder about local z
        r, hz = float(size[0]), float(size[2])
        dx, dy, dz = d.unbind(-1)
        ox, oy, oz = o.unbind(-1)
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - r * r
        disc = b * b - a * c
        sq = disc.clamp(min=0).sqrt()
        t_side = (-b - sq) / a.clamp(min=1e-12)
        z_side = oz + t_side * dz
        t_side = torch.where((disc >= 0) & (t_side > _EPS) & (z_side.abs() <= hz), t_side, inf)
        best = t_side
        for cap in (hz, -hz):
            tc = (cap - oz) / dz
            xc, yc = ox + tc * dx, oy + tc * dy
            ok = (tc > _EPS) & (xc * xc + yc * yc <= r * r)
            best = torch.minimum(best, torch.where(ok, tc, inf))
        return best
    hx, hy = float(size[0]), float(size[1])  # rectangle in the local xy plane
    dx, dy, dz = d.unbind(-1)
    ox, oy, oz = o.unbind(-1)
    t = -oz / dz
    ok = (t > _EPS) & ((ox + t * dx).abs() <= hx) & ((oy + t * dy).abs() <= hy)
    return torch.where(ok, t, inf)


def _surface(p, local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local normal and metric surface coordinates of hit points on primitive ``p``."""
    x, y, z = local.unbind(-1)
    code = _KIND_CODE[p.kind]
    if code == 0:
        h = torch.as_tensor(p.size, dtype=local.dtype, device=local.device)
        rel = local / h
        axis = rel.abs().argmax(-1)
        sign = torch.sign(rel.gather(1, axis[:, None]))[:, 0]
        n = torch.nn.functional.one_hot(axis, 3).to(local.dtype) * sign[:, None]
        face = axis.to(local.dtype) * 7.3 + (sign > 0).to(local.dtype) * 3.1
        su = torch.where(axis == 0, y, x) + face
        sv = torch.where(axis == 2, y, z) + face * 0.7
        return n, su, sv
    if code == 1:
        r = float(p.size[0])
        n = local / r
        ring = _ring(r, p.tex_scale)
        return n, torch.atan2(y, x) * ring, torch.acos((z / r).clamp(-1, 1)) * r
    if code == 2:
        r, hz = float(p.size[0]), float(p.size[2])
        rho = torch.sqrt(x * x + y * y)
        cap = z.abs() / hz > rho / r
        zeros = torch.zeros_like(x)
        n_side = torch.stack([x / r, y / r, zeros], -1)
        n_cap = torch.stack([zeros, zeros, torch.sign(z)], -1)
        n = torch.where(cap[:, None], n_cap, n_side)
        su = torch.where(cap, x + 5.0, torch.atan2(y, x) * _ring(r, p.tex_scale))
        sv = torch.where(cap, y + 5.0, z)
        return n, su, sv
    n = torch.zeros_like(local)
    n[:, 2] = 1.0
    return n, x, y


def _ring(radius: float, tex_scale: float) -> float:
    """Metres per radian of a circle, rounded so a whole number of texture tiles fits (no seam)."""
    tiles = max(1, round(2 * np.pi * radius / tex_scale))
    return tiles * tex_scale / (2 * np.pi)
