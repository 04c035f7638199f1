"""Named simulated sequences (demo, tests, validation) and the random sequence generator.

A :class:`SequenceSpec` is a few numbers (scene kind, motion, seeds, sensor, noise); everything
else (the scene's primitives and textures, the trajectory) follows from it deterministically
through :func:`build`.

The validation set (:data:`VALIDATION`) differs from the training data that ``make-dataset``
draws (:func:`random_spec`): its surfaces carry only the texture families training never uses
(photographs and terrain maps shipped with matplotlib, Voronoi cells), its seeds are fixed and
disjoint from the training streams, and it covers the hard cases on purpose: fast motion, low
light, HDR, a 346x260 sensor, lens distortion, pure rotation, pauses, and (``val_*_rolled``)
a camera rolled about its optical axis or pitched to the floor, where "lower in the image is
nearer" no longer holds.

Training draws (:func:`random_spec`) leave the simulator's rooms no layout to learn: the camera's
roll covers the whole circle, its pitch goes up and down (a share of sequences looks at the
ground or the ceiling), and half the scenes hold their objects at random heights instead of
on the floor. ``upright=True`` draws the earlier distribution (an upright camera, objects on
the floor), the one the shipped model was trained on.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .esim import SensorConfig, random_config
from .motion import MOTION_KINDS, Trajectory, make_trajectory
from .scenes import SCENE_KINDS, Layout, Scene, layout, with_hdr
from .textures import TRAIN_FAMILIES, VALIDATION_FAMILIES

SENSORS = {"240x180": (240, 180), "346x260": (346, 260)}
_PATH_SAMPLES = 400


@dataclass(frozen=True)
class SequenceSpec:
    """Everything that defines one simulated sequence."""

    name: str
    scene: str = "room"
    motion: str = "handheld"
    seed: int = 0
    duration: float = 3.0
    sensor: tuple[int, int] = (240, 180)
    hfov_deg: float = 70.0
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    speed: float = 1.0
    shake: float = 1.0
    pauses: int = 0
    hdr: bool = False
    families: tuple[str, ...] = TRAIN_FAMILIES
    config: SensorConfig = field(default_factory=SensorConfig)
    roll_deg: float = 0.0  # camera roll about its optical axis, held over the sequence
    pitch_deg: float = 0.0  # camera pitch added to the motion's (positive: up)
    floating: bool | None = None  # objects at random heights (None: the scene kind's default)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class Sequence:
    """A built sequence: scene, trajectory, camera and sensor model."""

    spec: SequenceSpec
    scene: Scene
    trajectory: Trajectory
    camera: Camera
    config: SensorConfig


def camera_for(spec: SequenceSpec) -> Camera:
    w, h = spec.sensor
    f = 0.5 * w / np.tan(np.radians(spec.hfov_deg) / 2)
    return Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), w, h, np.array(spec.dist))


def shell_and_trajectory(spec: SequenceSpec) -> tuple[Layout, Trajectory]:
    """The unfurnished scene and the camera trajectory of ``spec`` (deterministic, cheap)."""
    rng = np.random.default_rng(spec.seed)
    shell = layout(spec.scene, rng, spec.families, hdr=spec.hdr)
    if spec.floating is not None:
        shell.floating = spec.floating
    traj = make_trajectory(spec.motion, rng, shell.camera_box, shell.look_box, spec.duration,
                           spec.speed, spec.shake, spec.pauses)
    return shell, with_attitude(traj, np.radians(spec.pitch_deg), np.radians(spec.roll_deg))


def with_attitude(traj: Trajectory, pitch: float, roll: float) -> Trajectory:
    """``traj`` pitched by ``pitch`` and then rolled about the optical axis by ``roll`` (radians),
    on top of its own pan/tilt/roll (a constant added to the angle spline moves every pose by it)."""
    if not (pitch or roll):
        return traj
    angles = np.zeros((4, 3)) if traj.angles is None else traj.angles
    return replace(traj, angles=angles + [0.0, pitch, roll])


def build(spec: SequenceSpec) -> Sequence:
    """Scene, trajectory and camera of ``spec`` (deterministic)."""
    shell, traj = shell_and_trajectory(spec)
    path = traj.poses(np.linspace(0, spec.duration, _PATH_SAMPLES))[:, :3, 3]
    scene = shell.finish(spec.name, path, clearance=0.3 if spec.scene != "tabletop" else 0.12)
    if spec.hdr:
        scene = with_hdr(scene)
    return Sequence(spec, scene, traj, camera_for(spec), spec.config)


LOOK_AT_SURFACE = 0.2  # share of training sequences pitched to the ground or the ceiling
FLOATING = 0.5  # share of training scenes (besides clutter, always) with objects at random heights


def random_spec(seed: int, duration: float = 2.0, sensor: tuple[int, int] | None = None,
                upright: bool = False) -> SequenceSpec:
    """A random training sequence: scene kind, motion, speed, shake, pauses, lens and sensor noise,
    and (unless ``upright``) the camera's roll, pitch and the objects' heights (module docstring).
    The upright draws are the earlier ones exactly: the attitude is drawn after everything else."""
    rng = np.random.default_rng([seed, 7])  # salted: never one of the catalogue's seeds
    if sensor is None:
        sensor = SENSORS["240x180"] if rng.random() < 0.7 else SENSORS["346x260"]
    dist = (0.0,) * 5
    if rng.random() < 0.3:
        dist = (float(rng.uniform(-0.3, 0.1)), float(rng.uniform(-0.05, 0.1)), 0.0, 0.0, 0.0)
    spec = SequenceSpec(
        name=f"random_{seed}",
        scene=str(rng.choice(SCENE_KINDS)),
        motion=str(rng.choice(MOTION_KINDS, p=[0.35, 0.15, 0.15, 0.1, 0.15, 0.1])),
        seed=int(rng.integers(2**31)),
        duration=duration,
        sensor=tuple(sensor),
        hfov_deg=float(rng.uniform(55, 95)),
        dist=dist,
        speed=float(np.exp(rng.uniform(np.log(0.3), np.log(3.0)))),
        shake=float(rng.uniform(0, 2)),
        pauses=int(rng.random() < 0.2),
        hdr=bool(rng.random() < 0.1),
        config=random_config(rng),
    )
    return spec if upright else _free_attitude(spec, rng)


def _free_attitude(spec: SequenceSpec, rng: np.random.Generator) -> SequenceSpec:
    """``spec`` with a roll uniform over the circle, a pitch up or down (to the ground or the
    ceiling in a share :data:`LOOK_AT_SURFACE`; outdoors only the ground: the sky has no depth)
    and, in a share :data:`FLOATING` of the scenes, objects at random heights."""
    roll = rng.uniform(-180.0, 180.0)
    if rng.random() < LOOK_AT_SURFACE:
        up = spec.scene != "outdoor" and rng.random() < 0.5
        pitch = rng.uniform(55.0, 85.0) * (1 if up else -1)
    else:
        pitch = rng.uniform(-30.0, 30.0)
    floating = True if spec.scene == "clutter" else bool(rng.random() < FLOATING)
    return replace(spec, roll_deg=float(roll), pitch_deg=float(pitch), floating=floating)


DEMO = SequenceSpec("demo", scene="room", motion="handheld", seed=1, duration=2.5, speed=1.0, shake=1.0,
                    config=SensorConfig(max_flow_px=1.0, base_rate_hz=250.0))

_VAL = dict(families=VALIDATION_FAMILIES, duration=2.0)
_FAST = dict(max_flow_px=1.0, base_rate_hz=250.0)  # 1 sensor pixel is under half a model-grid cell
VALIDATION: tuple[SequenceSpec, ...] = (
    SequenceSpec("val_office_handheld", scene="room", motion="handheld", seed=9101, config=SensorConfig(**_FAST),
                 **_VAL),
    SequenceSpec("val_corridor_fast", scene="corridor", motion="forward", seed=9102, speed=3.0, shake=2.0,
                 sensor=(346, 260), config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_street_slider", scene="outdoor", motion="slider", seed=9103, sensor=(346, 260),
                 config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_lowlight_room", scene="room", motion="orbit", seed=9104,
                 config=SensorConfig.preset("lowlight", **_FAST), **_VAL),
    SequenceSpec("val_hdr_window", scene="room", motion="rotation", seed=9105, hdr=True, sensor=(346, 260),
                 config=SensorConfig.preset("hdr", **_FAST), **_VAL),
    SequenceSpec("val_tabletop_closeup", scene="tabletop", motion="handheld", seed=9106, speed=0.7,
                 config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_square_rotation", scene="outdoor", motion="rotation", seed=9107, speed=2.0,
                 config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_hall_shake", scene="clutter", motion="shake", seed=9108, shake=4.0, sensor=(346, 260),
                 dist=(-0.25, 0.05, 0.0, 0.0, 0.0), config=SensorConfig.preset("noisy", **_FAST), **_VAL),
    SequenceSpec("val_gallery_pauses", scene="room", motion="handheld", seed=9109, pauses=2,
                 config=SensorConfig(**_FAST), **_VAL),
    # the camera rolled or pitched to the floor: the training rooms' layout no longer holds
    SequenceSpec("val_office_rolled", scene="room", motion="handheld", seed=9111, roll_deg=90.0,
                 config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_corridor_rolled", scene="corridor", motion="forward", seed=9112, speed=2.0, shake=1.0,
                 roll_deg=180.0, sensor=(346, 260), config=SensorConfig(**_FAST), **_VAL),
    SequenceSpec("val_floor_rolled", scene="room", motion="orbit", seed=9113, pitch_deg=-60.0, roll_deg=-135.0,
                 config=SensorConfig(**_FAST), **_VAL),
)

CATALOGUE: dict[str, SequenceSpec] = {s.name: s for s in (DEMO, *VALIDATION)}


def lookup(name: str, seed: int | None = None, duration: float | None = None,
           sensor: tuple[int, int] | None = None, motion: str | None = None,
           preset: str | None = None) -> SequenceSpec:
    """The catalogue entry ``name`` (or ``random`` with ``seed``), with optional overrides."""
    if name == "random":
        spec = random_spec(0 if seed is None else seed, duration or 2.0, sensor)
        seed = None
    elif name in CATALOGUE:
        spec = CATALOGUE[name]
    elif name in SCENE_KINDS:
        spec = SequenceSpec(name, scene=name)
    else:
        known = ", ".join(["random", *SCENE_KINDS, *CATALOGUE])
        raise InputError("--scene", f"unknown scene {name!r} (known: {known})")
    changes = {}
    if seed is not None:
        changes["seed"] = seed
    if duration is not None:
        changes["duration"] = duration
    if sensor is not None:
        changes["sensor"] = tuple(sensor)
    if motion is not None:
        if motion not in MOTION_KINDS:
            raise InputError("--motion", f"unknown motion {motion!r} (known: {', '.join(MOTION_KINDS)})")
        changes["motion"] = motion
    if preset is not None:
        changes["config"] = SensorConfig.preset(preset)
    return replace(spec, **changes) if changes else spec
