"""Synthetic scenes with known truth for the geometric front end's tests (test_frontend.py,
test_fused.py): 3D points, smooth camera trajectories, their pixel tracks, event windows of a
moving textured pattern, and an oracle pair model (exact pointmaps of the same scene).

* :func:`cloud` is a cloud of random points at 2-5 m in front of the trajectories; :func:`room`
  points on the inside walls of ``mapping.synthetic``'s room, so that an oracle pair model
  (:class:`RoomPairModel`, ``synthetic.pair_outputs``) gives pointmaps of the very surfaces the
  tracks lie on.
* :func:`tracks` projects points to pixels: the odometry's input (ids = point indices).
* :meth:`EventScene.window` makes the events of one window: every visible point projected at
  ``substeps`` times inside the window, a few events scattered around each projection (what an
  edge of texture gives an event camera), so that an event frame shows blobs that move with the
  scene; :func:`room_event_scene` is the room sweep the source and loop tests share,
  :func:`paused_scene` the same sweep with a pause (windows without events).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from event3r_stream.events import Events
from event3r_stream.mapping import synthetic
from event3r_stream.mapping.sim3 import so3_exp
from event3r_stream.windowing import EventWindow

ROOM = (3.0, 1.5, 3.0)  # half extents of synthetic.room_pointmap's box (what pair_outputs renders)


def pose(eye, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``T_wc`` (x right, y down, z forward) at ``eye``, turned by yaw (about y), pitch (x), roll (z)."""
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.0, yaw, 0.0])) @ so3_exp(np.array([pitch, 0.0, 0.0])) @ \
        so3_exp(np.array([0.0, 0.0, roll]))
    T[:3, 3] = eye
    return T


def smooth_trajectory(n: int = 40, span: float = 0.6, yaw_deg: float = 6.0, start=(-0.3, 0.0, 0.0),
                      heading_deg: float = 0.0) -> np.ndarray:
    """``(n, 4, 4)`` poses: a sideways sweep of ``span`` metres with a little rise and forward
    motion, the camera yawing by up to ``yaw_deg`` and pitching slightly (translation and rotation);
    the whole path turned by ``heading_deg`` about the vertical, around ``start``."""
    s = np.linspace(0.0, 1.0, n)
    heading = so3_exp(np.array([0.0, np.radians(heading_deg), 0.0]))
    out = []
    for si in s:
        step = np.array([span * si, 0.04 * np.sin(2 * np.pi * si), 0.25 * span * si])
        eye = np.asarray(start, float) + heading @ step
        T = pose(eye, yaw=np.radians(yaw_deg) * np.sin(np.pi * si), pitch=np.radians(2.0) * si)
        T[:3, :3] = heading @ T[:3, :3]
        out.append(T)
    return np.stack(out)


def rotation_trajectory(n: int = 30, yaw_deg: float = 15.0, pitch_deg: float = 4.0) -> np.ndarray:
    """``(n, 4, 4)`` poses turning about the origin (no translation at all)."""
    s = np.linspace(0.0, 1.0, n)
    return np.stack([pose(np.zeros(3), yaw=np.radians(yaw_deg) * si, pitch=np.radians(pitch_deg) * si) for si in s])


def cloud(n: int = 400, seed: int = 0, depth=(2.0, 5.0), half_width: float = 2.2, half_height: float = 1.6
          ) -> np.ndarray:
    """``(n, 3)`` random world points at depths ``depth`` in front of the origin (z forward)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(*depth, n)
    return np.stack([rng.uniform(-half_width, half_width, n) * z / 3.5,
                     rng.uniform(-half_height, half_height, n) * z / 3.5, z], axis=1)


def room(n: int = 6000, seed: int = 0, half_extent=ROOM) -> np.ndarray:
    """``(n, 3)`` random points on the six inside faces of the room, by area."""
    rng = np.random.default_rng(seed)
    e = np.asarray(half_extent, float)
    areas = np.array([e[1] * e[2], e[1] * e[2], e[0] * e[2], e[0] * e[2], e[0] * e[1], e[0] * e[1]])
    face = rng.choice(6, n, p=areas / areas.sum())
    P = rng.uniform(-1, 1, (n, 3)) * e
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    P[np.arange(n), axis] = sign * e[axis]
    return P


def project(T_wc: np.ndarray, X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame depth ``(N,)`` and pixels ``(N, 2)`` of world points ``X``."""
    Xc = (X - T_wc[:3, 3]) @ T_wc[:3, :3]
    z = Xc[:, 2]
    uv = Xc[:, :2] / np.where(z > 1e-9, z, 1e-9)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return z, uv


