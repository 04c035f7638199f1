"""Fuzzed readers and decoders (hypothesis): every registered file format, every zenoh payload
type, the PLY codec and the run's output files, fed mutated seeds (tests/fuzz_corpus.py).

The outcome of every case is a one-line InputError or valid output, within the time and memory
bounds of :func:`fuzz_corpus.run_bounded`. Profiles: ``ci`` (default, the whole file well under
2 minutes) and ``long`` (``HYPOTHESIS_PROFILE=long``); bench/fuzz.py runs for a set time.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_corpus as fc
from event3r_stream.io.formats import formats

settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


ALL_SEEDS = fc.SEEDS + fc.OUTPUT_SEEDS
PAYLOADS = fc.payload_seeds()


@st.composite
def mutations(draw: st.DrawFn) -> list[fc.Op]:
    count = draw(st.integers(1, 4))
    return fc.draw_ops(lambda lo, hi: draw(st.integers(lo, hi)), count)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-seeds")


def test_every_registered_format_has_a_seed():
    assert set(formats()) - {"memory"} <= {s.format for s in fc.SEEDS}


def test_seeds_read_cleanly(built, tmp_path):
    """The unmutated seeds are valid recordings (so mutations start from real content)."""
    for seed in ALL_SEEDS:
        try:
            folder = fc.build_seed(seed, built)
        except FileNotFoundError:
            continue  # a real recording that is absent
        assert fc.run_bounded(lambda: seed.check(folder / seed.open, seed.format), fc.folder_bytes(folder)) == "ok"


@pytest.mark.parametrize("seed", ALL_SEEDS, ids=[s.name for s in ALL_SEEDS])
def test_file_fuzz(seed, built, tmp_path):
    """Readers of every format (named, or detected from the mutated content) and the output files."""
    try:
        folder = fc.build_seed(seed, built)
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    case = fc.SeedCase(seed, folder, tmp_path)

    @given(target=st.sampled_from(seed.targets), ops=mutations(), named=st.booleans())
    def fuzz(target, ops, named):
        case.run(target, ops, named)

    fuzz()


@pytest.mark.parametrize("name", sorted(PAYLOADS))
def test_payload_fuzz(name):
    """Every zenoh message type through wire.decode, and the PLY codec."""
    seed, check, repair = PAYLOADS[name]

    @given(ops=mutations(), repaired=st.booleans())
    def fuzz(ops, repaired):
        fc.payload_case(seed, check, ops, repair if repaired else None)

    fuzz()


def test_the_bounds_catch_what_they_bound():
    """The oracle itself: a touched allocation over the bound and a loop that never ends both fail."""
    import numpy as np

    with pytest.raises(fc.MemoryExceeded):
        with fc.memory_bound(1000):
            np.ones(fc.MEMORY_BASE // 8 + (32 << 17))  # 32 MiB over the bound, every page written
    with pytest.raises(fc.CaseTimeout):
        with fc.time_bound(0.2):
            while True:
                pass
    with pytest.raises(AssertionError, match="not one line"):
        fc.run_bounded(lambda: (_ for _ in ()).throw(fc.InputError("a", "two\nlines")), 10)


def test_hdf5_probe_turns_a_hang_in_libhdf5_into_a_one_line_error(tmp_path, monkeypatch):
    """The forked probe's time limit (libhdf5 loops forever on some damaged files, in native code
    no signal interrupts; here the child's walk is made to hang the same way)."""
    import time

    from event3r_stream.errors import InputError
    from event3r_stream.io import h5_events, open_recording

    seed = next(s for s in fc.SEEDS if s.name == "project-h5")
    folder = fc.build_seed(seed, tmp_path)
    monkeypatch.setattr(h5_events, "_walk", lambda group: time.sleep(3600))
    monkeypatch.setattr(h5_events, "PROBE_SECONDS", 0.5)
    monkeypatch.setattr(h5_events, "_probed", {})
    with pytest.raises(InputError, match="libhdf5 did not finish reading the file's structure in 0.5 s") as err:
        open_recording(folder / seed.open)
    assert "\n" not in str(err.value)
    monkeypatch.undo()
    assert open_recording(folder / seed.open).event_count() == 400  # the real walk finishes
