"""Window positions smoothed with the IMU where the visual-inertial start never came.

Without that start (too short a map, too little excitation for the scale's gate), the IMU only
turns the windows; their positions are PnP's and the keyframes', whose errors are those of a
monocular map: a few millimetres to centimetres per window at metres of depth, and shake under a
pixel of parallax not seen at all. Yet between windows 50 ms apart the accelerometer measures
the motion finely, once gravity, the velocities, the accelerometer's bias and the visual map's
scale are known, and the windows' visual positions over a few seconds measure those.

So at the stream's end, with the windows' rotations held, one linear least-squares solve over
each stretch of the trajectory (at most ``smooth_max_span_s``, cut at IMU gaps) takes, in a
metric frame turned like the visual world:

* unknowns: each window's position ``p_i`` and velocity ``v_i``, gravity ``g`` (free in a first
  pass, then on the sphere ``|g| = 9.81`` in its tangent), the visual scale ``s`` and the
  accelerometer's bias ``b`` (prior ``bias_acc_sigma``);
* each IMU step between windows (preintegrated, its noise from the preintegration's covariance)::

      p_j = p_i + v_i dt + g dt^2 / 2 + R_i (dp_ij + Jp b)
      v_j = v_i + g dt + R_i (dv_ij + Jv b)

* each window the visual odometry placed (PnP, a keyframe, the map's start) ``p_i = s c_i``, at
  ``smooth_position_sigma`` scene depths: loose, because the visual errors are a drift, correlated
  over many windows, not a white noise (the residuals' own spread, about a third of it, is tried
  in EVALUATION.md and follows the visual drift again);
* a map started after a loss has a scale of its own (the new map's first two keyframes set it)
  and starts where the prediction put it: its windows are ``p_i = s_m c_i + o_m``, each later map
  with a scale ``s_m`` and an offset ``o_m`` of its own, where two of its windows or more were
  placed and its scale comes out measured (standard error under ``smooth_max_scale_error``);
  a map that does not measure its scale measures nothing the IMU can use: its windows are
  carried by the IMU alone, and the map follows them by the mean of its placed windows' shifts.
  Each later map's similarity onto the first one's world is kept
  (``WindowSteps.moved``): the reconstruction moves its keyframes and pointmaps with its windows.

The windows' positions become ``p_i / s`` (the first map's unit is kept): the visual map for
the slow motion, the IMU for the fast. Stretches are solved apart (one scale, gravity and bias
each), so where one ends the next may start off by under the visual sigma (4 mm at 1 cm on the
tests' analytic motion, where a window's own step is 1 mm at most). A stretch whose scale is not
measured (its standard error over ``smooth_max_scale_error``: any scale explains its IMU) is
solved again with the scale held, at a decade of values about a metre per world unit
(``HELD_SCALES``): a camera that does not accelerate (a slider) gives the same positions at all
of them, a straight constant-speed line whatever the scale, and they are taken (at the middle
value) where they agree within ``smooth_held_tolerance`` of the position sigma; else, or where
the free gravity is off by over ``max_gravity_error``, the stretch keeps its positions.

Where the visual-inertial start came only at the stream's end (``Odometry.final_inertial``),
the world is metric in the unit of the map it measured: that map takes the first map's place in
each stretch that holds it (the others, earlier ones too, are taken onto it), so that the
positions stay metric. Its scale is solved as any other: the start's, from the tracks and the
IMU together, sets the unit, the smoothing's the IMU's share of the shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg

from ..imu import GRAVITY
from .inertial import Inertial, InertialConfig, acc_jacobian, tangent_basis
from .sim3 import Sim3

HELD_SCALES = (0.5, float(np.sqrt(0.5 * 5.0)), 5.0)  # metres per world unit (its first map's median scene
# depth): a decade, the low, the middle (taken) and the high, at which an unmeasured scale is held


@dataclass(frozen=True)
class ImuStep:
    """The IMU between two windows, preintegrated at a zero accelerometer bias: the position and
    velocity increments in the first window's camera frame, their derivatives in that bias, and
    their sigmas."""

    dt: float
    dp: np.ndarray
    dv: np.ndarray
    Jp: np.ndarray
    Jv: np.ndarray
    sigma_p: float
    sigma_v: float


def imu_step(inertial: Inertial, t0_s: float, t1_s: float, gyro_bias: np.ndarray) -> ImuStep | None:
    """:class:`ImuStep` from ``t0_s`` to ``t1_s`` (None where the IMU does not cover it)."""
    if t1_s <= t0_s or not inertial.covers(t0_s, t1_s):
        return None
    bias = np.concatenate([np.zeros(3), gyro_bias])
    pim = inertial.preintegrate(t0_s, t1_s, bias)
    Jp, Jv = acc_jacobian(pim, bias)
    cov = np.diag(pim.preintMeasCov())  # rotation, position, velocity, then the biases'
    floor = 1e-4  # the integration's own error (m, m/s): a sample's hold against the true motion
    return ImuStep(pim.deltaTij(), np.asarray(pim.deltaPij()), np.asarray(pim.deltaVij()), Jp, Jv,
                   float(np.sqrt(cov[3:6].mean())) + floor, float(np.sqrt(cov[6:9].mean())) + floor)


class WindowSteps:
    """The windows of a run as the IMU saw them: each window's time, whether the visual odometry
    measured its position, the map it belongs to, and the IMU step from the window before (kept as
    it comes: the IMU's buffer forgets old samples, a step's dozen numbers stay)."""

    def __init__(self, inertial: Inertial):
        self.inertial = inertial
        self.times: list[float] = []
        self.measured: list[bool] = []
        self.maps: list[int] = []
        self.steps: list[ImuStep | None] = []  # steps[i]: from window i - 1 to i (None first, or at a gap)
        self.smoothed = 0  # windows whose positions :meth:`smooth` set
        self.moved: dict[int, Sim3] = {}  # map -> the similarity :meth:`smooth` took its world by

    def add(self, t_s: float, measured: bool, gyro_bias: np.ndarray, map_id: int = 0) -> None:
        previous = self.times[-1] if self.times else None
        self.steps.append(None if previous is None else imu_step(self.inertial, previous, t_s, gyro_bias))
        self.times.append(t_s)
        self.measured.append(measured)
        self.maps.append(map_id)

    def smooth(self, t_s: np.ndarray, R_wc: np.ndarray, centres: np.ndarray, sigma: float,
               metric: int | None = None) -> np.ndarray:
        """The positions of the windows at ``t_s`` (with rotations ``R_wc`` (N, 3, 3) and
        positions ``centres`` (N, 3), in the world's unit) smoothed with the IMU, each stretch
        by :func:`smooth_positions` (``sigma``: a measured position's error, world units), in
        time order: a later map that a stretch takes onto an earlier one's world stays there in
        the stretches after (:attr:`moved`: each such map's similarity). Windows not added here
        keep theirs; :attr:`smoothed` counts those it set. ``metric``: the map whose scale is
        metric (:func:`smooth_positions`)."""
        out = np.array(centres, dtype=np.float64)
        self.smoothed, self.moved = 0, {}
        row = {t: i for i, t in enumerate(np.asarray(t_s, dtype=np.float64).tolist())}
        rows = [row.get(t) for t in self.times]
        joined = [i > 0 and step is not None and rows[i] is not None and rows[i - 1] is not None
                  for i, step in enumerate(self.steps)]
        cfg = self.inertial.config
        for piece in _stretches(self.times, joined, cfg.smooth_max_span_s):
            r = np.array([rows[i] for i in piece])
            maps = np.array([self.maps[i] for i in piece])
            for m, G in self.moved.items():
                on = r[maps == m]
                out[on] = G.apply(out[on])
            if len(piece) < 2:
                continue
            steps = [self.steps[i] for i in piece[1:]]
            found = smooth_positions(R_wc[r], out[r], np.array([self.measured[i] for i in piece]), steps, sigma, cfg,
                                     maps, metric)
            if found is not None:
                out[r] = found.positions
                self.smoothed += len(r)
                self.moved.update({m: G @ self.moved.get(m, Sim3.identity()) for m, G in found.maps.items()})
        return out


def _stretches(times: list[float], joined: list[bool], max_span_s: float) -> list[list[int]]:
    """Runs of consecutive windows, each ``joined`` to the one before (by an IMU step), each run
    at most ``max_span_s`` long."""
    out: list[list[int]] = []
    for i, t in enumerate(times):
        if out and joined[i] and t - times[out[-1][0]] <= max_span_s:
            out[-1].append(i)
        else:
            out.append([i])
    return out


class _Rows:
    """A sparse least-squares system built row by row (each row weighted by 1 / sigma)."""

    def __init__(self, unknowns: int):
        self.n = unknowns
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.rhs: list[float] = []

    def add(self, entries: list[tuple[int, float]], rhs: float, sigma: float) -> None:
        r = len(self.rhs)
        for c, v in entries:
            self.rows.append(r)
            self.cols.append(c)
            self.vals.append(v / sigma)
        self.rhs.append(rhs / sigma)

    def solve(self, of: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """The least-squares solution and the standard errors of the unknowns ``of`` (the stated
        sigmas inflated by the fit's own residual, where it is larger)."""
        A = sparse.csr_matrix((self.vals, (self.rows, self.cols)), shape=(len(self.rhs), self.n))
        b = np.asarray(self.rhs)
        norms = np.sqrt(np.asarray(A.multiply(A).sum(axis=0))).ravel()
        norms = np.maximum(norms, 1e-12)
        As = A @ sparse.diags(1.0 / norms)
        lu = sparse_linalg.splu((As.T @ As).tocsc())
        x = lu.solve(As.T @ b) / norms
        variance = np.array([lu.solve(np.eye(1, self.n, i).ravel())[i] / norms[i] ** 2 for i in of])
        dof = max(A.shape[0] - A.shape[1], 1)
        chi2 = float(np.sum((A @ x - b) ** 2)) / dof
        return x, np.sqrt(max(chi2, 1.0) * np.maximum(variance, 0.0))


@dataclass(frozen=True)
class Smoothed:
    """One stretch's window positions, in the unit of its first map, and the similarity that takes
    each later map of the stretch onto the first (a map started after a loss has its own scale)."""

    positions: np.ndarray  # (N, 3)
    maps: dict[int, Sim3]


@dataclass(frozen=True)
class _Unknowns:
    """Where a stretch's unknowns sit: ``[p_0, v_0, .. p_n, v_n]``, gravity (3 free, or 2 in its
    tangent), one scale per map, the accelerometer's bias (3), then an offset (3) per map but the
    first."""

    n: int
    gravity: int  # 3, or 2
    scale_of: dict[int, int]  # map -> the index of its scale among the scales
    offset_of: dict[int, int]  # map -> the index of its offset among the offsets

    @property
    def scales(self) -> int:
        return 6 * self.n + self.gravity

    @property
    def bias(self) -> int:
        return self.scales + len(self.scale_of)

    @property
    def offsets(self) -> int:
        return self.bias + 3

    @property
    def size(self) -> int:
        return self.offsets + 3 * len(self.offset_of)


def smooth_positions(R_wc: np.ndarray, centres: np.ndarray, measured: np.ndarray, steps: list[ImuStep],
                     sigma: float, config: InertialConfig = InertialConfig(),
                     maps: np.ndarray | None = None, metric: int | None = None) -> Smoothed | None:
    """One stretch's window positions (see the module docstring): ``R_wc`` (N, 3, 3) and
    ``centres`` (N, 3) of its windows, ``measured`` (N,) those the visual odometry placed,
    ``steps[i]`` the IMU from window ``i`` to ``i + 1``; ``sigma``: a measured position's error
    (world units); ``maps`` (N,): the map each window belongs to (one map if None). Every map
    after the first has a scale and an offset of its own, where it placed two windows or more and
    that scale comes out measured; a map that does not measure its scale measures nothing the IMU
    can use: its windows are carried by the IMU alone, and its similarity is a translation, the
    mean of its placed windows' shifts. ``metric``: the map in whose unit the world is metric
    (the stream end's visual-inertial start measured it there): where it placed two windows or
    more it takes the first map's place, so that the positions come out in its unit and the other
    maps are taken onto it. None where the stretch does not measure its (first map's) scale or
    gravity."""
    n = len(centres)
    if measured.sum() < config.smooth_min_windows:
        return None
    maps = np.zeros(n, np.int64) if maps is None else np.asarray(maps)
    present = list(dict.fromkeys(maps[measured].tolist()))  # in time order
    placed = {m: int(np.sum(measured & (maps == m))) for m in present}
    first = metric if placed.get(metric, 0) >= 2 else present[0]
    own = [first] + [m for m in present if m != first and placed[m] >= 2]
    held = None
    while True:
        used = measured & np.isin(maps, own)
        found = _solve(R_wc, centres, used, steps, sigma, config, maps, own, held)
        if found is not None:
            x, at, scale, error = found
            measures = {m: scale[m] > 0 and error[m] <= config.smooth_max_scale_error * scale[m] for m in own}
        if found is None or not measures[first]:  # (a free scale that came out not positive either)
            if held is not None or not _scale_free(R_wc, centres, used, steps, sigma, config, maps, own):
                return None
            held = HELD_SCALES[1]
            continue
        weak = [m for m in own[1:] if not measures[m]]
        if not weak:
            break
        own = [m for m in own if m not in weak]
    origin = centres[used].mean(axis=0)
    positions = _positions(x, n, scale[first]) + origin
    moved = {}
    for m in own[1:]:
        k = scale[m] / scale[first]
        offset = x[at.offsets + 3 * at.offset_of[m]:at.offsets + 3 * at.offset_of[m] + 3] / scale[first]
        moved[m] = Sim3(np.eye(3), (1.0 - k) * origin + offset, k)
    for m in (m for m in present if m not in own):  # left to the IMU
        placed = measured & (maps == m)
        moved[m] = Sim3(np.eye(3), (positions[placed] - centres[placed]).mean(axis=0), 1.0)
    return Smoothed(positions, moved)


def _positions(x: np.ndarray, n: int, scale: float) -> np.ndarray:
    """The ``n`` windows' positions of a solve ``x``, in its first map's unit (about the placed
    windows' mean)."""
    return x[:6 * n].reshape(n, 6)[:, :3] / scale


def _scale_free(R_wc: np.ndarray, centres: np.ndarray, measured: np.ndarray, steps: list[ImuStep], sigma: float,
                config: InertialConfig, maps: np.ndarray, own: list[int]) -> bool:
    """Whether the stretch's positions (in world units) come out the same, within
    ``smooth_held_tolerance`` of ``sigma`` (RMS), with the first map's scale held at the low and the
    high of :data:`HELD_SCALES`: its IMU measures no acceleration that a scale would have to explain."""
    positions = []
    for held in (HELD_SCALES[0], HELD_SCALES[-1]):
        found = _solve(R_wc, centres, measured, steps, sigma, config, maps, own, held)
        if found is None:
            return False
        x, _, scale, _ = found
        positions.append(_positions(x, len(centres), scale[own[0]]))
    gap = float(np.sqrt(np.mean(np.sum((positions[0] - positions[1]) ** 2, axis=1))))
    return gap <= config.smooth_held_tolerance * sigma


def _solve(R_wc: np.ndarray, centres: np.ndarray, measured: np.ndarray, steps: list[ImuStep], sigma: float,
           config: InertialConfig, maps: np.ndarray, own: list[int], held: float | None = None):
    """The stretch's solve (gravity free, then twice on the sphere about the last direction), each
    map of ``own`` (the first first) with its scale and, after the first, its offset:
    ``(x, unknowns, scale per map, its standard error per map)``, or None where gravity is off or
    nothing measures the scale. ``held``: the first map's scale held there (metres per world unit)."""
    n = len(centres)
    scale_of = {m: i for i, m in enumerate(own)}
    offset_of = {m: i for i, m in enumerate(own[1:])}
    c = centres - centres[measured].mean(axis=0)
    g: np.ndarray | None = None
    s = 1.0
    for _ in range(3):
        at = _Unknowns(n, 3 if g is None else 2, scale_of, offset_of)
        system = _equations(R_wc, c, measured, steps, g, (s if held is None else held) * sigma, config.bias_acc_sigma,
                            maps, at)
        if held is not None:
            system.add([(at.scales, 1.0)], held, 1e-6 * held)
        try:
            x, errors = system.solve([at.scales + i for i in range(len(own))])
        except RuntimeError:  # singular: nothing measures the scale (placed windows that did not move)
            return None
        scales = x[at.scales:at.scales + len(own)]
        s = float(scales[0])
        if not (s > 0 and np.isfinite(s)):
            return None
        if g is None:
            g = x[6 * n:6 * n + 3]
            if abs(float(np.linalg.norm(g)) / GRAVITY - 1.0) > config.max_gravity_error:
                return None
        else:
            g = g + tangent_basis(g) @ x[6 * n:6 * n + 2]
        g = GRAVITY * g / np.linalg.norm(g)
    return x, at, {m: float(scales[i]) for m, i in scale_of.items()}, {m: float(errors[i]) for m, i in scale_of.items()}


def _equations(R_wc: np.ndarray, c: np.ndarray, measured: np.ndarray, steps: list[ImuStep],
               g: np.ndarray | None, sigma: float, bias_sigma: float, maps: np.ndarray, at: _Unknowns) -> _Rows:
    """The stretch's system (unknowns as ``at`` places them; gravity free where ``g`` is None,
    else in its tangent about ``g``); ``sigma``: a placed position's (metric)."""
    ig, ib = 6 * at.n, at.bias
    basis = None if g is None else tangent_basis(g)
    system = _Rows(at.size)
    for i, st in enumerate(steps):
        dp, dv = R_wc[i] @ st.dp, R_wc[i] @ st.dv
        Jp, Jv = R_wc[i] @ st.Jp, R_wc[i] @ st.Jv
        Gp, Gv = -0.5 * st.dt ** 2, -st.dt  # gravity's share of the position and velocity steps
        for a in range(3):
            p_row = [(6 * (i + 1) + a, 1.0), (6 * i + a, -1.0), (6 * i + 3 + a, -st.dt)]
            v_row = [(6 * (i + 1) + 3 + a, 1.0), (6 * i + 3 + a, -1.0)]
            p_row += [(ib + k, -Jp[a, k]) for k in range(3)]
            v_row += [(ib + k, -Jv[a, k]) for k in range(3)]
            p_rhs, v_rhs = dp[a], dv[a]
            if g is None:
                p_row.append((ig + a, Gp))
                v_row.append((ig + a, Gv))
            else:  # g = g0 + basis @ dg
                p_rhs -= Gp * g[a]
                v_rhs -= Gv * g[a]
                p_row += [(ig + k, Gp * basis[a, k]) for k in range(2)]
                v_row += [(ig + k, Gv * basis[a, k]) for k in range(2)]
            system.add(p_row, p_rhs, st.sigma_p)
            system.add(v_row, v_rhs, st.sigma_v)
    for i in np.flatnonzero(measured):  # p_i = s_m c_i (+ the map's offset, after the first)
        m = int(maps[i])
        for a in range(3):
            row = [(6 * i + a, 1.0), (at.scales + at.scale_of[m], -c[i, a])]
            if m in at.offset_of:
                row.append((at.offsets + 3 * at.offset_of[m] + a, -1.0))
            system.add(row, 0.0, sigma)
    for k in range(3):
        system.add([(ib + k, 1.0)], 0.0, bias_sigma)
    return system
