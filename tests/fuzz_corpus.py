"""Fuzzing corpus and oracle, shared by tests/test_fuzz.py (hypothesis) and bench/fuzz.py (long runs).

Seeds are small files of every registered format (written here) and the real recordings of
shared/data/real; zenoh payloads and PLY bytes are encoded here. A case mutates one file of a
seed (byte flips, truncation, spliced garbage, integers claiming absurd sizes, digit runs made
huge) and runs the reader or decoder on it. The outcome must be a one-line InputError or valid
output, within a time and memory bound set by the input's real size (:func:`run_bounded`).
"""

from __future__ import annotations

import faulthandler
import json
import math
import os
import shutil
import signal
import struct
import time
import tracemalloc
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import faery
import h5py
import hdf5plugin
import numpy as np

from event3r_stream.camera import Camera
from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.imu import ImuSamples
from event3r_stream.io import open_recording, wire
from event3r_stream.io.outputs import KeyframeArrays, read_keyframes, read_map, read_trajectory, write_keyframes
from event3r_stream.io.project_h5 import write_project_h5
from event3r_stream.ply import decode_ply, encode_ply

CASE_SECONDS = 30.0
"""A case running longer is a hang (typical cases take milliseconds; this only fires on a loop
that does not end, so a loaded machine cannot fail it)."""
MEMORY_BASE = 64 << 20
MEMORY_PER_BYTE = 512
"""Peak memory a case may take: ``MEMORY_BASE + MEMORY_PER_BYTE * input bytes``: generous for decoding (EVT3 vector words expand 2 bytes into 12 events), far below
what an absurd size claim in a header would allocate."""
HEAD_BYTES = 512  # half of the mutations aim at the first bytes, where the headers are
BIG_VALUES = (0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 0x7FFFFFFFFFFFFFFF, 0xFFFFFFFFFFFFFFFF, 1 << 40, 1 << 20)


# ---------------------------------------------------------------- mutations


Op = tuple  # ("flip", pos, mask) | ("truncate", keep) | ("splice", pos, cut, garbage) | ("big", pos, width, value) | ("digits", k, value)


def draw_ops(randint: Callable[[int, int], int], count: int) -> list[Op]:
    """``count`` mutations drawn with ``randint(lo, hi)`` (inclusive): hypothesis' or random's."""
    ops: list[Op] = []
    for _ in range(count):
        kind = randint(0, 4)
        pos = randint(0, HEAD_BYTES) if randint(0, 1) else randint(0, 1 << 30)
        if kind == 0:
            ops.append(("flip", pos, randint(1, 255)))
        elif kind == 1:
            ops.append(("truncate", pos))
        elif kind == 2:
            garbage = bytes(randint(0, 255) for _ in range(randint(0, 16)))
            ops.append(("splice", pos, randint(0, 64), garbage))
        elif kind == 3:
            ops.append(("big", pos, (2, 4, 8)[randint(0, 2)], BIG_VALUES[randint(0, len(BIG_VALUES) - 1)]))
        else:
            ops.append(("digits", randint(0, 63), BIG_VALUES[randint(0, len(BIG_VALUES) - 1)]))
    return ops


def mutate(data: bytes, ops: list[Op]) -> bytes:
    """Apply ``ops`` in order; positions wrap around the current length."""
    buf = bytearray(data)
    for op in ops:
        n = len(buf)
        if op[0] == "truncate":
            del buf[op[1] % (n + 1):]
            continue
        if op[0] == "digits":
            runs = _digit_runs(buf)
            if runs:
                a, b = runs[op[1] % len(runs)]
                buf[a:b] = str(op[2]).encode()
            continue
        if n == 0:
            continue
        pos = op[1] % n
        if op[0] == "flip":
            buf[pos] ^= op[2]
        elif op[0] == "splice":
            buf[pos : pos + op[2]] = op[3]
        elif op[0] == "big":
            width, value = op[2], op[3]
            buf[pos : pos + width] = (value & ((1 << (8 * width)) - 1)).to_bytes(width, "little")
    return bytes(buf)


