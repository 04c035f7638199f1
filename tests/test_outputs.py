"""Run output files: round trips, atomic replacement, clear errors."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from event3r_stream import poses
from event3r_stream.errors import InputError
from event3r_stream.io import outputs
from event3r_stream.ply import decode_ply, encode_ply


def test_tum_round_trip_keeps_poses(tmp_path):
    rng = np.random.default_rng(1)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=2).as_matrix()
    T[:, :3, 3] = rng.normal(size=(5, 3))
    t = np.array([0.025, 0.075, 0.125, 1.5e9 + 0.000001, 1.5e9 + 0.5])
    outputs.write_trajectory(tmp_path / "a.tum", poses.tum_rows(t, T))
    rows = outputs.read_trajectory(tmp_path / "a.tum")
    np.testing.assert_allclose(rows[:, 0], t, atol=5e-7, rtol=0)
    np.testing.assert_allclose(poses.matrices(rows), T, atol=1e-7)


def test_tum_malformed_line_names_the_line(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("# comment\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"bad.tum: line 3: expected 8 numbers, got 7"):
        outputs.read_trajectory(p)


def test_ply_round_trip_and_rejects_garbage(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    conf = np.linspace(1, 2, 100, dtype=np.float32)
    outputs.write_map(tmp_path / "m.ply", pts, conf)
    p2, c2 = outputs.read_map(tmp_path / "m.ply")
    np.testing.assert_array_equal(p2, pts)
    np.testing.assert_array_equal(c2, conf)
    assert decode_ply(encode_ply(np.zeros((0, 3)), np.zeros(0)))[0].shape == (0, 3)
    with pytest.raises(InputError, match="vertex data"):
        decode_ply(encode_ply(pts, conf)[:-4], "cut.ply")
    with pytest.raises(InputError, match="not a PLY"):
        decode_ply(b"hello", "x.ply")


def test_keyframes_round_trip_and_atomic_replace(tmp_path):
    kf = outputs.KeyframeArrays(
        t=np.array([0.1, 0.2]), T_wc=np.tile(np.eye(4), (2, 1, 1)), K=np.eye(3),
        depth=np.ones((2, 6, 8), np.float32), conf=np.full((2, 6, 8), 2, np.float32),
    )
    path = tmp_path / "keyframes.h5"
    outputs.write_keyframes(path, kf)
    outputs.write_keyframes(path, kf)  # replacing an existing file
    back = outputs.read_keyframes(path)
    np.testing.assert_array_equal(back.depth, kf.depth)
    np.testing.assert_array_equal(back.T_wc, kf.T_wc)
    assert [p.name for p in tmp_path.iterdir()] == ["keyframes.h5"]  # no temp file left
