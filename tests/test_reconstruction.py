"""``pipeline.Reconstruction`` (the product's per-window loop) with an oracle pair model.

The oracle answers every pair with the exact pointmaps of a simulated room plus noise, each
order in its own scale, and a confidence flat at 1 (what the shipped tiny model gives): the loop
must honour the configured ``min_conf``, track, make keyframes by its policy and reach a small
ATE. The real network in the loop is in test_runner.py and test_shipped_model.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from event3r_stream.mapping import synthetic
from event3r_stream.metrics import trajectory_metrics
from event3r_stream.poses import tum_rows
from event3r_stream.mapping.keyframes import KeyframePolicy
from event3r_stream.pipeline import KEYFRAME, PREDICTED, TRACKED, Reconstruction, TrackingConfig

W, H, F = 32, 24, 26.0
K = synthetic.pinhole(W, H, F)
N = 60
T = synthetic.loop_trajectory(80)[:N]


class _Prediction:
    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays

    def numpy(self) -> dict[str, np.ndarray]:
        return self.arrays


class OracleModel:
    """A :class:`pipeline.PairModel` whose "encoding" of a window is its index."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.pairs = 0

    def encode(self, vox: np.ndarray) -> int:
        return int(round(float(vox.flat[0])))

    def predict_encoded(self, i: int, j: int) -> _Prediction:
        self.pairs += 1
        ab, ba = synthetic.pair_outputs(T[i], T[j], K, W, H, self.rng, rel_noise=0.004,
                                        scales=tuple(self.rng.uniform(0.7, 1.4, 2)))
        flat = np.ones((1, H, W))
        return _Prediction({"pts1": ab.pts1[None], "conf1": flat, "pts2_in_1": ab.pts2[None], "conf2_in_1": flat,
                            "pts2": ba.pts1[None], "conf2": flat, "pts1_in_2": ba.pts2[None], "conf1_in_2": flat})

    def descriptor(self, i: int) -> torch.Tensor:
        a = 2 * np.pi * i / 80
        d = np.concatenate([np.cos(np.arange(1, 5) * a), np.sin(np.arange(1, 5) * a)])
        return torch.from_numpy(d / np.linalg.norm(d))[None]


def run(config: TrackingConfig) -> tuple[list, Reconstruction]:
    recon = Reconstruction(OracleModel(), K, (W, H), config)
    poses = [recon.step(np.full((1, 1, 1), i, np.float32), 0.05 * i, i) for i in range(N)]
    return poses, recon


def ate(poses) -> dict[str, float]:
    stamps = 0.05 * np.arange(N)
    return trajectory_metrics(tum_rows(stamps, T), tum_rows(stamps, np.stack([p.T_wc for p in poses])))


def test_flat_confidence_tracks_when_the_config_takes_every_pixel():
    poses, recon = run(TrackingConfig(min_conf=1.0))
    statuses = [p.status for p in poses]
    assert statuses.count(TRACKED) > N / 2 and statuses.count(PREDICTED) == 0
    assert 3 <= statuses.count(KEYFRAME) <= N / 4  # by the policy (motion, overlap), not every window
    m = ate(poses)
    assert m["ate_rmse"] < 0.02 * m["path_length"], m


@pytest.mark.parametrize("fit_stride", [1, 3])
def test_fit_stride_changes_the_pixels_not_the_answer(fit_stride):
    poses, _ = run(TrackingConfig(min_conf=1.0, fit_stride=fit_stride))
    m = ate(poses)
    assert m["ate_rmse"] < 0.02 * m["path_length"], m


def test_a_threshold_above_the_confidence_gives_no_measurement():
    poses, _ = run(TrackingConfig(min_conf=1.5))
    assert {p.status for p in poses[2:]} == {PREDICTED}


def test_a_quality_the_model_never_reaches_does_not_make_every_window_a_keyframe():
    """A model whose relative poses are all below ``min_quality`` (the shipped one: 0.08-0.18
    against 0.2) made a keyframe of every window: 486 keyframes after 8 looped minutes of the
    demo. The quality test is relative to the keyframe's first window, so keyframes come from
    motion and overlap only; without that reference every window is one."""
    unreachable = KeyframePolicy(min_quality=1.01)
    poses, recon = run(TrackingConfig(min_conf=1.0, keyframe=unreachable))
    statuses = [p.status for p in poses]
    assert 3 <= statuses.count(KEYFRAME) <= N / 4, statuses.count(KEYFRAME)
    assert ate(poses)["ate_rmse"] < 0.02 * ate(poses)["path_length"]
    always = KeyframePolicy(min_quality=1.01, quality_drop=float("inf"))  # the absolute test of before
    poses, _ = run(TrackingConfig(min_conf=1.0, keyframe=always))
    assert [p.status for p in poses].count(KEYFRAME) > 0.9 * N