def _digit_runs(buf: bytearray, limit: int = 4096) -> list[tuple[int, int]]:
    """Spans of ASCII digits in the first ``limit`` bytes (text headers: sizes, counts)."""
    runs, start = [], None
    for i, c in enumerate(buf[:limit]):
        if 48 <= c <= 57:
            start = i if start is None else start
        elif start is not None:
            runs.append((start, i))
            start = None
    return runs


# ---------------------------------------------------------------- seeds


def check_recording(path: Path, format: str | None) -> int:
    """Open and read everything a user's command would; assert what comes out is valid."""
    with open_recording(path, format) as rec:
        w, h = rec.sensor_size
        assert 0 < w <= 65535 and 0 < h <= 65535, (w, h)
        cam = rec.camera
        assert cam is None or isinstance(cam, Camera)
        gt = rec.groundtruth
        if gt.poses is not None:
            assert gt.poses.ndim == 2 and gt.poses.shape[1] == 8, gt.poses.shape
        if "depth" in gt.kinds:
            gt.load_depth(0)
        if rec.rectify_map is not None:
            assert rec.rectify_map.shape == (h, w, 2), rec.rectify_map.shape
        if callable(getattr(rec, "imu", None)):
            rec.imu()
        n, last = 0, None
        for ev in rec.chunks(max_events=1 << 16):
            assert isinstance(ev, Events) and ev.sensor_size == (w, h)
            assert ev.x.dtype == np.uint16 and ev.y.dtype == np.uint16 and ev.t.dtype == np.int64
            if len(ev):
                assert int(ev.x.max()) < w and int(ev.y.max()) < h and np.all(np.abs(ev.p) == 1)
                assert np.all(np.diff(ev.t) >= 0) and (last is None or int(ev.t[0]) >= last)
                last = int(ev.t[-1])
            n += len(ev)
        if n:
            t0, t1 = rec.time_range()
            assert t0 <= t1
        return n


def check_output(path: Path, format: str | None = None) -> None:
    """Read back a run's output file (``eval`` and users' scripts do)."""
    if path.suffix == ".tum":
        assert read_trajectory(path).shape[1] == 8
    elif path.suffix == ".h5":
        assert isinstance(read_keyframes(path), KeyframeArrays)
    else:
        read_map(path)


@dataclass(frozen=True)
class Seed:
    """A folder built by ``build``: ``open`` is what the reader opens, ``targets`` the files mutated,
    ``check(path, format or None)`` the reader with its assertions on the output."""

    name: str
    format: str
    open: str
    targets: tuple[str, ...]
    build: Callable[[Path], None]
    check: Callable[[Path, str | None], object] = check_recording


def _events(n: int, w: int, h: int, t0: int = 1_000_000, span: int = 200_000, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    return Events.from_arrays(rng.integers(0, w, n), rng.integers(0, h, n), np.sort(rng.integers(t0, t0 + span, n)),
                              rng.integers(0, 2, n), w, h)


def _poses(n: int = 4) -> np.ndarray:
    rows = np.zeros((n, 8))
    rows[:, 0] = np.linspace(1.0, 1.2, n)
    rows[:, 1] = np.linspace(0, 0.1, n)
    rows[:, 7] = 1.0
    return rows


def _project(d: Path) -> None:
    ev = _events(400, 32, 24)
    write_project_h5(d / "seq.h5", ev, Camera.default_for(32, 24), poses=_poses(),
                     depth=np.ones((2, 24, 32), np.float32), depth_t=np.array([1.0, 1.1]))


def _mvsec(d: Path) -> None:
    ev = _events(300, 346, 260)
    with h5py.File(d / "seq_data.hdf5", "w") as f:
        f["davis/left/events"] = np.column_stack([ev.x, ev.y, 1.5e9 + ev.t * 1e-6, ev.p]).astype(np.float64)
    with h5py.File(d / "seq_gt.hdf5", "w") as f:
        g = f.create_group("davis/left")
        g["pose"], g["pose_ts"] = np.tile(np.eye(4), (3, 1, 1)), 1.5e9 + np.array([1.0, 1.1, 1.2])
        g["depth_image_raw"] = np.full((1, 260, 346), 3.0, np.float32)
        g["depth_image_raw_ts"] = 1.5e9 + np.array([1.1])


def _h5_columns(path: Path, ev: Events, **extra: np.ndarray) -> None:
    blosc = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)
    with h5py.File(path, "w") as f:
        for name in "xytp":
            a = getattr(ev, name) if name != "p" else (ev.p > 0).astype(np.uint8)
            f.create_dataset(f"events/{name}", data=a, chunks=(128,), **blosc)
        for name, value in extra.items():
            f[name] = value


