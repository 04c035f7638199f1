"""Prophesee RAW (own decoder), AEDAT4 / DAT / .es (faery) on files written here, and the real
recordings of shared/data/real (EVT3 checked against its reference decode)."""

import faery
import numpy as np
import pytest
from conftest import random_events

from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.io import open_recording
from event3r_stream.io import prophesee


def to_faery(ev):
    arr = np.zeros(len(ev), dtype=faery.EVENTS_DTYPE)
    arr["t"], arr["x"], arr["y"], arr["on"] = ev.t, ev.x, ev.y, ev.p > 0
    return arr


@pytest.mark.parametrize(
    "name, version, fmt",
    [("a.raw", "evt3", "prophesee-raw"), ("b.raw", "evt2", "prophesee-raw"), ("c.dat", "dat2", "prophesee-dat"),
     ("d.aedat4", None, "aedat4"), ("e.es", None, "es")],
)
def test_vendor_roundtrip(tmp_path, monkeypatch, name, version, fmt):
    monkeypatch.setattr(prophesee, "BLOCK_BYTES", 1000)  # decoder state carried across many blocks
    ev = random_events(20_000, 640, 480, t0=3_000_000, span_us=40_000_000)  # > 2**24 us: EVT3 wraps
    path = tmp_path / name
    faery.events_stream_from_array(to_faery(ev), (640, 480)).to_file(path, version=version, zero_t0=False)
    with open_recording(path) as rec:
        assert rec.format == fmt and rec.sensor_size == (640, 480)
        got = Events.concatenate(list(rec.chunks(max_events=3000)))
        assert all(np.array_equal(getattr(got, f), getattr(ev, f)) for f in "xytp")
        t0, t1 = int(ev.t[5000]), int(ev.t[6000])
        part = Events.concatenate(list(rec.chunks(t0, t1)))
        assert np.array_equal(part.t, ev.slice_time(t0, t1).t)


def test_raw_header_without_format(tmp_path):
    (tmp_path / "x.raw").write_bytes(b"% date today\n% end\n\x00\x00\x00\x00")
    with pytest.raises(InputError, match="unsupported or missing event format"):
        open_recording(tmp_path / "x.raw", "prophesee-raw")


def test_damaged_aedat(tmp_path):
    (tmp_path / "x.aedat4").write_bytes(b"#!AER-DAT4.0\r\n" + b"\xff" * 64)
    with pytest.raises(InputError, match="cannot decode as aedat4|AEDAT4 header"):
        open_recording(tmp_path / "x.aedat4").event_count()


# --- the real recordings -------------------------------------------------------------------

def test_real_evt3_equals_reference(real_data):
    ref = np.load(real_data / "prophesee_gen4_evt3.reference.npy")
    with open_recording(real_data / "prophesee_gen4_evt3.raw") as rec:
        assert rec.format == "prophesee-raw" and rec.sensor_size == (1280, 720)
        ev = Events.concatenate(list(rec.chunks()))
    assert len(ev) == len(ref) == 219_596
    assert np.array_equal(ev.x, ref["x"]) and np.array_equal(ev.y, ref["y"])
    assert np.array_equal(ev.p > 0, ref["p"] > 0)
    # Timestamps: the low 12 bits (TIME_LOW) agree event for event. The reference (expelliarmus)
    # adds 4096 us at every backward TIME_LOW step, so it runs ahead by whole TIME_HIGH periods,
    # never decreasing; ours follows TIME_HIGH and spans the 8.8 ms the recording holds.
    assert np.array_equal(ev.t % 4096, ref["t"] % 4096)
    lead = ref["t"] - ev.t
    assert np.all(lead % 4096 == 0) and np.all(np.diff(lead) >= 0)
    assert np.all(np.diff(ev.t) >= 0) and ev.t[-1] - ev.t[0] == 8801


def test_real_evt2_matches_faery(real_data):
    path = real_data / "prophesee_gen3_evt2.raw"
    with open_recording(path) as rec:
        assert rec.sensor_size == (640, 480)  # Gen3 header without geometry
        ev = Events.concatenate(list(rec.chunks()))
    f = np.concatenate(list(faery.events_stream_from_file(path, dimensions_fallback=(640, 480))))
    assert len(ev) == len(f) == 539_481
    assert np.array_equal(ev.t, f["t"].astype(np.int64)) and np.array_equal(ev.x, f["x"])
    assert np.array_equal(ev.y, f["y"]) and np.array_equal(ev.p > 0, f["on"])


def test_real_aedat4(real_data):
    with open_recording(real_data / "dvxplorer_320x240.aedat4") as rec:
        assert rec.format == "aedat4" and rec.sensor_size == (320, 240)
        assert rec.event_count() == 111_954
        t0, t1 = rec.time_range()
        assert 0.58 < (t1 - t0) * 1e-6 < 0.60
        mid = t0 + 300_000
        part = Events.concatenate(list(rec.chunks(mid, mid + 50_000)))
        assert part.t.min() >= mid and part.t.max() < mid + 50_000 and len(part) > 1000
