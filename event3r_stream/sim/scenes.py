"""Procedural scenes of analytic primitives: rooms, corridors, streets, table tops, floating clutter.

A :class:`Scene` is a list of :class:`Primitive` (boxes seen from outside or inside, spheres,
capped cylinders, rectangles), the textures they use (as :class:`TextureSpec`, so a scene is a
few numbers, not pixels), and the lighting. World frame: metres, z up, the ground at z = 0.

Building a scene is two steps so that objects never swallow the camera: a *layout* (the shell:
walls, floor, far facades, plus the box the camera may move in) and *furnishing* (clutter placed
by rejection against the camera path with a clearance). :func:`random_scene` does both from a
seed; :mod:`event3r_stream.sim.catalogue` builds the named scenes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .textures import TRAIN_FAMILIES, TextureSpec

PRIMITIVE_KINDS = ("box", "inside_box", "sphere", "cylinder", "rect")
SCENE_KINDS = ("room", "corridor", "outdoor", "tabletop", "clutter")


@dataclass
class Primitive:
    """An analytic surface in its local frame (centre ``center``, axes the columns of ``rotation``).

    ``size`` holds half extents: box ``(hx, hy, hz)``, sphere ``(r, r, r)``, cylinder about the
    local z axis ``(r, r, hz)``, rectangle in the local xy plane ``(hx, hy, 0)``. An
    ``inside_box`` is seen from inside (room walls). The surface colour is
    ``albedo * exp(contrast * (2 tex - 1))`` with ``tex`` the texture at ``uv / tex_scale``
    (metric surface coordinates); ``emission`` adds light (lamps, windows: HDR scenes).
    """

    kind: str
    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    texture: int = 0
    tex_scale: float = 1.0
    tex_offset: tuple[float, float] = (0.0, 0.0)
    albedo: float = 0.5
    contrast: float = 0.5
    emission: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_KINDS:
            raise ValueError(f"unknown primitive kind {self.kind!r}")
        self.center = np.asarray(self.center, dtype=np.float64)
        self.size = np.asarray(self.size, dtype=np.float64)
        self.rotation = np.asarray(self.rotation, dtype=np.float64)

    @property
    def radius(self) -> float:
        """Radius of a sphere around the centre that contains the primitive."""
        if self.kind == "sphere":
            return float(self.size[0])
        if self.kind == "cylinder":
            return float(np.hypot(self.size[0], self.size[2]))
        return float(np.linalg.norm(self.size))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from world points ``(N,3)`` to the surface, negative inside a solid.

        Exact for spheres, boxes and rectangles, a lower bound for cylinders. For an
        ``inside_box`` (room walls) points inside the room are at positive distance.
        """
        local = (np.asarray(points) - self.center) @ self.rotation
        s = self.size
        if self.kind == "sphere":
            return np.linalg.norm(local, axis=1) - s[0]
        if self.kind == "cylinder":
            q = np.stack([np.linalg.norm(local[:, :2], axis=1) - s[0], np.abs(local[:, 2]) - s[2]], axis=1)
        else:
            q = np.abs(local) - s
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        if self.kind == "inside_box":
            return -sdf
        return np.abs(sdf) if self.kind == "rect" else sdf


@dataclass
class Lighting:
    """A sun (directional) and ambient light; the sky is what rays that hit nothing see."""

    sun_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.5, 0.8]))
    sun: float = 0.7
    ambient: float = 0.35
    sky: float = 1.5
    sky_texture: int = -1

    def __post_init__(self) -> None:
        d = np.asarray(self.sun_dir, dtype=np.float64)
        self.sun_dir = d / np.linalg.norm(d)


@dataclass
class Scene:
    """Primitives, their textures and the lighting; ``camera_box`` bounds where cameras may go."""

    name: str
    primitives: list[Primitive]
    textures: list[TextureSpec]
    lighting: Lighting = field(default_factory=Lighting)
    camera_box: tuple[np.ndarray, np.ndarray] = (np.full(3, -1.0), np.full(3, 1.0))
    look_box: tuple[np.ndarray, np.ndarray] = (np.full(3, -5.0), np.full(3, 5.0))
    kind: str = "room"


# --- random building blocks --------------------------------------------------------------


