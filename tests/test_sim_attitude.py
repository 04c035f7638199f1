"""Training data with no layout shortcut: the camera's roll covers the circle, its pitch goes up
and down, objects float at random heights; the validation set's first nine sequences stay as
they were and the rolled ones are rolled."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

from event3r_stream.errors import InputError
from event3r_stream.sim import catalogue
from event3r_stream.sim.shards import make_dataset
from event3r_stream.sim.textures import VALIDATION_FAMILIES

UP = np.array([0.0, 0.0, 1.0])
ATTITUDE = ("roll_deg", "pitch_deg", "floating")


def attitude(T_wc: np.ndarray) -> tuple[float, float]:
    """(roll, elevation) in degrees of a camera-to-world pose: roll 0 when world up is image up
    (-y), positive when the camera turns clockwise about its optical axis; elevation of the
    optical axis above the horizon."""
    R = T_wc[:3, :3]
    up = R.T @ UP  # world up in the camera frame
    return float(np.degrees(np.arctan2(-up[0], -up[1]))), float(np.degrees(np.arcsin(np.clip(R[:, 2] @ UP, -1, 1))))


def drawn(n: int, upright: bool) -> tuple[np.ndarray, np.ndarray, list[catalogue.SequenceSpec]]:
    """Roll and elevation at a random time of ``n`` training trajectories."""
    rng = np.random.default_rng(5)
    specs = [catalogue.random_spec(seed, upright=upright) for seed in range(n)]
    att = [attitude(catalogue.shell_and_trajectory(s)[1].poses(rng.uniform(0, s.duration))[0]) for s in specs]
    roll, elev = np.array(att).T
    return roll, elev, specs


@pytest.fixture(scope="module")
def free():
    return drawn(300, upright=False)


def test_training_roll_covers_the_whole_circle(free):
    roll, _, _ = free
    assert stats.kstest((roll + 180) / 360, "uniform").pvalue > 0.01
    counts = np.histogram(roll, bins=8, range=(-180, 180))[0]
    assert counts.min() >= 15, counts  # every 45-degree sector, upside down included
    upright_roll, _, _ = drawn(100, upright=True)
    assert stats.kstest((upright_roll + 180) / 360, "uniform").pvalue < 1e-6  # the test can tell
    assert np.median(np.abs(upright_roll)) < 5


def test_training_pitch_goes_up_and_down_and_a_share_looks_at_a_surface(free):
    _, elev, specs = free
    scenes = np.array([s.scene for s in specs])
    down, up = np.mean(elev < -50), np.mean(elev > 50)
    assert 0.05 < down < 0.25 and 0.03 < up < 0.2, (down, up)  # 20% drawn at 55-85 degrees
    assert not np.any((elev > 50) & (scenes == "outdoor"))  # no sky-only views
    assert np.mean(np.abs(elev) < 30) > 0.5


def test_objects_float_at_random_heights_in_half_the_scenes(free):
    _, _, specs = free
    share = np.mean([s.floating for s in specs if s.scene != "clutter"])
    assert 0.4 < share < 0.6
    spec = next(s for s in specs if s.scene == "room" and s.floating)
    objects = {floating: [p for p in catalogue.build(dataclasses.replace(spec, floating=floating)).scene.primitives
                          if p.kind in ("box", "sphere", "cylinder")] for floating in (False, True)}
    bottoms = [p.center[2] - (p.size[0] if p.kind == "sphere" else p.size[2]) for p in objects[False]]
    np.testing.assert_allclose(bottoms, bottoms[0])  # upright: every object stands on the floor
    clear = [p.center[2] - p.radius > bottoms[0] + 0.2 for p in objects[True]]  # its bounding sphere
    assert np.mean(clear) > 0.5, clear  # floating: most are clear of the floor


def test_upright_draws_are_the_free_ones_without_the_attitude():
    for seed in range(20):
        free, upright = catalogue.random_spec(seed), catalogue.random_spec(seed, upright=True)
        strip = lambda s: {k: v for k, v in dataclasses.asdict(s).items() if k not in ATTITUDE}  # noqa: E731
        assert strip(free) == strip(upright)
        assert (upright.roll_deg, upright.pitch_deg, upright.floating) == (0.0, 0.0, None)


def test_validation_set_keeps_its_nine_sequences_and_adds_rolled_ones():
    base = catalogue.VALIDATION[:9]
    assert all((s.roll_deg, s.pitch_deg, s.floating) == (0.0, 0.0, None) for s in base)
    _, traj = catalogue.shell_and_trajectory(base[0])
    assert catalogue.with_attitude(traj, 0.0, 0.0) is traj  # nothing re-drawn, the same poses
    rolled = catalogue.VALIDATION[9:]
    assert [s.name.endswith("_rolled") for s in rolled] == [True] * 3
    seeds = [s.seed for s in catalogue.VALIDATION]
    assert len(set(seeds)) == len(seeds)
    for spec in rolled:
        assert spec.families == VALIDATION_FAMILIES
        _, traj = catalogue.shell_and_trajectory(spec)
        roll, elev = np.array([attitude(T) for T in traj.poses(np.linspace(0, spec.duration, 9))]).T
        turned = np.angle(np.exp(1j * np.radians(roll - spec.roll_deg)), deg=True)
        assert np.all(np.abs(turned) < 25), (spec.name, roll)
        if spec.pitch_deg:
            assert np.all(elev < -30), (spec.name, elev)  # looking at the floor


def test_make_dataset_records_the_orientation_and_keeps_old_folders_upright(tmp_path):
    params = {"format": "event3r-stream-bank/1", "seed": 0, "per_shard": 1, "windows": 1, "stride_s": 0.1,
              "window_s": 0.05, "bins": 5, "size": [128, 96]}  # a folder made before the orientation
    (tmp_path / "shard_00000.h5").write_bytes(b"")
    shard = {"file": "shard_00000.h5", "shard": 0, "sequences": 1, "windows": 1, "seconds": 1.0}
    (tmp_path / "manifest.json").write_text(json.dumps({"params": params, "shards": [shard]}))
    with pytest.raises(InputError, match="other settings"):
        make_dataset(tmp_path, 1, per_shard=1, windows=1, jobs=1, progress=False)
    info = make_dataset(tmp_path, 1, per_shard=1, windows=1, jobs=1, progress=False, upright=True)
    assert info["params"]["orientation"] == "upright" and info["sequences"] == 1
