"""Keyframe pose graph: gtsam ``Similarity3`` nodes optimized incrementally with ISAM2.

Node ``k`` is the keyframe pose ``S_wk`` (see ``sim3`` for the convention: it maps keyframe k's
pointmap into the world; ``T_wc`` and a scale at the boundary). Factors:

* a gauge prior on the first keyframe (all 7 degrees of freedom, so scale is pinned too),
* between-factors ``S_ab`` (maps b into a) from pairwise predictions, Gaussian with the 7 sigmas
  that ``geometry.relative_sim3`` derives from confidence and order agreement,
* loop closures: the same factor under a robust kernel so that a wrong one is down-weighted.
  Huber is the default: it is convex, so a correct loop that meets a large accumulated drift
  still pulls the graph to the right optimum (Cauchy down-weights such a loop as an outlier unless
  its width is large). The ISAM2 update after a loop closure iterates until nothing relinearizes
  (at most ``loop_iterations``), and ``reject_inconsistent_loops`` removes loop factors whose
  Mahalanobis error after optimization stays above a chi-square gate (a wrong loop cannot be
  satisfied without straining its own residual).

Every added factor gets a stable id (``int``) for ``remove_factor`` and ``factor_chi2``. A node
can be removed with its factors (``remove_keyframe``: a keyframe culled from the map, its
neighbours' factors measured again by the caller); ISAM2 is then rebuilt from the remaining
factors at the next ``update``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

from .geometry import RelativePose
from .sim3 import Sim3


def key(kf: int) -> int:
    """The gtsam key of keyframe ``kf``."""
    return gtsam.symbol("k", kf)


def _sigmas(s: np.ndarray | float) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    s = np.full(7, float(s)) if s.ndim == 0 else s.reshape(-1)
    if s.shape != (7,) or not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"Sim(3) sigmas must be 7 positive numbers, got {s.tolist()}")
    return s


@dataclass(frozen=True)
class PoseGraphConfig:
    """Noise of the gauge prior, robust kernel of loop closures and ISAM2 settings."""

    prior_sigmas: tuple[float, ...] = (1e-4,) * 7
    robust: str = "huber"  # or "cauchy"
    robust_k: float = 1.345  # kernel width in sigmas (Huber k / Cauchy c)
    loop_iterations: int = 20  # at most this many extra ISAM2 updates after a loop closure
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    factorization: str = "QR"  # ISAM2's "CHOLESKY" hit an indeterminate system on a 4 000-node loop
    loop_gate: float = 0.999  # chi-square quantile (7 dof) above which a loop is inconsistent


@dataclass
class _Factor:
    a: int
    b: int
    measured: Sim3
    sigmas: np.ndarray
    loop: bool
    isam_index: int = -1


@dataclass
class PoseGraph:
    """An incremental Sim(3) pose graph over keyframes (see the module docstring)."""

    config: PoseGraphConfig = field(default_factory=PoseGraphConfig)

    def __post_init__(self) -> None:
        self._isam = self._new_isam()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_ids: list[int] = []
        self._pending_loop = False
        self._factors: dict[int, _Factor] = {}
        self._prior: tuple[int, Sim3] | None = None
        self._nodes: set[int] = set()
        self._pending_nodes: dict[int, Sim3] = {}  # initial guesses not in ISAM2 yet
        self._pending_touched: set[int] = set()
        self._pending_removals: list[int] = []  # ISAM2 indices of replaced factors
        self._rebuild = False  # a node was removed: ISAM2 is rebuilt from the factors at the next update
        self._next_id = 0

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization)
        return gtsam.ISAM2(params)

    # --- building -----------------------------------------------------------------------------

    @property
    def keyframes(self) -> list[int]:
        return sorted(self._nodes)

    def __contains__(self, kf: int) -> bool:
        return kf in self._nodes

    def add_keyframe(self, kf: int, initial: Sim3) -> None:
        """A new node with its initial ``S_wk``; the first node gets the gauge prior there."""
        if kf in self._nodes:
            raise ValueError(f"keyframe {kf} is already in the pose graph")
        self._pending_values.insert(key(kf), initial.to_gtsam())
        self._nodes.add(kf)
        self._pending_nodes[kf] = initial
        self._pending_touched.add(kf)
        if self._prior is None:
            self._prior = (kf, initial)
            self._pending_graph.add(self._prior_factor())
            self._pending_ids.append(-1)

    def add_between(self, a: int, b: int, measured: Sim3 | RelativePose, sigmas: np.ndarray | None = None,
                    loop: bool = False) -> int:
        """A relative measurement ``S_ab``; returns the factor id. Sigmas default to the measurement's."""
        for kf in (a, b):
            if kf not in self._nodes:
                raise ValueError(f"keyframe {kf} is not in the pose graph (add_keyframe first)")
        if isinstance(measured, RelativePose):
            sigmas = measured.sigmas if sigmas is None else sigmas
            measured = measured.S
        if sigmas is None:
            raise ValueError("add_between: sigmas are needed with a bare Sim3")
        f = _Factor(a, b, measured, _sigmas(sigmas), loop)
        fid = self._next_id
        self._next_id += 1
        self._factors[fid] = f
        self._pending_graph.add(self._gtsam_factor(f))
        self._pending_ids.append(fid)
        self._pending_loop |= loop
        self._pending_touched.update((a, b))
        return fid

    def replace_between(self, fid: int, measured: Sim3, sigmas: np.ndarray) -> int:
        """A new measurement for factor ``fid``'s keyframes (e.g. after a bundle adjustment refined
        them), swapped in at the next ``update``; returns the new factor's id."""
        f = self._factors.get(fid)
        if f is None:
            raise ValueError(f"no factor with id {fid} in the pose graph")
        if f.isam_index < 0:
            self._factors.pop(fid)
            self._drop_pending(fid)
        else:
            self._factors.pop(fid)
            self._pending_removals.append(f.isam_index)
        return self.add_between(f.a, f.b, measured, sigmas, loop=f.loop)

    def remove_keyframe(self, kf: int) -> None:
        """Drop node ``kf`` and its factors (a keyframe culled from the map: the caller measures
        its neighbours' factors again between themselves). ISAM2 cannot forget a variable, so it
        is rebuilt from the remaining factors at the next ``update``: cull in batches."""
        if kf not in self._nodes:
            raise ValueError(f"keyframe {kf} is not in the pose graph")
        if self._prior is not None and self._prior[0] == kf:
            raise ValueError(f"keyframe {kf} holds the gauge prior and cannot be removed")
        for fid in self.factors_of(kf):
            f = self._factors.pop(fid)
            if f.isam_index < 0:
                self._drop_pending(fid)
        self._nodes.discard(kf)
        self._pending_nodes.pop(kf, None)
        self._pending_touched.discard(kf)
        self._rebuild = True

    def add_loop(self, a: int, b: int, measured: Sim3 | RelativePose, sigmas: np.ndarray | None = None) -> int:
        """A loop closure ``S_ab`` under the robust kernel; the next ``update`` iterates more."""
        return self.add_between(a, b, measured, sigmas, loop=True)

    def _gtsam_factor(self, f: _Factor, robust: bool | None = None) -> gtsam.NonlinearFactor:
        noise = gtsam.noiseModel.Diagonal.Sigmas(f.sigmas)
        if f.loop if robust is None else robust:
            k = self.config.robust_k
            if self.config.robust == "cauchy":
                m = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
            elif self.config.robust == "huber":
                m = gtsam.noiseModel.mEstimator.Huber.Create(k)
            else:
                raise ValueError(f"unknown robust kernel {self.config.robust!r} (cauchy or huber)")
            noise = gtsam.noiseModel.Robust.Create(m, noise)
        return gtsam.BetweenFactorSimilarity3(key(f.a), key(f.b), f.measured.to_gtsam(), noise)

    def transform(self, G: Sim3, nodes: set[int] | None = None) -> None:
        """Map the whole graph by ``G`` (every ``S_wk`` becomes ``G S_wk``, the gauge prior too;
        relative factors are unchanged by it), e.g. once the world is made metric and
        gravity-aligned; or only the keyframes ``nodes`` (a map moved into another: the factors
        between them and the rest are the caller's to measure again). ISAM2 is rebuilt from the
        factors (those not in it yet too): a one-off cost."""
        poses = self.poses()  # (before any pending factor: they may hold for the transformed poses only)
        kf0, S0 = self._prior
        if nodes is None or kf0 in nodes:
            self._prior = (kf0, G @ S0)
        self._rebuilt({kf: G @ S if nodes is None or kf in nodes else S for kf, S in poses.items()})

    def _rebuilt(self, poses: dict[int, Sim3]) -> None:
        """ISAM2 anew from the gauge prior and every factor, linearised at ``poses``."""
        self._clear_pending()
        self._rebuild = False
        self._isam = self._new_isam()
        values = gtsam.Values()
        for kf, S in poses.items():
            values.insert(key(kf), S.to_gtsam())
        result = self._isam.update(self._full_graph(), values)
        for fid, idx in zip(self._factors, list(result.getNewFactorsIndices())[1:]):
            self._factors[fid].isam_index = int(idx)

    def _prior_factor(self) -> gtsam.NonlinearFactor:
        kf, S = self._prior
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(self.config.prior_sigmas))
        return gtsam.PriorFactorSimilarity3(key(kf), S.to_gtsam(), noise)

    def _full_graph(self) -> gtsam.NonlinearFactorGraph:
        """The gauge prior first, then every factor in id order."""
        graph = gtsam.NonlinearFactorGraph()
        if self._prior is not None:
            graph.add(self._prior_factor())
        for f in self._factors.values():
            graph.add(self._gtsam_factor(f))
        return graph

    # --- optimizing ---------------------------------------------------------------------------

    def update(self, extra_iterations: int | None = None) -> list[int]:
        """Push pending nodes and factors into ISAM2; returns the keyframes whose pose may have moved.

        After a loop closure (or with ``extra_iterations``) a few more ISAM2 steps bring the
        estimate to the batch optimum and every keyframe counts as moved; otherwise the moved ones
        are those of the new factors (ISAM2 moves older keyframes only by tiny amounts then; call
        ``poses()`` for all of them).
        """
        n_extra = self.config.loop_iterations if self._pending_loop else 0
        n_extra = n_extra if extra_iterations is None else extra_iterations
        moved = sorted(self._nodes if n_extra else self._pending_touched)
        if self._rebuild:
            self._rebuilt(self.poses())
        else:
            result = self._isam.update(self._pending_graph, self._pending_values, self._pending_removals)
            for fid, idx in zip(self._pending_ids, result.getNewFactorsIndices()):
                if fid >= 0:
                    self._factors[fid].isam_index = int(idx)
            self._clear_pending()
        self._iterate(n_extra)
        return moved

    def _clear_pending(self) -> None:
        """Nothing waits for the next ``update`` (the pending nodes and factors are in ISAM2)."""
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_ids = []
        self._pending_loop = False
        self._pending_nodes = {}
        self._pending_touched = set()
        self._pending_removals = []

    def _iterate(self, n: int) -> None:
        """Up to ``n`` extra ISAM2 steps, stopping once no variable relinearizes."""
        for _ in range(n):
            if self._isam.update().getVariablesRelinearized() == 0:
                break

    def remove_factor(self, fid: int, extra_iterations: int | None = None) -> list[int]:
        """Drop a factor found wrong (e.g. a false loop closure) and re-optimize.

        Returns the keyframes whose pose may have moved (all of them, or none for a factor that
        had not reached ISAM2 yet).
        """
        f = self._factors.pop(fid, None)
        if f is None:
            raise ValueError(f"no factor with id {fid} in the pose graph")
        if f.isam_index < 0:  # still pending: rebuild the pending graph without it
            self._drop_pending(fid)
            return []
        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [f.isam_index])
        self._iterate(self.config.loop_iterations if extra_iterations is None else extra_iterations)
        return sorted(self._nodes)

    def _drop_pending(self, fid: int) -> None:
        graph = gtsam.NonlinearFactorGraph()
        ids = []
        for i, pid in enumerate(self._pending_ids):
            if pid != fid:
                graph.add(self._pending_graph.at(i))
                ids.append(pid)
        self._pending_graph, self._pending_ids = graph, ids

    # --- reading ------------------------------------------------------------------------------

    def pose(self, kf: int) -> Sim3:
        """The current ``S_wk`` (the initial guess until the next ``update``)."""
        if kf in self._pending_nodes:
            return self._pending_nodes[kf]
        if kf not in self._nodes:
            raise KeyError(f"keyframe {kf} is not in the pose graph")
        return Sim3.from_gtsam(self._isam.calculateEstimateSimilarity3(key(kf)))

    def poses(self) -> dict[int, Sim3]:
        """Every keyframe's current ``S_wk`` (one full ISAM2 estimate)."""
        out = dict(self._pending_nodes)
        if len(out) < len(self._nodes):
            values = self._isam.calculateEstimate()
            for kf in self._nodes:
                if kf not in out:
                    out[kf] = Sim3.from_gtsam(values.atSimilarity3(key(kf)))
        return out

    def factors_of(self, kf: int) -> list[int]:
        """The ids of the factors on keyframe ``kf``."""
        return [fid for fid, f in self._factors.items() if kf in (f.a, f.b)]

    def factor_ids(self, loops_only: bool = False) -> list[int]:
        return [fid for fid, f in self._factors.items() if f.loop or not loops_only]

    def factor(self, fid: int) -> tuple[int, int, Sim3, np.ndarray, bool]:
        """``(a, b, measured S_ab, sigmas, is_loop)`` of a factor."""
        f = self._factors[fid]
        return f.a, f.b, f.measured, f.sigmas.copy(), f.loop

    def factor_chi2(self, fid: int, poses: dict[int, Sim3] | None = None) -> float:
        """Squared Mahalanobis error of a factor (Gaussian, without the robust kernel)."""
        f = self._factors[fid]
        poses = {kf: self.pose(kf) for kf in (f.a, f.b)} if poses is None else poses
        values = gtsam.Values()
        values.insert(key(f.a), poses[f.a].to_gtsam())
        if f.b != f.a:
            values.insert(key(f.b), poses[f.b].to_gtsam())
        return 2.0 * self._gtsam_factor(f, robust=False).error(values)

    def reject_inconsistent_loops(self) -> list[int]:
        """Remove loop factors whose error after optimization exceeds the chi-square gate.

        Returns the removed ids (worst first; removal stops once the rest are consistent).
        """
        gate = chi2.ppf(self.config.loop_gate, 7)
        removed = []
        while True:
            loops = self.factor_ids(loops_only=True)
            errors = {fid: self.factor_chi2(fid) for fid in loops}
            bad = [fid for fid in loops if errors[fid] > gate]
            if not bad:
                return removed
            worst = max(bad, key=errors.__getitem__)
            self.remove_factor(worst)
            removed.append(worst)

    def batch_optimize(self, max_iterations: int = 100) -> dict[int, Sim3]:
        """Levenberg-Marquardt over all current factors from the current estimate (a check, offline)."""
        graph = self._full_graph()
        values = gtsam.Values()
        for kf, S in self.poses().items():
            values.insert(key(kf), S.to_gtsam())
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return {kf: Sim3.from_gtsam(result.atSimilarity3(key(kf))) for kf in self._nodes}
