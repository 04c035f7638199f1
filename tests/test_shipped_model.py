"""The shipped checkpoint: it loads, matches its recorded SHA-256, and stays under the accuracy
floor on a small validation sequence (a regression test: over the whole validation set it does
not yet, see EVALUATION.md); with it in the loop, the pipeline's trajectory on that sequence
beats a camera that never moved."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from event3r_stream.cli import main
from event3r_stream.errors import InputError
from event3r_stream.evaluation import PairSpec, evaluate_pairs
from event3r_stream.io import open_recording
from event3r_stream.model import Predictor
from event3r_stream.model.checkpoint import MANIFEST, file_sha256, load_checkpoint, shipped_checkpoint
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.sequence import simulate_file

ABS_REL_FLOOR, DELTA_FLOOR = 0.15, 0.80  # issue 7's floor for the shipped model


def test_shipped_checkpoint_is_small_loads_and_matches_its_manifest():
    path = shipped_checkpoint()
    entry = json.loads((path.parent / MANIFEST).read_text())[path.name]
    assert file_sha256(path) == entry["sha256"]
    assert path.stat().st_size < 30 * 2**20
    assert {"config", "step", "validation", "data"} <= entry.keys()
    data = load_checkpoint(path)  # checks the hash, weights_only
    assert data["model_config"]["name"] == "tiny"
    assert Predictor.from_checkpoint(path, device="cpu").config.bins == 5


def test_a_tampered_checkpoint_is_refused(tmp_path):
    path = tmp_path / "tiny.pt"
    shutil.copy(shipped_checkpoint(), path)
    (tmp_path / "tiny.pt.sha256").write_text(f"{file_sha256(path)}  tiny.pt\n")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="SHA-256 mismatch"):
        load_checkpoint(path)


@pytest.fixture(scope="module")
def corridor(tmp_path_factory) -> Path:
    """The first second of ``val_corridor_fast`` (fast forward motion, 346x260; ~1 min to simulate)."""
    path = tmp_path_factory.mktemp("val") / "val.h5"
    simulate_file(lookup("val_corridor_fast", duration=1.0), path, progress=False)
    return path


@pytest.mark.slow
def test_depth_on_a_validation_sequence_stays_under_the_floor(corridor):
    path = corridor
    predictor = Predictor.from_checkpoint(shipped_checkpoint(), device="cpu")
    with open_recording(path) as rec:
        result = evaluate_pairs(predictor, rec, PairSpec(gaps=(1, 2), stride=2))
    depth, const = result["depth"], result["depth_constant"]
    assert depth["abs_rel"] <= ABS_REL_FLOOR and depth["delta1"] >= DELTA_FLOOR, depth
    assert depth["abs_rel"] < 0.5 * const["abs_rel"]  # clearly better than a constant depth
    pose = result["relative_pose"]  # better than predicting no rotation (measured 1.18 against 1.43 degrees)
    assert pose["rot_deg_median"] < pose["rot_deg_identity_median"], pose


@pytest.mark.slow
def test_pipeline_with_the_shipped_model_beats_a_camera_that_never_moved(corridor, tmp_path):
    """The stated bound: ATE (Sim(3)-aligned) under 0.8x that of a constant pose, the trivial
    estimate, at the same stamps (measured 0.72x: 2.62 m against 3.62 m over an 11.9 m path). The
    shipped model's translation is weak elsewhere (EVALUATION.md); this sequence has the most
    parallax."""
    out = tmp_path / "run"
    assert main(["run", str(corridor), "--out", str(out), "--no-zenoh"]) == 0
    assert main(["eval", str(out), "--gt", str(corridor)]) == 0
    traj = json.loads((out / "eval" / "report.json").read_text())["run"]["trajectory"]
    assert traj["ate_rmse"] < 0.8 * traj["ate_standing_still"], traj