class _Builder:
    """Accumulates primitives and textures for one scene from one random stream."""

    def __init__(self, rng: np.random.Generator, families: tuple[str, ...] = TRAIN_FAMILIES,
                 n_textures: int = 12, contrast: tuple[float, float] = (0.15, 1.2)):
        self.rng = rng
        self.textures = [TextureSpec(str(rng.choice(families)), int(rng.integers(2**31))) for _ in range(n_textures)]
        self.contrast = contrast
        self.prims: list[Primitive] = []

    def surface(self, scale: tuple[float, float] = (0.5, 3.0)) -> dict:
        rng = self.rng
        return dict(
            texture=int(rng.integers(len(self.textures))),
            tex_scale=float(np.exp(rng.uniform(*np.log(scale)))),
            tex_offset=(float(rng.uniform(0, 100)), float(rng.uniform(0, 100))),
            albedo=float(np.exp(rng.uniform(np.log(0.08), np.log(0.9)))),
            contrast=float(rng.uniform(*self.contrast)),
        )

    def add(self, kind: str, center, size, rotation=None, **surface) -> Primitive:
        args = self.surface() | surface
        p = Primitive(kind, center, size, np.eye(3) if rotation is None else rotation, **args)
        self.prims.append(p)
        return p


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _log_uniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _lighting(rng: np.random.Generator, outdoor: bool, builder: _Builder) -> Lighting:
    elev = rng.uniform(0.3, 1.3)
    az = rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
    if outdoor:
        return Lighting(sun_dir, sun=rng.uniform(0.6, 1.2), ambient=rng.uniform(0.25, 0.5),
                        sky=rng.uniform(1.2, 3.0), sky_texture=int(rng.integers(len(builder.textures))))
    return Lighting(sun_dir, sun=rng.uniform(0.2, 0.7), ambient=rng.uniform(0.3, 0.7), sky=1.0)


# --- layouts -------------------------------------------------------------------------------


