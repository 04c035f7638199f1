"""Ctrl-C and SIGTERM end every long command cleanly, zenoh on (issue 16).

First the mechanism (:mod:`event3r_stream.interrupts`) in a small child process with real signals;
then ``run --realtime``, ``live`` (fed by ``publish-events``) and ``demo`` in real processes with
the default configuration, publishing over zenoh on loopback, each stopped by SIGINT and by
SIGTERM at three moments: during the warm-up (before the run's clock), mid-stream, and during the
final flush (a second signal as soon as the run is winding down). Each time: no traceback, one
line on stderr, exit status 128 + the signal, outputs that agree with each other, and a listener
started before the run gets the final status with the state ``interrupted``.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from event3r_stream.io import outputs
from event3r_stream.io.listener import RunListener
from event3r_stream.io.transport import open_session, zenoh_config
from test_runner import checkpoint, sequence  # noqa: F401  (a tiny random model, 0.8 s of the demo scene)
from zenoh_loopback import free_endpoint, wait_until

SIGNALS = [signal.SIGINT, signal.SIGTERM]
SIG_IDS = ["SIGINT", "SIGTERM"]


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def _assert_clean(stderr: str) -> None:
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr


# ---------------------------------------------------------------- the mechanism

CHILD = textwrap.dedent("""
    import sys, time
    from event3r_stream import interrupts

    class Slow:
        def __del__(self):  # a signal handled in here: its KeyboardInterrupt is dropped, quietly
            print("in del", flush=True)
            time.sleep(5)

    out = sys.argv[1]
    with interrupts.handled(name="child"):
        try:
            Slow()
            interrupts.check()
            print("not reached", flush=True)
        except KeyboardInterrupt:
            print(f"interrupted by {interrupts.signal_name()}", flush=True)
            with interrupts.deferred():
                print("flushing", flush=True)
                time.sleep(1.0)  # the second signal comes here: it waits for the block
                open(out, "w").write("flushed")
            print("after the block: not reached", flush=True)
""")


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_second_signal_exits_at_once_after_a_deferred_block(tmp_path, sig):
    out = tmp_path / "flushed.txt"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "in del\n"
        proc.send_signal(sig)
        assert proc.stdout.readline() == f"interrupted by {sig.name}\n"
        assert proc.stdout.readline() == "flushing\n"
        t0 = time.monotonic()
        proc.send_signal(sig)
        rest, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert time.monotonic() - t0 > 0.5  # the block ran to its end
    assert proc.returncode == 128 + sig
    assert out.read_text() == "flushed" and rest == ""
    assert err == "child: interrupted again, exiting at once\n"


def test_a_signal_during_the_warm_up_acts_when_it_ends(monkeypatch):
    """The warm-up loads compiled kernels: a signal that comes in the middle does not cut it (a
    half-made llvmlite object prints a traceback at exit), it raises KeyboardInterrupt once the
    warm-up has run to its end."""
    from event3r_stream import assembly, interrupts

    done = []

    def slow_warm_up(cfg, predictor, windows):
        time.sleep(0.5)  # the signal comes here
        done.append(windows)
        return {}

    monkeypatch.setattr(assembly, "_warm_up", slow_warm_up)
    timer = threading.Timer(0.1, lambda: signal.raise_signal(signal.SIGINT))
    with pytest.raises(KeyboardInterrupt), interrupts.handled():
        timer.start()
        assembly.warm_up({}, None)
    timer.join()
    assert done == [3] and interrupts.signal_name() == "SIGINT"


def test_a_signal_after_the_command_returned_exits_at_once(tmp_path):
    """Run as the program, a command that has returned (the interpreter tearing down, here an
    atexit hook) exits at once on a signal: no KeyboardInterrupt traceback from the shutdown."""
    code = textwrap.dedent("""
        import atexit, sys, time
        from event3r_stream.cli import main
        atexit.register(lambda: (print("exiting", flush=True), time.sleep(10)))
        sys.argv = ["event3r-stream", "info", "--help"]
        try:
            main()
        except SystemExit:
            pass
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert wait_until(lambda: proc.stdout.readline() == "exiting\n", timeout=60)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert err == "event3r-stream info: interrupted, exiting at once\n"


# ---------------------------------------------------------------- the commands end to end

WARM_UP_LINE = "loading the model and warming up the pipeline"
FAST_RETRY = json.dumps({"period_init_ms": 20, "period_max_ms": 50, "period_increase_factor": 1.5})