def tracks(T_wc: np.ndarray, X: np.ndarray, K: np.ndarray, width: int, height: int,
           rng: np.random.Generator | None = None, noise_px: float = 0.3, border: float = 3.0
           ) -> tuple[np.ndarray, np.ndarray]:
    """The visible points' ids (indices into ``X``) and noisy pixels: one window's tracks."""
    z, uv = project(T_wc, X, K)
    ok = (z > 0.1) & (uv[:, 0] >= border) & (uv[:, 0] < width - border) & (uv[:, 1] >= border) & \
        (uv[:, 1] < height - border)
    ids = np.flatnonzero(ok)
    uv = uv[ids]
    if rng is not None and noise_px > 0:
        uv = uv + rng.normal(size=uv.shape) * noise_px
    return ids.astype(np.int64), uv


def interpolate(T_a: np.ndarray, T_b: np.ndarray, a: float) -> np.ndarray:
    """The pose a share ``a`` of the way from ``T_a`` to ``T_b`` (linear position, geodesic rotation)."""
    from event3r_stream.mapping.sim3 import so3_log

    T = np.eye(4)
    T[:3, :3] = T_a[:3, :3] @ so3_exp(a * so3_log(T_a[:3, :3].T @ T_b[:3, :3]))
    T[:3, 3] = (1 - a) * T_a[:3, 3] + a * T_b[:3, 3]
    return T


@dataclass
class EventScene:
    """A camera moving through points, cut into event windows of ``dt_us`` (window k spans
    ``[k dt, (k+1) dt)``; ``truth[k]`` is the pose at its centre time)."""

    X: np.ndarray
    K: np.ndarray
    width: int
    height: int
    truth: np.ndarray  # (N, 4, 4) at the windows' centre times
    dt_us: int = 50_000
    substeps: int = 20
    per_point: int = 3
    jitter_px: float = 0.6
    seed: int = 0

    def __len__(self) -> int:
        return len(self.truth)

    def t_ref_s(self, k: int) -> float:
        return (k + 0.5) * self.dt_us * 1e-6

    def pose_at(self, s: float) -> np.ndarray:
        """The pose at fractional window index ``s`` (``s = k``: the centre of window k)."""
        n = len(self.truth)
        s = float(np.clip(s, 0, n - 1))
        i = min(int(np.floor(s)), n - 2)
        return interpolate(self.truth[i], self.truth[i + 1], s - i)

    def window(self, k: int, empty: bool = False) -> EventWindow:
        """Window ``k``'s events (none with ``empty``: a pause)."""
        t0 = k * self.dt_us
        if empty:
            return EventWindow(Events.from_arrays([], [], [], [], self.width, self.height), t0, self.dt_us, k)
        rng = np.random.default_rng(self.seed * 100_003 + k)
        xs, ys, ts = [], [], []
        for j in range(self.substeps):
            frac = (j + 0.5) / self.substeps
            z, uv = project(self.pose_at(k - 0.5 + frac), self.X, self.K)
            ok = (z > 0.1) & (uv[:, 0] > -2) & (uv[:, 0] < self.width + 1) & (uv[:, 1] > -2) & \
                (uv[:, 1] < self.height + 1)
            uv = np.repeat(uv[ok], self.per_point, axis=0)
            uv = np.rint(uv + rng.normal(size=uv.shape) * self.jitter_px).astype(np.int64)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
            uv = uv[inside]
            xs.append(uv[:, 0])
            ys.append(uv[:, 1])
            ts.append(np.full(len(uv), t0 + int(frac * self.dt_us)))
        x, y, t = np.concatenate(xs), np.concatenate(ys), np.concatenate(ts)
        order = np.argsort(t, kind="stable")
        p = rng.integers(0, 2, len(t))
        return EventWindow(Events.from_arrays(x[order], y[order], t[order], p, self.width, self.height),
                           t0, self.dt_us, k)


def ate(truth: np.ndarray, estimate: np.ndarray, stamps: np.ndarray | None = None) -> dict[str, float]:
    """``metrics.trajectory_metrics`` (Sim(3)-aligned ATE, path length) of ``(N, 4, 4)`` poses."""
    from event3r_stream.metrics import trajectory_metrics
    from event3r_stream.poses import tum_rows

    stamps = 0.05 * np.arange(len(truth)) if stamps is None else np.asarray(stamps, float)
    return trajectory_metrics(tum_rows(stamps, np.asarray(truth)), tum_rows(stamps, np.asarray(estimate)))


def rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle (degrees) of ``R_a^T R_b``."""
    c = (np.trace(R_a.T @ R_b) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --- an oracle pair model on the room ---------------------------------------------------------


class _Prediction:
    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays

    def numpy(self) -> dict[str, np.ndarray]:
        return self.arrays


@dataclass(frozen=True)
class ModelConfig:
    """The part of a predictor's config that ``assembly.build_reconstruction`` reads."""

    width: int
    height: int
    bins: int = 5


