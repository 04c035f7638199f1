"""Constant-velocity Kalman motion model: prediction, Mahalanobis gate, tracking loss."""

import numpy as np
import pytest

from event3r_stream.mapping.motion import MotionModel
from event3r_stream.mapping.sim3 import so3_exp, so3_log

DT = 0.05


def pose_at(t: float) -> np.ndarray:
    """A camera moving at 1 m/s along x and turning at 0.5 rad/s about y."""
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.0, 0.5 * t, 0.0])
    T[:3, 3] = [1.0 * t, 0.1, 0.0]
    return T


def noisy(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = so3_exp(rng.normal(size=3) * 0.002) @ T[:3, :3]
    out[:3, 3] += rng.normal(size=3) * 0.002
    return out


def tracked(n: int = 40) -> tuple[MotionModel, np.random.Generator, float]:
    rng = np.random.default_rng(0)
    mm = MotionModel()
    mm.reset(0.0, pose_at(0.0))
    t = 0.0
    for _ in range(n):
        t += DT
        mm.predict(t)
        assert mm.update(noisy(pose_at(t), rng), 0.002, 0.002).accepted
    return mm, rng, t


def test_prediction_follows_constant_velocity() -> None:
    mm, _, t = tracked()
    assert mm.initialized and mm.velocity[0] > 0.5  # moving along +x at 1 m/s
    last = mm.pose()
    pred = mm.predict(t + DT)
    truth = pose_at(t + DT)
    # better than assuming no motion (5 cm and 25 mrad per window)
    assert np.linalg.norm(pred[:3, 3] - truth[:3, 3]) < 0.5 * np.linalg.norm(last[:3, 3] - truth[:3, 3])
    rot_err = np.linalg.norm(so3_log(pred[:3, :3] @ truth[:3, :3].T))
    assert rot_err < 0.5 * np.linalg.norm(so3_log(last[:3, :3] @ truth[:3, :3].T))
    assert not mm.lost


def test_gate_rejects_an_outlier_pose_and_keeps_tracking() -> None:
    mm, rng, t = tracked()
    t += DT
    mm.predict(t)
    before = mm.pose()
    jumped = pose_at(t)
    jumped[:3, 3] += [0.0, 0.3, 0.0]  # 30 cm off in one window
    result = mm.update(jumped, 0.002, 0.002)
    assert not result.accepted and result.mahalanobis2 > 100
    np.testing.assert_array_equal(mm.pose(), before)  # a rejected measurement changes nothing
    turned = pose_at(t)
    turned[:3, :3] = so3_exp([0.3, 0.0, 0.0]) @ turned[:3, :3]
    assert not mm.update(turned, 0.002, 0.002).accepted
    good = mm.update(noisy(pose_at(t), rng), 0.002, 0.002)
    assert good.accepted and good.mahalanobis2 < 20 and not good.lost


def test_repeated_rejections_flag_tracking_loss_until_reset() -> None:
    mm, _, t = tracked()
    for k in range(3):
        t += DT
        mm.predict(t)
        far = pose_at(t)
        far[:3, 3] += 2.0
        result = mm.update(far)
        assert not result.accepted
    assert result.lost and mm.lost
    mm.reset(t, pose_at(t))
    assert not mm.lost


def test_long_gap_without_measurements_is_loss() -> None:
    mm, _, t = tracked(5)
    mm.predict(t + 2.0)
    assert mm.lost


def test_misuse_is_reported() -> None:
    mm = MotionModel()
    assert not mm.initialized and not mm.lost
    with pytest.raises(RuntimeError, match="before reset"):
        mm.predict(0.0)
    mm.reset(1.0, np.eye(4))
    with pytest.raises(ValueError, match="time went back"):
        mm.predict(0.5)
