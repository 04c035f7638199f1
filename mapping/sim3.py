"""Similarity transforms: the one Sim(3) convention of the mapping package, and its gtsam bridge.

Convention (used everywhere in ``event3r_stream.mapping``):

* ``Sim3(R, t, s)`` acts on a point as ``p -> s * R @ p + t`` (scale first, then rotate, then
  translate). ``S_ab`` maps points expressed in frame ``b`` into frame ``a``; composition is
  ``S_ac = S_ab @ S_bc``.
* A keyframe's pose is ``S_wk``: it maps the keyframe's own pointmap (in its own, drifting
  scale) into the world. Its rigid part is the camera-to-world pose ``T_wc = [[R, t], [0, 1]]``
  (``t`` is the camera centre in the world) and ``s`` is the scale of the keyframe's pointmap in
  world units. The rest of the system exchanges ``(T_wc, scale)``: ``Sim3.from_pose(T_wc, s)`` and
  ``S.T_wc`` / ``S.s`` convert.
* The 4x4 matrix ``S.matrix()`` is ``[[s R, t], [0, 1]]``.

gtsam's ``Similarity3(R, t, s)`` instead maps ``p -> s * (R p + t)`` and its matrix is
``[[R, t], [0, 1/s]]``; ``to_gtsam``/``from_gtsam`` convert (``Similarity3(R, t/s, s)``), and
nothing else in the package builds a ``Similarity3`` directly. gtsam's tangent order is
``[rotation(3), translation(3), log scale]``, so Sim(3) sigmas are 7-vectors in that order.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (axis * angle, radians)."""
    return Rotation.from_rotvec(np.asarray(w, dtype=np.float64)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of the rotation matrix ``R``."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """The rotation closest to ``M`` (Frobenius norm)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@dataclass(frozen=True, eq=False)
class Sim3:
    """``p -> s R p + t``; see the module docstring for the convention."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        s = float(self.s)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"Sim3 scale must be positive and finite, got {s}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "s", s)

    @classmethod
    def identity(cls) -> "Sim3":
        return cls(np.eye(3), np.zeros(3), 1.0)

    @classmethod
    def from_pose(cls, T_wc: np.ndarray, scale: float = 1.0) -> "Sim3":
        """From a rigid camera-to-world 4x4 pose and the keyframe's scale."""
        T = np.asarray(T_wc, dtype=np.float64)
        return cls(T[:3, :3], T[:3, 3], scale)

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Sim3":
        """From ``[[s R, t], [0, 1]]``."""
        M = np.asarray(M, dtype=np.float64)
        s = float(np.cbrt(np.linalg.det(M[:3, :3])))
        return cls(project_to_so3(M[:3, :3] / s), M[:3, 3], s)

    @property
    def T_wc(self) -> np.ndarray:
        """The rigid part as a 4x4 ``[[R, t], [0, 1]]``."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def matrix(self) -> np.ndarray:
        """``[[s R, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Transform points ``(..., 3)``."""
        p = np.asarray(p)
        # a C-contiguous right operand: OpenBLAS takes a much slower path for a transposed view
        M = np.ascontiguousarray((self.s * self.R).T, dtype=p.dtype)
        return p @ M + self.t.astype(p.dtype, copy=False)

    def inverse(self) -> "Sim3":
        Rt = self.R.T
        return Sim3(Rt, -(Rt @ self.t) / self.s, 1.0 / self.s)

    def __matmul__(self, other: "Sim3") -> "Sim3":
        return Sim3(self.R @ other.R, self.s * (self.R @ other.t) + self.t, self.s * other.s)

    def distance(self, other: "Sim3") -> tuple[float, float, float]:
        """Rotation angle (rad), translation distance and |log scale ratio| between two transforms."""
        d = self.inverse() @ other
        return float(np.linalg.norm(so3_log(d.R))), float(np.linalg.norm(self.t - other.t)), abs(np.log(d.s))

    def to_gtsam(self) -> gtsam.Similarity3:
        return gtsam.Similarity3(gtsam.Rot3(self.R), self.t / self.s, self.s)

    @classmethod
    def from_gtsam(cls, S: gtsam.Similarity3) -> "Sim3":
        s = float(S.scale())
        return cls(S.rotation().matrix(), s * np.asarray(S.translation()), s)

    def __repr__(self) -> str:
        rv = np.round(so3_log(self.R), 4).tolist()
        return f"Sim3(rotvec={rv}, t={np.round(self.t, 4).tolist()}, s={self.s:.4f})"