class RoomPairModel:
    """A pair model (encode / predict_encoded / descriptor) whose "encoding" of a window is the
    index stored in its voxel grid's first cell, answering with the room's pointmaps at the true
    poses (``synthetic.pair_outputs``: each order in its own scale, confidence flat at 1).

    ``wrong``: the view b of every pair is rendered at a pose turned by ``wrong_deg`` about y and
    moved by ``wrong_shift`` (world units) from the truth: a confident, self-consistent and wrong
    relative pose.
    """

    def __init__(self, truth: np.ndarray, K: np.ndarray, width: int, height: int, rel_noise: float = 0.003,
                 wrong: bool = False, wrong_deg: float = 8.0, wrong_shift: float = 0.3, seed: int = 0):
        self.truth = np.asarray(truth)
        self.K = np.asarray(K, float)
        self.config = ModelConfig(width, height)
        self.rel_noise = rel_noise
        self.wrong = wrong
        self.wrong_deg = wrong_deg
        self.wrong_shift = wrong_shift
        self.rng = np.random.default_rng(seed)
        self.pairs = 0

    def encode(self, vox: np.ndarray) -> int:
        return int(round(float(np.asarray(vox).flat[0])))

    def predict_encoded(self, i: int, j: int) -> _Prediction:
        self.pairs += 1
        T_a, T_b = self.truth[i], self.truth[j].copy()
        if self.wrong and i != j:
            T_b = T_b @ pose([self.wrong_shift, 0.0, 0.0], yaw=np.radians(self.wrong_deg))
        W, H = self.config.width, self.config.height
        ab, ba = synthetic.pair_outputs(T_a, T_b, self.K, W, H, self.rng, rel_noise=self.rel_noise,
                                        scales=tuple(self.rng.uniform(0.7, 1.4, 2)))
        flat = np.ones((1, H, W))
        return _Prediction({"pts1": ab.pts1[None], "conf1": flat, "pts2_in_1": ab.pts2[None], "conf2_in_1": flat,
                            "pts2": ba.pts1[None], "conf2": flat, "pts1_in_2": ba.pts2[None], "conf1_in_2": flat})

    def descriptor(self, i: int) -> np.ndarray:
        return np.ones(8) / np.sqrt(8)


# --- the event scene the GeometricSource and FusedReconstruction tests share ------------------

EVENT_SIZE = (240, 180)  # sensor (width, height)
EVENT_FOCAL = 220.0
GRID_SIZE = (48, 36)  # the pair model's depth grid


def event_camera():
    """The simulated sensor: an undistorted pinhole, 240x180, about 57 degrees wide."""
    from event3r_stream.camera import Camera

    W, H = EVENT_SIZE
    return Camera.pinhole(EVENT_FOCAL, EVENT_FOCAL, (W - 1) / 2, (H - 1) / 2, W, H)


def room_trajectory(n: int = 40) -> np.ndarray:
    """A 1 m sweep through the room towards one of its corners (2.5 cm and about 0.15 degrees a
    50 ms window: a slow hand-held pace), walls at 1.5-4 m."""
    return smooth_trajectory(n, span=1.0, start=(0.5, 0.0, 0.0), heading_deg=40.0)


_EVENT_SCENES: dict[int, tuple[EventScene, list[EventWindow]]] = {}


def room_event_scene(n: int = 40) -> tuple[EventScene, list[EventWindow]]:
    """The room's event scene along :func:`room_trajectory` and its windows (made once per
    process: the tests only read them)."""
    if n not in _EVENT_SCENES:
        W, H = EVENT_SIZE
        scene = EventScene(room(8000, seed=0), event_camera().K, W, H, room_trajectory(n))
        _EVENT_SCENES[n] = (scene, [scene.window(k) for k in range(n)])
    return _EVENT_SCENES[n]


def paused_scene(pause_at: int = 22, pause: int = 4, n: int = 40) -> tuple[EventScene, list[EventWindow], list[int]]:
    """The room sweep with the camera standing still for ``pause`` windows from ``pause_at``
    (no events then: those windows are empty)."""
    T = room_trajectory(n - pause)
    T = np.concatenate([T[:pause_at], np.repeat(T[pause_at - 1:pause_at], pause, axis=0), T[pause_at:]])
    W_, H_ = EVENT_SIZE
    scene = EventScene(room(8000, seed=0), event_camera().K, W_, H_, T)
    empty = set(range(pause_at, pause_at + pause))
    return scene, [scene.window(k, empty=k in empty) for k in range(len(T))], sorted(empty)
