import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import random_events

from event3r_stream.cli import build_parser, command_modules, main
from event3r_stream.io import open_recording


def ecd_folder(tmp_path, ev):
    (tmp_path / "events.txt").write_text("".join(f"{t / 1e6:.6f} {x} {y} {int(p > 0)}\n"
                                                 for t, x, y, p in zip(ev.t, ev.x, ev.y, ev.p)))
    (tmp_path / "groundtruth.txt").write_text("0.5 1 2 3 0 0 0 1\n")
    return tmp_path


@pytest.mark.parametrize("name", sorted(command_modules()))
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as done:
        main([name, "--help"])
    assert done.value.code == 0 and "usage: event3r-stream " + name in capsys.readouterr().out


def test_info_and_convert_roundtrip(tmp_path, capsys):
    ev = random_events(5000, 240, 180, t0=100_000)
    (tmp_path / "seq").mkdir()
    src = ecd_folder(tmp_path / "seq", ev)
    assert main(["info", str(src)]) == 0
    text = capsys.readouterr().out
    assert "sensor:       240x180" in text and "events:       5,000" in text and "1 poses" in text
    out = tmp_path / "out" / "seq.h5"
    assert main(["convert", str(src), str(out), "--quiet"]) == 0
    with open_recording(out) as rec:
        got = np.concatenate([c.t for c in rec.chunks()])
        assert np.array_equal(got, ev.t) and rec.groundtruth.poses.shape == (1, 8)
        assert rec.camera_guessed  # ECD folder without calib.txt
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["events"] == 5000 and d["format"] == "project-h5" and d["calibration"]["guessed"]
    assert d["duration_s"] == pytest.approx((ev.t[-1] - ev.t[0]) * 1e-6)


def bad_inputs(tmp_path):
    good = random_events(200)
    np.savez(tmp_path / "unsorted.npz", t=good.t[::-1], x=good.x, y=good.y, p=good.p, width=64, height=48)
    (tmp_path / "bad.txt").write_text("0.1 1 2 1\n0.2 1 2\n")
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "junk.bin").write_bytes(b"\x01\x02\x03")
    np.savez(tmp_path / "nan.npz", t=np.array([0.1, np.nan]), x=[1, 2], y=[1, 2], p=[0, 1], width=4, height=4)
    np.savez(tmp_path / "outside.npz", t=[1, 2], x=[1, 9], y=[1, 2], p=[0, 1], width=4, height=4)
    (tmp_path / "trunc.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 100)
    with h5py.File(tmp_path / "nodata.h5", "w") as f:
        f.attrs["format"] = "event3r-stream/1"
    return {
        "missing": (tmp_path / "missing.h5", "no such file"),
        "unknown": (tmp_path / "junk.bin", "unknown event format"),
        "unsorted": (tmp_path / "unsorted.npz", "timestamps are not sorted"),
        "malformed": (tmp_path / "bad.txt", "line 2: expected 4 numbers"),
        "empty": (tmp_path / "empty.txt", "empty"),
        "nan": (tmp_path / "nan.npz", "not finite"),
        "outside": (tmp_path / "outside.npz", "outside the 4x4 sensor"),
        "truncated": (tmp_path / "trunc.h5", "truncated or not an HDF5 file"),
        "missing dataset": (tmp_path / "nodata.h5", "missing dataset"),
    }


@pytest.mark.parametrize("case", ["missing", "unknown", "unsorted", "malformed", "empty", "nan", "outside",
                                  "truncated", "missing dataset"])
@pytest.mark.parametrize("command", ["info", "convert"])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case, command):
    path, message = bad_inputs(tmp_path)[case]
    argv = [command, str(path)] + ([str(tmp_path / "o.h5")] if command == "convert" else [])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"event3r-stream {command}: error: {path}")
    assert message in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o.h5").exists()  # nothing half-written


@pytest.mark.parametrize("table, message", [
    ('[frontend.odometry]\nwindw = 6\n', "[frontend.odometry]: unknown key(s) windw (known: bundle, "),
    ('[frontnd]\nmode = "geometric"\n', "unknown table(s) frontnd (known: "),
    ('[run]\nflush_s = "often"\n', "[run] flush_s: expected float, got a string 'often'"),
    ('[keyframe]\nmax_rotation = [1, 2]\n', "[keyframe] max_rotation: expected float, got a list"),
    ('[frontend]\nmode = "optical"\n', "[frontend] mode must be one of"),
])
def test_a_pipeline_config_with_a_setting_it_does_not_read_is_one_line_and_exit_2(tmp_path, capsys, table, message):
    """``run`` (default flags: zenoh on) with a config that has a typo or a wrong type: one line
    naming the file, the table and the key, exit 2, and nothing written."""
    config = tmp_path / "bad.toml"
    config.write_text('extends = "default"\n' + table)
    src = ecd_folder(tmp_path, random_events(2000, 240, 180))
    assert main(["run", str(src), "--out", str(tmp_path / "out"), "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"event3r-stream run: error: {config}: ") and message in err[0], err
    assert not (tmp_path / "out").exists()


def test_sort_flag(tmp_path, capsys):
    path, _ = bad_inputs(tmp_path)["unsorted"]
    with pytest.warns(UserWarning, match="not sorted"):
        assert main(["info", str(path), "--sort"]) == 0
    assert "events:       200" in capsys.readouterr().out


def test_console_script_subprocess(tmp_path):
    script = Path(sys.executable).with_name("event3r-stream")
    assert script.exists(), "the console script is installed with the package"
    done = subprocess.run([str(script), "info", str(tmp_path / "nope.raw")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip() == f"event3r-stream info: error: {tmp_path / 'nope.raw'}: no such file or folder"


def test_parser_lists_the_commands():
    text = build_parser().format_help()
    assert all(name in text for name in ("info", "convert", "demo", "run", "live", "listen", "publish-events",
                                         "simulate", "make-dataset", "train", "eval", "eval-model"))


def test_every_subcommand_has_help(capsys):
    from event3r_stream.cli import command_modules

    for name in command_modules():
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        assert done.value.code == 0
        assert f"usage: event3r-stream {name}" in capsys.readouterr().out


def test_an_interrupt_dropped_by_a_callback_is_still_seen_by_check():
    import os
    import signal
    import time

    from event3r_stream import interrupts

    before = signal.getsignal(signal.SIGTERM)
    with interrupts.handled():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(2)  # the handler runs here and raises
        except KeyboardInterrupt:
            pass  # swallowed, as Python does inside a weakref callback or __del__
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()
    assert signal.getsignal(signal.SIGTERM) is before
    with interrupts.handled(raise_interrupt=False):
        interrupts.check()  # the flag starts clear
        os.kill(os.getpid(), signal.SIGINT)  # sets the flag, raises nothing
        assert interrupts.wait(2)
