"""The project's HDF5 event file (``format = "event3r-stream/1"``): reader and streaming writer.

Layout (ARCHITECTURE.md, documented in docs/formats.md): ``events/{x,y,t,p}``, ``ms_to_idx``
(``ms_to_idx[i]`` is the first event with ``t >= t_offset_us + 1000 i``, attribute
``t_offset_us``; the last entry is the event count), ``calibration/{K,dist,resolution}``
(attribute ``model``), optional ``groundtruth/{poses,depth,depth_t,imu_bias}``, optional
``imu/{t,acc,gyro}`` with ``calibration/{T_cam_imu,imu_time_offset_us}``.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..events import P_DTYPE, T_DTYPE, X_DTYPE, Events
from ..imu import ImuCalibration, ImuSamples
from .files import commit, temp_sibling
from .h5_events import H5_ERRORS, H5ColumnsRecording, h5_guard, is_h5_with, open_h5, read_h5, require
from .recording import GroundTruth

FORMAT = "event3r-stream/1"
_EVENT_FIELDS = {"x": X_DTYPE, "y": X_DTYPE, "t": T_DTYPE, "p": P_DTYPE}
_H5_CHUNK = 1 << 18


class ProjectH5Recording(H5ColumnsRecording):
    """Reader of the project format: seeks through ``ms_to_idx``, reads contiguous slices."""

    format = "project-h5"
    suffixes = (".h5", ".hdf5")

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._file = open_h5(self.path)
        with h5_guard(self):
            self._open()

    def _open(self) -> None:
        f = self._file
        if f.attrs.get("format") != FORMAT:
            raise InputError(self.path, f"root attribute format is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        require(f, self.path, "events/x", "events/y", "events/t", "events/p", "ms_to_idx", "calibration/K",
                "calibration/resolution")
        self._open_columns("events", "ms_to_idx", ms_base=int(f["ms_to_idx"].attrs.get("t_offset_us", 0)))

        def calibration() -> Camera:
            w, h = (int(v) for v in f["calibration/resolution"][()])
            dist = f["calibration/dist"][()] if "calibration/dist" in f else np.zeros(5)
            model = f["calibration"].attrs.get("model", "radtan")
            return Camera(f["calibration/K"][()], w, h, dist, str(model))

        self.camera = read_h5(self.path, "/calibration", calibration)
        if "calibration/rectify_map" in f:
            self.rectify_map = read_h5(self.path, "/calibration/rectify_map", lambda: f["calibration/rectify_map"][()])
        self.camera_guessed = bool(f["calibration"].attrs.get("guessed", False))
        self.groundtruth = read_h5(self.path, "/groundtruth", self._groundtruth)
        self.imu_calibration = read_h5(self.path, "/calibration", self._imu_calibration)
        self._imu: ImuSamples | None = None

    def _imu_calibration(self) -> ImuCalibration:
        f = self._file
        T = f["calibration/T_cam_imu"][()] if "calibration/T_cam_imu" in f else np.eye(4)
        if np.shape(T) != (4, 4) or not np.isfinite(T).all():
            raise InputError(self.path, f"T_cam_imu has shape {np.shape(T)} or is not finite, expected a (4, 4) matrix",
                             "/calibration/T_cam_imu")
        offset = int(f["calibration/imu_time_offset_us"][()]) if "calibration/imu_time_offset_us" in f else 0
        return ImuCalibration(T, offset)

    def imu_raw(self) -> ImuSamples | None:
        if self._imu is None and "imu" in self._file:
            require(self._file, self.path, "imu/t", "imu/acc", "imu/gyro")
            g = self._file["imu"]
            cols = read_h5(self.path, "/imu", lambda: (g["t"][()], g["acc"][()], g["gyro"][()]))
            self._imu = ImuSamples.checked(*cols, source=str(self.path), place=lambda i: f"/imu sample {i}")
        return self._imu

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if not is_h5_with(path):
            return False
        try:
            with h5py.File(path, "r") as f:
                return f.attrs.get("format") == FORMAT
        except H5_ERRORS:
            return False

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def _read(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return read_h5(self.path, f"events {a}..{b}", lambda: [d[a:b] for d in self._cols])

    def _groundtruth(self) -> GroundTruth:
        f = self._file
        gt = GroundTruth()
        if "groundtruth/poses" in f:
            poses = f["groundtruth/poses"][()]
            if poses.ndim != 2 or poses.shape[1] != 8:
                raise InputError(self.path, f"poses have shape {poses.shape}, expected (N, 8) TUM rows",
                                 "/groundtruth/poses")
            gt.poses = poses
        if "groundtruth/depth" in f and "groundtruth/depth_t" in f:
            gt.depth_t = f["groundtruth/depth_t"][()]
            depth = f["groundtruth/depth"]
            gt.load_depth = lambda i: read_h5(self.path, f"/groundtruth/depth[{i}]", lambda: depth[i])
        if "groundtruth/imu_bias" in f:
            bias = f["groundtruth/imu_bias"][()]
            if bias.ndim != 2 or bias.shape[1] != 6:
                raise InputError(self.path, f"imu_bias has shape {bias.shape}, expected (N, 6)", "/groundtruth/imu_bias")
            gt.imu_bias = bias
        return gt


class ProjectH5Writer:
    """Streams events (and ground truth) into a project HDF5 file, atomically.

    Use as a context manager: the file appears at ``path`` only when the writer closes. On
    Ctrl-C the events written so far are finalized into a valid file; on any other error the
    temporary file is removed.
    """

    def __init__(self, path: str | Path, camera: Camera, compression: str | None = None,
                 rectify_map: np.ndarray | None = None, camera_guessed: bool = False):
        """``rectify_map`` (H, W, 2): per-pixel rectified coordinates to keep with the calibration;
        ``camera_guessed`` marks a calibration that is a placeholder (the input had none)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.camera = camera
        self._tmp = temp_sibling(self.path)
        self._file = h5py.File(self._tmp, "w")
        self._file.attrs["format"] = FORMAT
        g = self._file.create_group("events")
        for name, dtype in _EVENT_FIELDS.items():
            g.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(_H5_CHUNK,),
                             compression=compression)
        cal = self._file.create_group("calibration")
        cal.attrs["model"] = camera.model
        cal.attrs["guessed"] = bool(camera_guessed)
        if rectify_map is not None:
            cal["rectify_map"] = np.asarray(rectify_map, dtype=np.float32)
        cal["K"] = camera.K
        cal["dist"] = camera.dist
        cal["resolution"] = np.array([camera.width, camera.height], dtype=np.int64)
        self._n = 0
        self._last_t: int | None = None
        self._t_offset: int | None = None
        self._ms: list[np.ndarray] = []
        self._next_ms = 0
        self._depth_n = 0

    def append(self, events: Events) -> None:
        """Add a time-ordered chunk that continues the previous ones."""
        if events.sensor_size != self.camera_size:
            raise InputError(self.path, f"events from a {events.width}x{events.height} sensor, file is "
                             f"{self.camera.width}x{self.camera.height}")
        n = len(events)
        if n == 0:
            return
        if self._last_t is not None and int(events.t[0]) < self._last_t:
            raise InputError(self.path, f"chunk starts at t={int(events.t[0])} us before the previous "
                             f"chunk's end t={self._last_t} us")
        if self._t_offset is None:
            self._t_offset = (int(events.t[0]) // 1000) * 1000
        g = self._file["events"]
        for name in "xytp":
            d = g[name]
            d.resize((self._n + n,))
            d[self._n :] = getattr(events, name)
        last_ms = (int(events.t[-1]) - self._t_offset) // 1000
        if last_ms >= self._next_ms:
            bounds = self._t_offset + 1000 * np.arange(self._next_ms, last_ms + 1, dtype=np.int64)
            self._ms.append(self._n + np.searchsorted(events.t, bounds, side="left").astype(np.uint64))
            self._next_ms = last_ms + 1
        self._n += n
        self._last_t = int(events.t[-1])

    @property
    def camera_size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def set_poses(self, poses: np.ndarray) -> None:
        """Ground-truth trajectory as ``(N, 8)`` TUM rows (seconds)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 8:
            raise ValueError(f"poses must be (N, 8) TUM rows, got {poses.shape}")
        self._file.require_group("groundtruth")["poses"] = poses

    def set_imu(self, samples: ImuSamples, calibration: ImuCalibration | None = None,
                bias: np.ndarray | None = None) -> None:
        """IMU samples (stamps as the sensor gave them), their calibration, and the true biases
        ``(N, 6)`` per sample when known (the simulator)."""
        g = self._file.require_group("imu")
        for name in ("t", "acc", "gyro"):
            if name in g:
                del g[name]
        g["t"] = samples.t.astype(np.int64)
        g["acc"] = samples.acc.astype(np.float32)
        g["gyro"] = samples.gyro.astype(np.float32)
        calibration = calibration or ImuCalibration()
        cal = self._file["calibration"]
        for name, value in (("T_cam_imu", calibration.T_cam_imu), ("imu_time_offset_us", np.int64(calibration.time_offset_us))):
            if name in cal:
                del cal[name]
            cal[name] = value
        if bias is not None:
            bias = np.asarray(bias, dtype=np.float64)
            if bias.shape != (len(samples), 6):
                raise ValueError(f"imu_bias must be ({len(samples)}, 6), got {bias.shape}")
            gt = self._file.require_group("groundtruth")
            if "imu_bias" in gt:
                del gt["imu_bias"]
            gt["imu_bias"] = bias

    def add_depth(self, t_s: float, depth: np.ndarray) -> None:
        """Append one ground-truth depth map ``(H, W)`` (metres) at time ``t_s`` seconds."""
        g = self._file.require_group("groundtruth")
        h, w = depth.shape
        if "depth" not in g:
            g.create_dataset("depth", shape=(0, h, w), maxshape=(None, h, w), dtype=np.float32,
                             chunks=(1, h, w), compression="gzip", compression_opts=1, shuffle=True)
            g.create_dataset("depth_t", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(4096,))
        g["depth"].resize((self._depth_n + 1, h, w))
        g["depth"][self._depth_n] = depth
        g["depth_t"].resize((self._depth_n + 1,))
        g["depth_t"][self._depth_n] = t_s
        self._depth_n += 1

    def close(self) -> Path:
        """Finish the index, close and move the file into place."""
        ms = np.concatenate(self._ms + [np.array([self._n], dtype=np.uint64)])
        d = self._file.create_dataset("ms_to_idx", data=ms.astype(np.uint64))
        d.attrs["t_offset_us"] = self._t_offset or 0
        self._file.close()
        commit(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the partial file."""
        if self._file.id.valid:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "ProjectH5Writer":
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: object) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
        else:
            self.abort()


def write_project_h5(
    path: str | Path,
    events: Events,
    camera: Camera,
    poses: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    depth_t: np.ndarray | None = None,
    imu: ImuSamples | None = None,
    imu_calibration: ImuCalibration | None = None,
) -> Path:
    """Write a whole recording held in memory (tests, small simulations)."""
    with ProjectH5Writer(path, camera) as w:
        w.append(events)
        if imu is not None:
            w.set_imu(imu, imu_calibration)
        if poses is not None:
            w.set_poses(poses)
        if depth is not None:
            for t_s, d in zip(depth_t, depth):
                w.add_depth(float(t_s), d)
    return Path(path)
