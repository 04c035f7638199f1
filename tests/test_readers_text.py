"""ECD / rpg folders: events.txt and events.zip, calib.txt, groundtruth.txt, malformed lines."""

import zipfile

import numpy as np
import pytest
from conftest import random_events

from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.io import open_recording
from event3r_stream.io import text_events
from event3r_stream.io.text_events import parse_block


def ecd_lines(ev) -> str:
    return "".join(f"{t / 1e6:.9f} {x} {y} {int(p > 0)}\n" for t, x, y, p in zip(ev.t, ev.x, ev.y, ev.p))


def make_folder(tmp_path, ev, zipped=False):
    folder = tmp_path / "shapes_6dof"
    folder.mkdir()
    if zipped:
        with zipfile.ZipFile(folder / "events.zip", "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("events.txt", ecd_lines(ev))
    else:
        (folder / "events.txt").write_text(ecd_lines(ev))
    (folder / "calib.txt").write_text("199.092366542 198.82882047 132.192071378 110.712660011 "
                                      "-0.368436311798 0.150947243557 -0.000296130534385 -0.000759431726241 0.0\n")
    (folder / "groundtruth.txt").write_text("1.0 0.1 0.2 0.3 0 0 0 1\n2.0 0.1 0.2 0.3 0 0 0 1\n")
    return folder


@pytest.mark.parametrize("zipped", [False, True])
def test_ecd_folder(tmp_path, monkeypatch, zipped):
    monkeypatch.setattr(text_events, "BLOCK_BYTES", 4096)  # many blocks: lines cut across reads
    ev = random_events(3000, 240, 180, t0=1_000_000, span_us=2_000_000)
    folder = make_folder(tmp_path, ev, zipped)
    with open_recording(folder) as rec:
        assert rec.format == "ecd" and rec.sensor_size == (240, 180)
        got = Events.concatenate(list(rec.chunks(max_events=500)))
        assert all(np.array_equal(getattr(got, f), getattr(ev, f)) for f in "xytp")
        assert rec.camera.model == "radtan" and rec.camera.fx == pytest.approx(199.092366542)
        assert rec.camera.dist[0] == pytest.approx(-0.368436311798)
        assert rec.groundtruth.poses.shape == (2, 8)
        t0, t1 = int(ev.t[1000]), int(ev.t[2000])
        part = Events.concatenate(list(rec.chunks(t0, t1)))
        assert np.array_equal(part.t, ev.slice_time(t0, t1).t)
        assert rec.event_count() == 3000 and rec.time_range() == (int(ev.t[0]), int(ev.t[-1]))
    assert open_recording(folder / ("events.zip" if zipped else "events.txt")).format == "ecd"


def test_timestamps_are_exact_microseconds():
    x, y, t, p, lines = parse_block(b"1468940145.123456789 1 2 1\n0.0000005 3 4 0\n\n# comment\n7 0 0 1", "f")
    assert t.tolist() == [1468940145123457, 1, 7_000_000] and p.tolist() == [1, -1, 1] and lines == 5


@pytest.mark.parametrize(
    "text, line, message",
    [
        (b"0.1 1 2 1\n0.2 1 2\n", 2, "expected 4 numbers"),
        (b"0.1 1 2 1\n0.2 1 2 1 9\n", 2, "expected 4 numbers"),
        (b"0.1 1 2 1\n\n0.2 1 x 1\n", 3, "not a number"),
        (b"0.1 1 2 7\n", 1, "polarity"),
        (b"abc\n", 1, "not a number"),
    ],
)
def test_malformed_line_names_the_line(text, line, message):
    with pytest.raises(InputError, match=message) as err:
        parse_block(text, "events.txt")
    assert err.value.where == f"line {line}"


def test_malformed_line_number_counts_across_blocks(tmp_path, monkeypatch):
    monkeypatch.setattr(text_events, "BLOCK_BYTES", 64)
    lines = [f"0.{i:06d} 1 2 1" for i in range(100)]
    lines[77] = "0.000077 1 2"
    (tmp_path / "events.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="expected 4 numbers") as err:
        open_recording(tmp_path / "events.txt").event_count()
    assert err.value.where == "line 78" and str(tmp_path / "events.txt") in str(err.value)


def test_coordinates_outside_the_sensor(tmp_path):
    (tmp_path / "events.txt").write_text("0.1 1 2 1\n0.2 240 2 1\n")
    with pytest.raises(InputError, match="x=240 outside the 240x180 sensor") as err:
        open_recording(tmp_path).event_count()
    assert err.value.where == "event 1"


def test_empty_events_file(tmp_path):
    (tmp_path / "events.txt").write_text("")
    with pytest.raises(InputError, match="empty"):
        open_recording(tmp_path / "events.txt", "ecd")
    (tmp_path / "no_events").mkdir()
    with pytest.raises(InputError, match="neither events.txt nor events.zip"):
        open_recording(tmp_path / "no_events", "ecd")
