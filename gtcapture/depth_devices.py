"""Depth devices the recorder captures from, each named by a DEVICE spec on the command line.

- ``realsense`` or ``realsense:SERIAL`` — an Intel RealSense camera through pyrealsense2 (the
  `realsense` extra): the depth stream (Z16) at 30 Hz in the device's default resolution;
  device time = the frame's timestamp (ms → s); intrinsics from the stream profile.
- ``k4a`` or ``k4a:INDEX`` / ``k4a:INDEX:MODE`` — an Azure Kinect / Orbbec Femto through pyk4a (the
  `k4a` extra; it needs the Azure Kinect Sensor SDK), depth mode NFOV_UNBINNED unless MODE names
  another (gtcapture.k4a_recording.DEPTH_MODES); device time = the depth image's device
  timestamp (µs → s); intrinsics from the device's factory calibration.
- ``replay:STREAM_DIR`` — a layout DepthStream (e.g. a simulated trial's kinect/cam0) played back
  in real time at its recorded device-time spacing, as a camera would deliver it: for rehearsing a
  studio day and for testing the recorder without hardware.

A device is opened by `open_device` and then `start`ed; `read(timeout_s)` blocks for the next
frame and returns (depth_mm (H, W) uint16, t_device_s) or None on a timeout; `finished` is true
once a device can deliver no more frames (the end of a replay); `period_s` is its frame period
on the device clock (the recorder counts frames the device itself lost from it).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Protocol

import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_formats import metres_to_mm
from gtcapture.errors import InputError
from gtcapture.k4a_recording import DEPTH_MODES
from gtcapture.layout import DepthStream, Session

RATE_HZ = 30


class DepthDevice(Protocol):
    spec: str
    intrinsics: CameraIntrinsics
    period_s: float
    finished: bool

    def start(self) -> None: ...

    def read(self, timeout_s: float) -> tuple[np.ndarray, float] | None: ...

    def stop(self) -> None: ...


def _missing(package: str, extra: str, device: str) -> InputError:
    return InputError(f"{device} needs the {package} package, which is not installed: "
                      f"pip install 'gtcapture[{extra}]' (or pip install {package})")


class RealSenseDevice:
    """An Intel RealSense depth camera (pyrealsense2)."""

    def __init__(self, spec: str, serial: str | None):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise _missing("pyrealsense2", "realsense", f"camera {spec!r}") from None
        self.spec, self._rs, self.finished, self.period_s = spec, rs, False, 1.0 / RATE_HZ
        self._pipe = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, rs.format.z16, RATE_HZ)
        try:
            profile = config.resolve(rs.pipeline_wrapper(self._pipe))
        except RuntimeError as e:
            raise InputError(f"no RealSense depth camera for {spec!r} ({e})") from None
        self._config = config
        p = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self._scale_m = profile.get_device().first_depth_sensor().get_depth_scale()
        self.intrinsics = CameraIntrinsics(p.width, p.height, p.fx, p.fy, p.ppx, p.ppy,
                                           distortion=tuple(float(c) for c in p.coeffs[:5]), model="realsense")

    def start(self) -> None:
        self._pipe.start(self._config)

    def read(self, timeout_s: float) -> tuple[np.ndarray, float] | None:
        ok, frames = self._pipe.try_wait_for_frames(int(timeout_s * 1000))
        if not ok:
            return None
        depth = frames.get_depth_frame()
        raw = np.asanyarray(depth.get_data())
        depth_mm = raw.copy() if self._scale_m == 0.001 else metres_to_mm(np.where(raw > 0, raw * self._scale_m, 0.0))
        return depth_mm, depth.get_timestamp() / 1000.0

    def stop(self) -> None:
        self._pipe.stop()


class AzureKinectDevice:
    """An Azure Kinect / Orbbec Femto (pyk4a), depth only."""

    def __init__(self, spec: str, index: int, mode: str):
        try:
            import pyk4a
        except ImportError:
            raise _missing("pyk4a", "k4a", f"camera {spec!r}") from None
        if mode not in DEPTH_MODES:
            raise InputError(f"{spec!r}: depth mode {mode!r}; known: {sorted(DEPTH_MODES)}")
        self.spec, self._pyk4a, self.finished, self.period_s = spec, pyk4a, False, 1.0 / RATE_HZ
        self._k4a = pyk4a.PyK4A(pyk4a.Config(color_resolution=pyk4a.ColorResolution.OFF,
                                             depth_mode=getattr(pyk4a.DepthMode, mode), camera_fps=pyk4a.FPS.FPS_30,
                                             synchronized_images_only=False), device_id=index)
        self._k4a.start()
        K = self._k4a.calibration.get_camera_matrix(pyk4a.CalibrationType.DEPTH)
        d = self._k4a.calibration.get_distortion_coefficients(pyk4a.CalibrationType.DEPTH)
        w, h = DEPTH_MODES[mode][2]
        self.intrinsics = CameraIntrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                           distortion=tuple(float(v) for v in d), model="azure-kinect")

    def start(self) -> None:
        pass  # the cameras run from open (the factory calibration is read from the running device)

    def read(self, timeout_s: float) -> tuple[np.ndarray, float] | None:
        try:
            capture = self._k4a.get_capture(timeout=int(timeout_s * 1000))
        except self._pyk4a.K4ATimeoutException:
            return None
        if capture.depth is None:
            return None
        return capture.depth.copy(), capture.depth_timestamp_usec * 1e-6

    def stop(self) -> None:
        self._k4a.stop()


class ReplayDevice:
    """A layout DepthStream played back at its recorded device-time spacing."""

    def __init__(self, spec: str, path: str):
        self.spec, self.finished = spec, False
        stream_dir = Path(path).resolve()
        session_dir = next((up for up in stream_dir.parents if (up / "session.json").is_file()), None)
        if session_dir is None:
            raise InputError("replay: the stream is not inside a session (no session.json above it)", source=path)
        self.intrinsics = Session.open(session_dir).intrinsics(stream_dir.name)
        self._stream = DepthStream(stream_dir, self.intrinsics)
        self._table = self._stream.validate()
        if len(self._table) < 2:
            raise InputError("the stream to replay needs at least two frames", source=path)
        self.period_s = float(np.median(np.diff(self._table.t_device_s)))
        self._next = 0
        self._t0 = 0.0

    def start(self) -> None:
        self._t0 = time.monotonic()

    def read(self, timeout_s: float) -> tuple[np.ndarray, float] | None:
        if self._next >= len(self._table):
            self.finished = True
            return None
        t_dev = self._table.t_device_s
        due = self._t0 + (t_dev[self._next] - t_dev[0])
        wait = due - time.monotonic()
        if wait > timeout_s:
            time.sleep(timeout_s)
            return None
        if wait > 0:
            time.sleep(wait)
        i = self._next
        self._next += 1
        return self._stream.read_frame(int(self._table.frame[i])), float(t_dev[i])

    def stop(self) -> None:
        pass


def open_device(spec: str) -> DepthDevice:
    """The device a DEVICE spec names (see the module docstring); InputError for an unknown kind
    or a missing driver package."""
    kind, _, rest = spec.partition(":")
    if kind == "realsense":
        return RealSenseDevice(spec, rest or None)
    if kind == "k4a":
        index, _, mode = rest.partition(":")
        if index and not index.isdigit():
            raise InputError(f"k4a device index must be a number, got {spec!r}")
        return AzureKinectDevice(spec, int(index or 0), mode or "NFOV_UNBINNED")
    if kind == "replay" and rest:
        return ReplayDevice(spec, rest)
    raise InputError(f"unknown device {spec!r}: expected realsense[:SERIAL], k4a[:INDEX[:MODE]] or replay:STREAM_DIR")