def _room_shell(b: _Builder, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half = size / 2
    b.add("inside_box", [0, 0, half[2]], half, **b.surface((0.5, 4.0)))
    # floor and ceiling with their own materials, just inside the shell
    b.add("rect", [0, 0, 0.002], [half[0], half[1], 0], **b.surface((0.5, 3.0)))
    if b.rng.random() < 0.5:
        b.add("rect", [0, 0, size[2] - 0.002], [half[0], half[1], 0], **b.surface((0.5, 3.0)))
    lo, hi = -half.copy(), half.copy()
    lo[2], hi[2] = 0.0, size[2]
    return lo, hi


def _wall_panels(b: _Builder, lo: np.ndarray, hi: np.ndarray, count: int, emission: float = 0.0) -> None:
    """Posters, doors, windows: thin rectangles just off the walls."""
    rng = b.rng
    for _ in range(count):
        wall = int(rng.integers(4))
        axis, sign = wall // 2, 1 if wall % 2 else -1
        other = 1 - axis
        w = rng.uniform(0.3, 1.5)
        h = rng.uniform(0.3, min(2.0, hi[2] - lo[2] - 0.2))
        c = np.zeros(3)
        c[axis] = (hi if sign > 0 else lo)[axis] - sign * 0.01
        c[other] = rng.uniform(lo[other] + w, hi[other] - w) if hi[other] - lo[other] > 2 * w else 0.0
        c[2] = rng.uniform(lo[2] + h / 2 + 0.1, hi[2] - h / 2 - 0.05)
        # local z along the wall normal: a rectangle in the local xy plane
        rot = np.eye(3)[:, [other, 2, axis]]
        if np.linalg.det(rot) < 0:
            rot[:, 0] *= -1
        glow = emission * rng.uniform(0.5, 1.5) if emission and rng.random() < 0.5 else 0.0
        b.add("rect", c, [w / 2, h / 2, 0], rot, emission=glow, **b.surface((0.2, 1.5)))


def _clear(p: Primitive, keep_clear: np.ndarray | None, clearance: float) -> bool:
    return keep_clear is None or len(keep_clear) == 0 or p.distance(keep_clear).min() > clearance


def furnish(b: _Builder, lo: np.ndarray, hi: np.ndarray, count: int, keep_clear: np.ndarray | None,
            clearance: float = 0.3, size_range: tuple[float, float] = (0.15, 1.2), floating: bool = False) -> None:
    """Add up to ``count`` random objects inside ``[lo, hi]`` at least ``clearance`` from ``keep_clear``."""
    rng = b.rng
    placed = 0
    for _ in range(count * 8):
        if placed >= count:
            break
        kind = str(rng.choice(["box", "box", "sphere", "cylinder"]))
        s = _log_uniform(rng, *size_range)
        if kind == "box":
            size = s * rng.uniform(0.3, 1.0, 3)
        elif kind == "sphere":
            size = np.full(3, s * 0.5)
        else:
            size = np.array([s * rng.uniform(0.15, 0.5)] * 2 + [s * rng.uniform(0.4, 1.5)])
        c = rng.uniform(lo, hi)
        if not floating:
            c[2] = lo[2] + (size[0] if kind == "sphere" else size[2])
        rot = random_rotation(rng) if floating else rot_z(rng.uniform(0, np.pi))
        p = Primitive(kind, c, size, rot, **b.surface((0.2, 2.0)))
        if _clear(p, keep_clear, clearance):
            b.prims.append(p)
            placed += 1


@dataclass
class Layout:
    """A scene shell and the boxes the camera may move in and look at (before furnishing)."""

    builder: _Builder
    kind: str
    room: tuple[np.ndarray, np.ndarray]
    camera_box: tuple[np.ndarray, np.ndarray]
    look_box: tuple[np.ndarray, np.ndarray]
    lighting: Lighting
    clutter: int
    clutter_size: tuple[float, float]
    floating: bool = False

    def finish(self, name: str, keep_clear: np.ndarray | None, clearance: float = 0.3) -> Scene:
        """Furnish the shell avoiding ``keep_clear`` (camera positions) and return the scene."""
        lo, hi = self.room
        margin = 0.05
        furnish(self.builder, lo + margin, hi - margin, self.clutter, keep_clear, clearance,
                self.clutter_size, self.floating)
        return Scene(name, self.builder.prims, self.builder.textures, self.lighting, self.camera_box,
                     self.look_box, self.kind)


def layout(kind: str, rng: np.random.Generator, families: tuple[str, ...] = TRAIN_FAMILIES,
           hdr: bool = False) -> Layout:
    """A random shell of ``kind`` (one of :data:`SCENE_KINDS`)."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"unknown scene kind {kind!r} (expected one of {SCENE_KINDS})")
    b = _Builder(rng, families)
    emission = rng.uniform(5, 30) if hdr else 0.0
    if kind == "room":
        size = np.array([rng.uniform(3, 10), rng.uniform(3, 12), rng.uniform(2.4, 4.0)])
        lo, hi = _room_shell(b, size)
        _wall_panels(b, lo, hi, int(rng.integers(2, 9)), emission)
        cam = (lo + [0.6, 0.6, 0.9], hi - [0.6, 0.6, hi[2] - 2.0])
        return Layout(b, kind, (lo, hi), cam, (lo, hi), _lighting(rng, False, b), int(rng.integers(4, 14)), (0.2, 1.4))
    if kind == "corridor":
        size = np.array([rng.uniform(2.0, 3.5), rng.uniform(15, 30), rng.uniform(2.4, 3.5)])
        lo, hi = _room_shell(b, size)
        _wall_panels(b, lo, hi, int(rng.integers(6, 16)), emission)
        cam = (np.array([-0.35, lo[1] + 1.0, 1.1]), np.array([0.35, hi[1] - 1.0, 1.8]))
        return Layout(b, kind, (lo, hi), cam, (lo, hi), _lighting(rng, False, b), int(rng.integers(4, 12)), (0.2, 0.8))
    if kind == "outdoor":
        r = rng.uniform(14, 28)
        b.add("rect", [0, 0, 0], [r + 5, r + 5, 0], **b.surface((1.0, 6.0)))
        for i in range(4):  # far facades enclosing the square, sky above
            ang = i * np.pi / 2 + rng.uniform(-0.1, 0.1)
            d = r * rng.uniform(0.7, 1.0)
            height = rng.uniform(4, 20)
            c = np.array([d * np.cos(ang), d * np.sin(ang), height / 2])
            b.add("box", c, [0.5, r * 1.2, height / 2], rot_z(ang), **b.surface((1.0, 8.0)))
        lo, hi = np.array([-r * 0.6, -r * 0.6, 0.0]), np.array([r * 0.6, r * 0.6, 6.0])
        cam = (np.array([-3.0, -3.0, 1.2]), np.array([3.0, 3.0, 2.5]))
        return Layout(b, kind, (lo, hi), cam, (lo * 0.8 + [0, 0, 1], hi * 0.8), _lighting(rng, True, b),
                      int(rng.integers(8, 24)), (0.5, 5.0))
    if kind == "tabletop":
        size = np.array([rng.uniform(3, 6), rng.uniform(3, 6), rng.uniform(2.4, 3.0)])
        lo, hi = _room_shell(b, size)
        _wall_panels(b, lo, hi, int(rng.integers(1, 5)), emission)
        top = rng.uniform(0.6, 0.9)
        b.add("box", [0, 0, top / 2], [0.8, 0.6, top / 2], **b.surface((0.2, 1.5)))
        tlo, thi = np.array([-0.7, -0.5, top]), np.array([0.7, 0.5, top + 0.4])
        cam = (np.array([-0.6, -0.9, top + 0.3]), np.array([0.6, -0.5, top + 0.8]))
        return Layout(b, kind, (tlo, thi), cam, (tlo, thi), _lighting(rng, False, b), int(rng.integers(6, 16)), (0.05, 0.3))
    size = np.array([rng.uniform(8, 20), rng.uniform(8, 20), rng.uniform(4, 10)])  # clutter
    lo, hi = _room_shell(b, size)
    cam = (lo / 3 + [0, 0, 1.0], hi / 3 + [0, 0, 1.0])
    return Layout(b, kind, (lo, hi), cam, (lo, hi), _lighting(rng, False, b), int(rng.integers(10, 30)), (0.2, 2.5),
                  floating=True)


def with_hdr(scene: Scene, sky: float = 40.0, emission: float = 60.0) -> Scene:
    """A copy with a very bright sky and glowing wall panels (a ~1000:1 dynamic range)."""
    prims = [replace(p, emission=emission) if p.kind == "rect" and p.emission > 0 else p for p in scene.primitives]
    return replace(scene, primitives=prims, lighting=replace(scene.lighting, sky=sky))
