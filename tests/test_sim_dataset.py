"""Training pairs: ground-truth geometry, augmentations, shards, the commands' files."""

import hashlib

import numpy as np
import pytest
import torch

from event3r_stream.cli import main
from event3r_stream.io.project_h5 import ProjectH5Recording
from event3r_stream.sim.catalogue import SequenceSpec, VALIDATION, lookup
from event3r_stream.sim.dataset import PairDataset
from event3r_stream.sim.esim import SensorConfig
from event3r_stream.sim.shards import read_shard, simulate_bank, write_shard

SPEC = SequenceSpec("tiny", scene="room", motion="handheld", seed=5, duration=0.6, sensor=(64, 48), speed=1.5,
                    config=SensorConfig(base_rate_hz=200.0, max_flow_px=2.0))


@pytest.fixture(scope="module")
def bank():
    return simulate_bank(SPEC, windows=5, stride_s=0.1, size=(32, 24))


def _reprojection_errors(sample):
    """For view 2's points (in view 1's frame) seen unoccluded by view 1: distance to view 1's point."""
    K, pts1, pts2 = sample["K"].numpy(), sample["pts1"].numpy(), sample["pts2"].numpy()
    valid1, valid2, depth1 = sample["valid1"].numpy(), sample["valid2"].numpy(), sample["depth1"].numpy()
    X = pts2[valid2]
    front = X[:, 2] > 0.05
    X = X[front]
    u = np.rint(K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]).astype(int)
    H, W = depth1.shape
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    X, u, v = X[inside], u[inside], v[inside]
    seen = valid1[v, u] & (np.abs(depth1[v, u] - X[:, 2]) < 0.03 * X[:, 2])
    err = np.linalg.norm(pts1[v[seen], u[seen]] - X[seen], axis=1)
    footprint = X[seen, 2] / K[0, 0]  # metres per pixel
    return err / footprint


def test_pair_pointmaps_satisfy_the_rigid_transform(bank):
    for augment in (False, True):
        ds = PairDataset([bank], augment=augment, min_overlap=0.2, min_events=0, seed=1)
        assert len(ds) >= 3
        for k in range(len(ds)):
            s = ds[k]
            err = _reprojection_errors(s)
            assert len(err) > 100
            assert np.median(err) < 0.8 and np.mean(err < 2.0) > 0.9  # within a pixel or so
            T = s["T_12"].numpy()
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
            pts1 = s["pts1"].numpy()
            np.testing.assert_allclose(pts1[..., 2], s["depth1"].numpy(), rtol=1e-6)


def test_sample_layout_and_unlabeled_mode(bank):
    ds = PairDataset([bank], min_overlap=0.2, min_events=0)
    s = ds[0]
    T, H, W = 5, 24, 32
    shapes = {"vox1": (T, H, W), "vox2": (T, H, W), "pts1": (H, W, 3), "pts2": (H, W, 3), "valid1": (H, W),
              "valid2": (H, W), "depth1": (H, W), "depth2": (H, W), "K": (3, 3), "T_12": (4, 4)}
    assert {k: tuple(v.shape) for k, v in s.items()} == shapes
    assert s["vox1"].dtype == torch.float32 and s["valid1"].dtype == torch.bool
    un = PairDataset([bank], labeled=False, min_overlap=0.2, min_events=0)[0]
    assert set(un) == {"vox1", "vox2"}
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["pts2"].shape == (2, H, W, 3)


def test_augmentations_swap_and_mirror_views(bank):
    plain = PairDataset([bank], augment=False, min_overlap=0.2, min_events=0)
    aug = PairDataset([bank], augment=True, min_overlap=0.2, min_events=0, seed=3, max_zoom=1.0)
    seen = set()
    for k in range(len(aug)):
        ref, s = plain[k], aug[k]
        d = s["depth1"].numpy()
        options = {(view, fx): ref[view].numpy()[:, ::-1 if fx else 1] for view in ("depth1", "depth2")
                   for fx in (0, 1)}
        match = [name for name, o in options.items() if np.array_equal(o, d)]
        assert match
        seen.add(match[0])
        assert s["vox1"].abs().sum() > 0
    assert len(seen) >= 2  # the draws vary


