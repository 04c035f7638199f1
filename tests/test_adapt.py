"""``event3r-stream adapt``: fine-tuning on a recording from the geometric front end's keyframes,
without ground truth.

The recording is the room sweep of ``tests/frontend_scenes.py`` (2 s of event windows of points
on a room's walls, 240x180) written as a project HDF5 file twice: with its ground-truth poses,
and without a ground-truth group. The model is the shipped tiny one; budgets are a few steps.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import frontend_scenes as fs
from event3r_stream.cli import main
from event3r_stream.events import Events
from event3r_stream.io import outputs
from event3r_stream.io.project_h5 import write_project_h5
from event3r_stream.model.checkpoint import load_checkpoint, shipped_checkpoint
from event3r_stream.poses import tum_rows
from event3r_stream.training.adapt import KeyframeTargets, LandmarkPairs

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> tuple[Path, Path]:
    """The room sweep with its ground-truth poses, and the same events with no ground truth."""
    scene, windows = fs.room_event_scene(40)
    events = Events.concatenate([w.events for w in windows])
    folder = tmp_path_factory.mktemp("rec")
    stamps = np.array([scene.t_ref_s(k) for k in range(len(scene))])
    with_gt = write_project_h5(folder / "room.h5", events, fs.event_camera(), poses=tum_rows(stamps, scene.truth))
    without = write_project_h5(folder / "room_nogt.h5", events, fs.event_camera())
    with h5py.File(with_gt) as f, h5py.File(without) as g:
        assert "groundtruth" in f and "groundtruth" not in g
    return with_gt, without


def adapt(recording: Path, out: Path, *extra: str) -> int:
    return main(["adapt", str(recording), "--out", str(out), "--steps", "2", "--threads", "1", "--no-progress",
                 *extra])


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


@pytest.fixture(scope="module")
def adapted(recordings, tmp_path_factory) -> Path:
    """The shipped model adapted for 2 steps on the recording without ground truth."""
    out = tmp_path_factory.mktemp("adapted") / "room.pt"
    assert adapt(recordings[1], out) == 0
    return out


def test_adapt_reads_no_ground_truth_and_run_uses_its_weights(recordings, adapted, tmp_path):
    with_gt, without = recordings
    a = tmp_path / "room.pt"
    assert adapt(with_gt, a) == 0
    wa, wb = weights(a), weights(adapted)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the same checkpoint with or without ground truth
    base = load_checkpoint(shipped_checkpoint())["model"]
    assert any(not torch.equal(wa[k], base[k]) for k in wa)  # and it did train
    entry = json.loads((a.parent / "manifest.json").read_text())["room.pt"]
    assert entry["steps"]["adapt"] == 2 and entry["adapted_on"]["recording"] == "room.h5"
    assert entry["adapted_on"]["keyframes"] >= 2 and entry["adapted_on"]["pairs"] >= 1
    assert {"before", "after"} <= entry["landmark_fit"].keys() and entry["date"]
    run_dir = tmp_path / "run"
    assert main(["run", str(without), "--out", str(run_dir), "--checkpoint", str(a), "--no-zenoh"]) == 0
    assert outputs.read_keyframes(run_dir / "keyframes.h5").depth.shape[0] >= 1
    data = bytearray(a.read_bytes())  # the weights are checked against the hash written beside them
    data[len(data) // 2] ^= 1
    a.write_bytes(bytes(data))
    assert main(["run", str(without), "--out", str(run_dir), "--checkpoint", str(a), "--no-zenoh"]) == 2


def test_the_budget_holds_and_resume_continues(adapted, recordings, tmp_path):
    out = tmp_path / "room.pt"
    shutil.copytree(adapted.with_suffix(".adapt"), out.with_suffix(".adapt"))
    assert load_checkpoint(adapted)["step"] == 2
    assert adapt(recordings[1], out, "--resume", "--steps", "3") == 0  # one step more, from the state
    assert load_checkpoint(out)["step"] == 3
    steps = [int(line.split(",")[0]) for line in (out.with_suffix(".adapt") / "log.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] == 3


def test_targets_put_view_two_in_view_one_frame(adapted):
    """The samples: view 1's landmarks in its own frame, view 2's moved into view 1's by the
    keyframes' relative pose, so that both land on the same world points."""
    targets, source = KeyframeTargets.load(adapted.with_suffix(".adapt") / "targets.npz")
    assert source == {"recording": "room_nogt.h5", "start_s": 0.0, "end_s": pytest.approx(2.0, abs=0.06),
                      "ground_truth_read": False}
    pairs = targets.pairs()
    gaps = targets.t[pairs[:, 1]] - targets.t[pairs[:, 0]]
    assert len(pairs) and (gaps >= 0.2).all() and (gaps <= 1.0).all()
    sample = LandmarkPairs(targets, pairs)[0]
    a, b = pairs[0]
    uv, X_b = targets.points(b)
    last = {(int(u), int(v)): i for i, (u, v) in enumerate(uv)}  # a pixel holds its last landmark
    u, v = (np.array(c) for c in zip(*last))
    i = list(last.values())
    T_wa, T_wb = targets.T_wc[a], targets.T_wc[b]
    world_from_a = sample["pts2"].numpy()[v, u].astype(np.float64) @ T_wa[:3, :3].T + T_wa[:3, 3]
    np.testing.assert_allclose(world_from_a, X_b[i] @ T_wb[:3, :3].T + T_wb[:3, 3], atol=1e-4)
    assert int(sample["valid2"].sum()) == len(last)
    assert sample["valid1"].sum() > 20 and (sample["depth1"][sample["valid1"]] > 0).all()


def test_bad_arguments_are_one_line(recordings, tmp_path, capsys):
    _, without = recordings
    assert main(["adapt", str(without), "--out", str(tmp_path / "x.bin")]) == 2
    assert main(["adapt", str(without), "--out", str(tmp_path / "y.pt"), "--resume"]) == 2
    assert main(["adapt", str(without), "--out", str(tmp_path / "z.pt"), "--end", "0.3", "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("event3r-stream adapt: error:") for line in err)
    assert "x.bin" in err[0] and "targets.npz" in err[1] and "keyframe" in err[2]