def _dsec(d: Path) -> None:
    ev = _events(300, 640, 480)
    offset = int(ev.t[0])
    rel = ev.t - offset
    _h5_columns(d / "events.h5", Events(ev.x, ev.y, rel, ev.p, 640, 480), t_offset=np.int64(offset),
                ms_to_idx=np.searchsorted(rel, 1000 * np.arange(rel[-1] // 1000 + 1)).astype(np.uint64))
    u, v = np.meshgrid(np.arange(640, dtype=np.float32), np.arange(480, dtype=np.float32))
    with h5py.File(d / "rectify_map.h5", "w") as f:
        f.create_dataset("rectify_map", data=np.stack([u, v], -1), compression="gzip", shuffle=True, chunks=(60, 80, 2))
    (d / "cam_to_cam.yaml").write_text(
        "intrinsics:\n  camRect0:\n    camera_matrix: [560.0, 560.0, 320.0, 240.0]\n    resolution: [640, 480]\n"
        "  cam0:\n    camera_matrix: [555.0, 555.0, 320.0, 240.0]\n    distortion_coeffs: [-0.1, 0.01, 0.0, 0.0]\n")


def _tumvie(d: Path) -> None:
    _h5_columns(d / "desk-events_left.h5", _events(300, 1280, 720))
    (d / "mocap_data.txt").write_text("# t_us tx ty tz qx qy qz qw\n1000000 0.1 0.2 0.3 0 0 0 1\n"
                                      "1100000 0.2 0.2 0.3 0 0 0.7071068 0.7071068\n")
    (d / "imu_data.txt").write_text("".join(f"{1_000_000 + 1000 * i} 0.01 0.02 0.03 0.1 0.2 9.8 25.0\n"
                                            for i in range(20)))
    intr = [{"camera_type": "kb4", "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0,
                                                  "k1": 0.01, "k2": 0.0, "k3": 0.0, "k4": 0.0}}] * 4
    (d / "camera-calibration.json").write_text(json.dumps(
        {"value0": {"intrinsics": intr, "resolution": [[1280, 720]] * 4}}))


def _ecd_text(ev: Events) -> str:
    return "".join(f"{t / 1e6:.9f} {x} {y} {int(p > 0)}\n" for t, x, y, p in zip(ev.t, ev.x, ev.y, ev.p))


def _ecd(d: Path, zipped: bool = False) -> None:
    text = _ecd_text(_events(300, 240, 180))
    if zipped:
        with zipfile.ZipFile(d / "events.zip", "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("events.txt", text)
    else:
        (d / "events.txt").write_text(text)
    (d / "calib.txt").write_text("199.09 198.83 132.19 110.71 -0.368 0.151 -0.0003 -0.0008 0.0\n")
    (d / "groundtruth.txt").write_text("1.0 0.1 0.2 0.3 0 0 0 1\n1.1 0.1 0.2 0.3 0 0 0 1\n")
    (d / "imu.txt").write_text("".join(f"{1 + i / 1000:.6f} 0.1 0.2 9.8 0.01 0.02 0.03\n" for i in range(20)))


def _faery_file(name: str, version: str | None) -> Callable[[Path], None]:
    def build(d: Path) -> None:
        ev = _events(300, 640, 480, span=30_000_000)  # > 2**24 us: EVT3 time wraps
        arr = np.zeros(len(ev), dtype=faery.EVENTS_DTYPE)
        arr["t"], arr["x"], arr["y"], arr["on"] = ev.t, ev.x, ev.y, ev.p > 0
        faery.events_stream_from_array(arr, (640, 480)).to_file(d / name, version=version, zero_t0=False)
    return build


def _npy(d: Path) -> None:
    ev = _events(300, 64, 48)
    arr = np.zeros(len(ev), dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
    for f in "txyp":
        arr[f] = getattr(ev, f)
    np.save(d / "ev.npy", arr)


def _npz(compressed: bool) -> Callable[[Path], None]:
    def build(d: Path) -> None:
        ev = _events(600, 64, 48)  # members over 4 KiB: uncompressed ones are memory-mapped
        save = np.savez_compressed if compressed else np.savez
        save(d / "ev.npz", t=ev.t * 1e-6, x=ev.x, y=ev.y, p=ev.p, width=64, height=48)
    return build


def _bag(name: str, ros: int, storage: str = "sqlite3") -> Callable[[Path], None]:
    def build(d: Path) -> None:
        from event3r_stream.io.rosbag import write_bag

        ev = _events(300, 240, 180)
        imu = ImuSamples(np.arange(1_000_000, 1_200_000, 10_000, dtype=np.int64), np.tile([0.1, 0.2, 9.8], (20, 1)),
                         np.full((20, 3), 0.01))
        write_bag(d / name, [ev[:150], ev[150:]], ros, camera=Camera.default_for(240, 180), poses=_poses(),
                  imu=imu, storage=storage, message_us=20_000)
    return build


def _real(name: str) -> Callable[[Path], None]:
    def build(d: Path) -> None:
        from conftest import real_data_dir

        found = real_data_dir()
        if found is None or not (found / name).is_file():
            raise FileNotFoundError(f"real recording {name} not found (shared/data/real)")
        shutil.copyfile(found / name, d / name)
    return build


SEEDS: tuple[Seed, ...] = (
    Seed("project-h5", "project-h5", "seq.h5", ("seq.h5",), _project),
    Seed("mvsec", "mvsec", "seq_data.hdf5", ("seq_data.hdf5", "seq_gt.hdf5"), _mvsec),
    Seed("dsec", "dsec", "events.h5", ("events.h5", "rectify_map.h5", "cam_to_cam.yaml"), _dsec),
    Seed("tum-vie", "tum-vie", "desk-events_left.h5",
         ("desk-events_left.h5", "mocap_data.txt", "camera-calibration.json", "imu_data.txt"), _tumvie),
    Seed("ecd", "ecd", ".", ("events.txt", "calib.txt", "groundtruth.txt", "imu.txt"), _ecd),
    Seed("ecd-zip", "ecd", ".", ("events.zip",), lambda d: _ecd(d, zipped=True)),
    Seed("evt3", "prophesee-raw", "a.raw", ("a.raw",), _faery_file("a.raw", "evt3")),
    Seed("evt2", "prophesee-raw", "b.raw", ("b.raw",), _faery_file("b.raw", "evt2")),
    Seed("aedat4", "aedat4", "c.aedat4", ("c.aedat4",), _faery_file("c.aedat4", None)),
    Seed("dat", "prophesee-dat", "d.dat", ("d.dat",), _faery_file("d.dat", "dat2")),
    Seed("es", "es", "e.es", ("e.es",), _faery_file("e.es", None)),
    Seed("npy", "numpy", "ev.npy", ("ev.npy",), _npy),
    Seed("npz", "numpy", "ev.npz", ("ev.npz",), _npz(False)),
    Seed("npz-compressed", "numpy", "ev.npz", ("ev.npz",), _npz(True)),
    Seed("rosbag1", "rosbag", "seq.bag", ("seq.bag",), _bag("seq.bag", 1)),
    Seed("rosbag2-sqlite3", "rosbag", "seq2", ("seq2/seq2.db3", "seq2/metadata.yaml"), _bag("seq2", 2)),
    Seed("rosbag2-mcap", "rosbag", "seq3", ("seq3/seq3.mcap", "seq3/metadata.yaml"), _bag("seq3", 2, "mcap")),
    Seed("real-aedat4", "aedat4", "dvxplorer_320x240.aedat4", ("dvxplorer_320x240.aedat4",),
         _real("dvxplorer_320x240.aedat4")),
    Seed("real-evt2", "prophesee-raw", "prophesee_gen3_evt2.raw", ("prophesee_gen3_evt2.raw",),
         _real("prophesee_gen3_evt2.raw")),
    Seed("real-evt3", "prophesee-raw", "prophesee_gen4_evt3.raw", ("prophesee_gen4_evt3.raw",),
         _real("prophesee_gen4_evt3.raw")),
)


def _outputs(d: Path) -> None:
    """A run's output files (``eval`` and users read them back)."""
    (d / "trajectory.tum").write_text("1.0 0 0 0 0 0 0 1\n1.05 0.01 0 0 0 0 0 1\n")
    depth = np.ones((1, 6, 8), np.float32)
    write_keyframes(d / "keyframes.h5", KeyframeArrays(np.array([1.0]), np.eye(4)[None], np.eye(3), depth, depth))
    (d / "map.ply").write_bytes(ply_seed())


OUTPUT_SEEDS: tuple[Seed, ...] = tuple(
    Seed(f"output-{name}", "", name, (name,), _outputs, check_output)
    for name in ("trajectory.tum", "keyframes.h5", "map.ply"))


def build_seed(seed: Seed, root: Path) -> Path:
    """The seed's folder under ``root`` (built once)."""
    folder = root / seed.name
    if not folder.is_dir():
        tmp = root / f"{seed.name}.part"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        seed.build(tmp)
        tmp.rename(folder)
    return folder


# ---------------------------------------------------------------- payloads


def wire_seeds() -> dict[str, bytes]:
    """One payload of every message type."""
    ev = _events(50, 64, 48)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    ids = np.arange(5, dtype=np.uint64)
    pts = np.arange(15, dtype=np.float32).reshape(5, 3)
    messages = [
        wire.EventPacket(3, ev, end_of_stream=False),
        wire.Pose(4, 1.25, T, 2, 0.9),
        wire.Keyframe(2, 1.2, T, np.eye(3), np.ones((6, 8), np.float32), np.ones((6, 8), np.float32)),
        wire.MapDelta(7, 3, 2, ids, pts, np.ones(5, np.float32), np.array([9], np.uint64)),
        wire.MapSnapshot(7, 3, ids, pts, np.ones(5, np.float32)),
        wire.Trajectory(np.column_stack([np.arange(3.0), np.zeros((3, 6)), np.ones(3)])),
        wire.Status(seq=5, events=100, windows=3, extra={"note": "fuzz", "lost": 0}),
        wire.ImuPacket(6, ImuSamples(np.arange(1000, 1010, dtype=np.int64) * 1000, np.tile([0.1, 0.2, 9.8], (10, 1)),
                                     np.full((10, 3), 0.01)), T),
    ]
    out = {type(m).__name__: wire.encode(m) for m in messages}
    assert {wire.read_header(d) for d in out.values()} == set(wire.MessageType), "a message type has no seed"
    return out


def check_wire(data: bytes) -> None:
    msg = wire.decode(data, "fuzz")
    if isinstance(msg, wire.EventPacket):
        assert isinstance(msg.events, Events)
    elif isinstance(msg, (wire.Pose, wire.Keyframe)):
        assert math.isfinite(msg.t_s) and np.all(np.isfinite(msg.T_wc))
    elif isinstance(msg, wire.ImuPacket):
        assert isinstance(msg.samples, ImuSamples) and np.all(np.isfinite(msg.T_cam_imu))


def ply_seed() -> bytes:
    return encode_ply(np.arange(30, dtype=np.float32).reshape(10, 3), np.ones(10, np.float32))


def check_ply(data: bytes) -> None:
    pts, conf = decode_ply(data, "fuzz.ply")
    assert pts.shape == (len(conf), 3)


Repair = Callable[[bytes], bytes]


def wire_size_repaired(data: bytes) -> bytes:
    """The header's body size set to the payload's (so a mutation reaches the body's decoder)."""
    if len(data) < wire.HEADER.size:
        return data
    return data[:8] + struct.pack("<I", len(data) - wire.HEADER.size) + data[12:]


def payload_seeds() -> dict[str, tuple[bytes, Callable[[bytes], object], Repair | None]]:
    """Byte decoders by name: seed payload, the decoder with its assertions, and a repair that
    keeps a mutated payload's framing consistent (applied to half of the cases)."""
    out: dict[str, tuple[bytes, Callable[[bytes], object], Repair | None]] = {
        f"wire-{name}": (data, check_wire, wire_size_repaired) for name, data in wire_seeds().items()}
    out["ply"] = (ply_seed(), check_ply, None)
    return out


def payload_case(seed: bytes, check: Callable[[bytes], object], ops: list[Op], repair: Repair | None = None) -> str:
    data = mutate(seed, ops)
    data = repair(data) if repair is not None else data
    return run_bounded(lambda: check(data), len(data))


# ---------------------------------------------------------------- bounds


class CaseTimeout(BaseException):
    """A case ran past :data:`CASE_SECONDS` (a BaseException: readers' ``except Exception`` must not hide it)."""


class MemoryExceeded(AssertionError):
    pass


@contextmanager
def time_bound(seconds: float = CASE_SECONDS) -> Iterator[None]:
    """Raise :class:`CaseTimeout` in Python code after ``seconds``; a hang inside native code is
    ended by faulthandler (tracebacks of all threads, then exit) at twice that."""
    def on_alarm(signum: int, frame: object) -> None:
        raise CaseTimeout(f"case ran longer than {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    faulthandler.dump_traceback_later(2 * seconds, exit=True)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        faulthandler.cancel_dump_traceback_later()
        signal.signal(signal.SIGALRM, previous)


def _rss_peak_reset() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM (Linux)
        return True
    except OSError:
        return False


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1])
    return 0


@contextmanager
def memory_bound(input_bytes: int) -> Iterator[None]:
    """Fail with :class:`MemoryExceeded` when the block's peak memory passes the bound: the
    resident set where Linux can reset its high-water mark (memory really used, native libraries
    included), else numpy's allocations as tracemalloc sees them. (An allocation that is only
    claimed, never touched, is not resident: CPython's ``read(n)`` of a size from a damaged header
    reserves n bytes; where the claim cannot be reserved it is a MemoryError, which fails the case.)"""
    limit = MEMORY_BASE + MEMORY_PER_BYTE * input_bytes
    rss = _rss_peak_reset()
    if rss:
        base = _status_kb("VmRSS:") * 1024
    else:
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
    try:
        yield
    finally:
        if rss:
            peak = _status_kb("VmHWM:") * 1024 - base
        else:
            peak = tracemalloc.get_traced_memory()[1] - base
            tracemalloc.stop()
    if peak > limit:
        raise MemoryExceeded(f"peak {peak >> 20} MiB {'resident' if rss else 'traced'}, over the bound "
                             f"{limit >> 20} MiB for {input_bytes} input bytes")


def run_bounded(case: Callable[[], object], input_bytes: int) -> str:
    """Run ``case``: ``"ok"`` for valid output, ``"error"`` for a one-line InputError; anything
    else (another exception, a multi-line message, a hang, too much memory) propagates."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with time_bound(), memory_bound(input_bytes):
            try:
                case()
            except InputError as exc:
                text = str(exc)
                assert text and "\n" not in text and "Traceback" not in text, f"not one line: {text!r}"
                return "error"
    return "ok"


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


class SeedCase:
    """A working copy of a seed folder whose target files are overwritten per case and restored."""

    def __init__(self, seed: Seed, built: Path, work: Path):
        self.seed = seed
        self.folder = work / seed.name
        shutil.rmtree(self.folder, ignore_errors=True)
        shutil.copytree(built, self.folder)
        self.original = {t: (self.folder / t).read_bytes() for t in seed.targets}
        self.version = time.time_ns()
        with warnings.catch_warnings():  # warm up (compiled parsers, imports) outside the memory bound
            warnings.simplefilter("ignore")
            seed.check(self.folder / seed.open, seed.format)

    def run(self, target: str, ops: list[Op], named: bool) -> str:
        data = mutate(self.original[target], ops)
        path = self.folder / target
        path.write_bytes(data)
        self.version += 1  # a new modification time for every case: readers may cache per file version
        os.utime(path, ns=(self.version, self.version))
        try:
            size = folder_bytes(self.folder)
            fmt = self.seed.format if named else None
            return run_bounded(lambda: self.seed.check(self.folder / self.seed.open, fmt), size)
        finally:
            path.write_bytes(self.original[target])