def test_zoom_augmentation_crops_to_a_longer_focal_length(bank):
    plain = PairDataset([bank], augment=False, min_overlap=0.2, min_events=0)
    aug = PairDataset([bank], augment=True, min_overlap=0.2, min_events=0, seed=4, max_zoom=1.5)
    zoomed = 0
    for epoch in range(3):
        aug.set_epoch(epoch)
        for k in range(len(aug)):
            ref, s = plain[k], aug[k]
            ratio = float(s["K"][0, 0] / ref["K"][0, 0])
            assert 1.0 <= ratio <= 1.6
            if ratio > 1.05:
                zoomed += 1
                # nearest resampling: every depth is one of the two views' own depths
                source = np.union1d(ref["depth1"].numpy(), ref["depth2"].numpy())
                assert np.isin(s["depth1"].numpy(), source).all()
                assert s["vox1"].shape == ref["vox1"].shape
    assert zoomed >= 2
    # the geometry of zoomed pairs is checked by test_pair_pointmaps_satisfy_the_rigid_transform


def test_shard_round_trip_and_folder(tmp_path, bank):
    write_shard(tmp_path / "shard_00000.h5", [bank])
    (back,) = read_shard(tmp_path / "shard_00000.h5")
    np.testing.assert_array_equal(back.vox, bank.vox)
    np.testing.assert_array_equal(back.overlap, bank.overlap)
    a = PairDataset(tmp_path, augment=False, min_overlap=0.2, min_events=0)
    b = PairDataset([bank], augment=False, min_overlap=0.2, min_events=0)
    assert len(a) == len(b)
    for key, value in a[0].items():
        torch.testing.assert_close(value, b[0][key])


def test_simulate_command_writes_project_file_and_is_deterministic(tmp_path):
    args = ["simulate", "--scene", "room", "--seed", "3", "--duration", "0.06", "--sensor", "64x48"]
    for name in ("a.h5", "b.h5"):
        assert main(args + ["--out", str(tmp_path / name)]) == 0
    digest = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.h5", "b.h5")]
    assert digest[0] == digest[1]
    rec = ProjectH5Recording(tmp_path / "a.h5")
    assert rec.sensor_size == (64, 48) and rec.event_count() > 0
    gt = rec.groundtruth
    assert len(gt.depth_t) >= 6 and np.all(np.diff(gt.depth_t) <= 0.0101)  # >= 100 Hz
    assert gt.poses.shape[1] == 8 and gt.poses[-1, 0] >= 0.059
    assert gt.load_depth(0).shape == (48, 64)
    rec.close()


def test_bad_input_is_one_line(tmp_path, capsys):
    assert main(["simulate", "--scene", "nowhere", "--out", str(tmp_path / "x.h5")]) == 2
    assert "unknown scene" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate", "--sensor", "big", "--out", str(tmp_path / "x.h5")])


def test_validation_set_is_named_varied_and_unlike_training():
    assert len(VALIDATION) >= 8 and len({s.name for s in VALIDATION}) == len(VALIDATION)
    assert any(s.sensor == (346, 260) for s in VALIDATION)
    assert any(s.config.exposure < 0.1 for s in VALIDATION)  # low light
    assert any(s.speed >= 3 for s in VALIDATION)  # fast motion
    assert all(set(s.families) == {"photo", "cells"} for s in VALIDATION)
    assert lookup("random", seed=1).families != VALIDATION[0].families


def test_sequence_fraction_keeps_a_fixed_share_of_the_sequences(bank):
    import dataclasses

    banks = [dataclasses.replace(bank, name=f"seq{k:03d}") for k in range(20)]
    full = PairDataset(banks, augment=False, min_overlap=0.2, min_events=0)
    tenth = PairDataset(banks, augment=False, min_overlap=0.2, min_events=0, sequence_fraction=0.1)
    again = PairDataset(banks, augment=False, min_overlap=0.2, min_events=0, sequence_fraction=0.1)
    half = PairDataset(banks, augment=False, min_overlap=0.2, min_events=0, sequence_fraction=0.5)
    assert len(tenth._meta) == 2 and len(half._meta) == 10 and len(full._meta) == 20
    assert [m[1] for m in tenth._meta] == [m[1] for m in again._meta]  # deterministic
    assert {m[1] for m in tenth._meta} <= {m[1] for m in half._meta}  # nested subsets
    assert len(tenth) * 10 == len(full)


def test_parallax_is_the_baseline_over_the_first_views_median_depth(bank):
    ds = PairDataset([bank], augment=False, min_overlap=0.2, min_events=0)
    expected = []
    for k in range(len(ds)):
        s = ds[k]
        depth = s["depth1"].numpy()
        expected.append(np.linalg.norm(s["T_12"].numpy()[:3, 3]) / np.median(depth[depth > 0]))
    np.testing.assert_allclose(ds.parallax(), expected, rtol=1e-5)
    assert ds.parallax().max() > 0
