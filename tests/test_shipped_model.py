"""The shipped checkpoint: it loads, matches its recorded SHA-256, and stays under the accuracy
floor on a small validation sequence (a regression test: over the whole validation set it does
not yet, see EVALUATION.md)."""

from __future__ import annotations

import json
import shutil

import pytest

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


@pytest.mark.slow
def test_depth_on_a_validation_sequence_stays_under_the_floor(tmp_path):
    path = tmp_path / "val.h5"
    simulate_file(lookup("val_corridor_fast", duration=1.0), path, progress=False)
    predictor = Predictor.from_checkpoint(shipped_checkpoint(), device="cpu")
    with open_recording(path) as rec:
        result = evaluate_pairs(predictor, rec, PairSpec(gaps=(1, 2), stride=2))
    depth, const = result["depth"], result["depth_constant"]
    assert depth["abs_rel"] <= ABS_REL_FLOOR and depth["delta1"] >= DELTA_FLOOR, depth
    assert depth["abs_rel"] < 0.5 * const["abs_rel"]  # clearly better than a constant depth
    assert result["relative_pose"]["rot_deg_median"] < 3.0  # measured 1.2 degrees