class Scenario:
    """One pipeline command in its own process on its own loopback port, a listener started
    before it, and a signal sent at a moment observed from the outside."""

    def __init__(self, command: str, sig: signal.Signals, moment: str, base: Path, sequence: Path,
                 checkpoint: Path):
        self.command, self.sig, self.moment, self.sequence = command, sig, moment, sequence
        self.name = f"{command}-{sig.name}-{moment}".lower()
        self.endpoint = free_endpoint()
        folder = base / self.name
        folder.mkdir(parents=True)
        self.out = folder
        if command == "run":
            argv = ["run", str(sequence), "--out", str(folder), "--realtime", "--speed", "0.5"]
        elif command == "live":
            argv = ["live", "--calibration", str(sequence), "--out", str(folder), "--wait", "60"]
        else:  # demo simulates its sequence unless it is there: the module's one is
            shutil.copy(sequence, folder / "demo_0.8s.h5")
            argv = ["demo", "--out", str(folder), "--duration", "0.8", "--realtime"]
            self.out = folder / "run"
        self.argv = [sys.executable, "-m", "event3r_stream", *argv, "--checkpoint", str(checkpoint),
                     "--threads", "1", "--run", self.name, "--zenoh-listen", self.endpoint]
        self.stdout: list[str] = []  # the command's
        self.errors: list[list[str]] = []  # stderr lines of each process
        self.procs: list[subprocess.Popen] = []
        self.readers: list[threading.Thread] = []
        self.error: BaseException | None = None
        conf = zenoh_config(connect=[self.endpoint])
        conf.insert_json5("connect/retry", FAST_RETRY)  # joins within 50 ms of the run's session
        self.session = open_session(conf)
        self.listener = RunListener(self.session, self.name)

    # -- driving

    def drive(self) -> None:
        try:
            self._drive()
        except BaseException as exc:  # noqa: BLE001 - reported by check()
            self.error = exc

    def _drive(self) -> None:
        proc = self._start(self.argv)
        assert self._wait(lambda: WARM_UP_LINE in self.stdout_text, 120), "no warm-up line"
        if self.moment == "warmup":
            # the session is open before the warm-up line: let the listener join first
            assert self._wait(lambda: list(self.session.info.peers_zid()), 10)
            time.sleep(0.1)
            proc.send_signal(self.sig)
        else:
            if self.command == "live":
                assert self._wait(lambda: "waiting for events on" in self.stdout_text, 120)
                self._start(["publish-events", str(self.sequence), "--run", self.name, "--zenoh-connect",
                             self.endpoint, "--speed", "1", "--wait-subscriber", "30"], module=True)
            assert self._wait(lambda: self.listener.stats()["poses"] >= 2, 120), "no poses"
            proc.send_signal(self.sig)
            if self.moment == "flush":  # the final status is out: it is winding down
                self._wait(lambda: self.listener.status is not None and self.listener.status.state != "running", 30)
                proc.send_signal(self.sig)
        for p in self.procs:
            p.wait(timeout=60)
        for t in self.readers:
            t.join(10)

    def _start(self, argv: list[str], module: bool = False) -> subprocess.Popen:
        argv = [sys.executable, "-m", "event3r_stream", *argv] if module else argv
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out = self.stdout if not self.procs else []
        self.errors.append([])
        self.procs.append(proc)
        for stream, lines in ((proc.stdout, out), (proc.stderr, self.errors[-1])):
            self.readers.append(threading.Thread(target=lines.extend, args=(stream,), daemon=True))
            self.readers[-1].start()
        return proc

    def _wait(self, condition, timeout: float) -> bool:
        return wait_until(lambda: condition() or self.procs[0].poll() is not None, timeout, 0.005) and condition()

    @property
    def stdout_text(self) -> str:
        return "".join(self.stdout)

    @property
    def stderr(self) -> str:
        return "".join(self.errors[0]) if self.errors else ""

    def close(self) -> None:
        for p in self.procs:
            p.kill()
            p.wait()
        self.listener.close()
        self.session.close()

    # -- checking

    def check(self) -> None:
        """Assert everything: exit status, one stderr line, the outputs and the final status heard."""
        if self.error is not None:
            raise AssertionError(f"{self.name}: {self.error!r}\nstdout:\n{self.stdout_text}\nstderr:\n{self.stderr}")
        proc = self.procs[0]
        _assert_clean(self.stderr)
        assert proc.returncode == 128 + self.sig, (self.name, proc.returncode, self.stderr)
        line = f"event3r-stream {self.command}: interrupted"
        allowed = {line, f"{line} again, exiting at once"} if self.moment == "flush" else {line}
        assert len(_lines(self.stderr)) == 1 and _lines(self.stderr)[0] in allowed, (self.name, self.stderr)
        for p, err in zip(self.procs[1:], self.errors[1:]):  # publish-events: it ends its replay on its own
            assert p.returncode == 0, "".join(err)
            _assert_clean("".join(err))
        summary_path = self.out / outputs.SUMMARY
        # stopped in the warm-up: nothing processed, nothing written (on a loaded machine a short
        # warm-up may end before the signal lands: then the run's files are checked as mid-stream)
        written = self.moment != "warmup" or summary_path.exists()
        if not written:
            assert not (self.out / outputs.TRAJECTORY).exists()
        else:
            summary = json.loads(summary_path.read_text())
            assert summary["interrupted"], self.name
            assert summary["windows"] >= (2 if self.moment != "warmup" else 0)  # what the listener saw, or more
            assert len(outputs.read_trajectory(self.out / outputs.TRAJECTORY)) == summary["windows"]
            assert len(outputs.read_keyframes(self.out / outputs.KEYFRAMES).t) == summary["keyframes"]
            outputs.read_map(self.out / outputs.MAP)
        heard = wait_until(lambda: self.listener.status is not None and self.listener.status.state != "running", 5)
        assert heard, f"{self.name}: no final status"
        assert self.listener.status.state == "interrupted", self.name
        if written:
            assert self.listener.status.windows == summary["windows"]


@pytest.mark.slow
@pytest.mark.parametrize("moment", ["warmup", "midstream", "flush"])
@pytest.mark.parametrize("command", ["run", "live", "demo"])
def test_interrupted_command_ends_cleanly_and_says_so_over_zenoh(command, moment, sequence, checkpoint, tmp_path):
    """SIGINT and SIGTERM side by side (one process each, on two cores)."""
    scenarios = [Scenario(command, sig, moment, tmp_path, sequence, checkpoint) for sig in SIGNALS]
    try:
        threads = [threading.Thread(target=s.drive) for s in scenarios]
        for t in threads:
            t.start()
        for t in threads:
            t.join(300)
        for s in scenarios:
            s.check()
    finally:
        for s in scenarios:
            s.close()
