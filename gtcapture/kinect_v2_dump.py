"""Kinect v2 depth dumps: a directory of 512×424 16-bit PNG frames (millimetres) with a timestamp list.

This is how libfreenect2 and Kinect SDK 2.0 captures are commonly exported (one PNG per depth
frame, the frame's device timestamp written beside it).  The directory holds:

- ``timestamps.txt``: one line per frame, in time order, ``<png name> <device timestamp> [<host time s>]``,
  whitespace-separated; ``#`` starts a comment.  A comment line ``# device_clock: <clock>`` names
  the device timestamp's unit:
  ``libfreenect2`` (the default) — `Frame::timestamp`, ticks of 0.1 ms (libfreenect2
  frame_listener.hpp: "Unit: roughly or exactly 0.1 millisecond");
  ``kinect-sdk`` — `DepthFrame.RelativeTime`, a TimeSpan in 100 ns ticks;
  ``s`` — seconds.
  Without the host column, host times are the device times (said in `host_clock`).
- the device's intrinsics, when present: ``ir_camera_params.json`` with libfreenect2's
  `Freenect2Device::IrCameraParams` fields (fx, fy, cx, cy, k1, k2, k3, p1, p2: the factory
  calibration read from the device), or ``calib_ir.yaml`` as iai_kinect2's calibration writes it
  (OpenCV FileStorage: cameraMatrix, distortionCoefficients k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_recording import DepthRecording, check_times
from gtcapture.errors import FormatError, InputError

WIDTH, HEIGHT = 512, 424
TIMESTAMPS = "timestamps.txt"
DEVICE_CLOCKS_S = {"libfreenect2": 1e-4, "kinect-sdk": 1e-7, "s": 1.0}


def ir_intrinsics(directory: Path) -> CameraIntrinsics | None:
    """The depth (IR) camera's intrinsics from ir_camera_params.json or calib_ir.yaml, else None."""
    params = directory / "ir_camera_params.json"
    if params.is_file():
        try:
            p = json.loads(params.read_text(encoding="utf-8"))
            k1, k2, k3, p1, p2 = (float(p[k]) for k in ("k1", "k2", "k3", "p1", "p2"))
            return CameraIntrinsics(WIDTH, HEIGHT, float(p["fx"]), float(p["fy"]), float(p["cx"]), float(p["cy"]),
                                    distortion=(k1, k2, p1, p2, k3), model="kinect-v2")
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise FormatError(f"expected libfreenect2 IrCameraParams fx, fy, cx, cy, k1, k2, k3, p1, p2 "
                              f"({type(e).__name__}: {e})", source=str(params)) from None
    yaml = directory / "calib_ir.yaml"
    if yaml.is_file():
        fs = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_READ)
        K = fs.getNode("cameraMatrix").mat()
        D = fs.getNode("distortionCoefficients").mat()
        fs.release()
        if K is None or K.shape != (3, 3) or D is None or D.size != 5:
            raise FormatError("expected cameraMatrix (3×3) and distortionCoefficients (5)", source=str(yaml))
        return CameraIntrinsics(WIDTH, HEIGHT, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                distortion=tuple(float(v) for v in D.ravel()), model="kinect-v2")
    return None


def _read_timestamps(path: Path) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    clock = "libfreenect2"
    names, t_device, t_host = [], [], []
    for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.strip()
        if text.startswith("#"):
            key, _, value = text[1:].partition(":")
            if key.strip() == "device_clock":
                clock = value.strip()
                if clock not in DEVICE_CLOCKS_S:
                    raise FormatError(f"device_clock {clock!r}; known: {sorted(DEVICE_CLOCKS_S)}", source=str(path),
                                      line=line_no)
            continue
        if not text:
            continue
        cells = text.split()
        try:
            if len(cells) not in (2, 3):
                raise ValueError(f"{len(cells)} columns")
            t_device.append(float(cells[1]))
            t_host.append(float(cells[2]) if len(cells) == 3 else None)
        except ValueError as e:
            raise FormatError(f"expected '<png name> <device timestamp> [<host time s>]' ({e})", source=str(path),
                              line=line_no) from None
        names.append(cells[0])
    if not names:
        raise FormatError("no frames listed", source=str(path))
    has_host = [t is not None for t in t_host]
    if any(has_host) and not all(has_host):
        raise FormatError("host times on some lines only: give them for every frame or none", source=str(path))
    host = np.array(t_host, dtype=np.float64) if all(has_host) else None
    return names, np.array(t_device) * DEVICE_CLOCKS_S[clock], host


def read_kinect_v2_dump(directory: str | Path) -> DepthRecording:
    """Open a Kinect v2 dump directory (see the module docstring).  Raises InputError for a missing
    directory or timestamp list and FormatError naming the file (and frame) for a bad line, a
    missing frame or a frame that is not 512×424 uint16."""
    directory = Path(directory)
    listing = directory / TIMESTAMPS
    if not listing.is_file():
        raise InputError(f"a Kinect v2 dump is a directory with {TIMESTAMPS}; none found", source=str(directory))
    names, t_device_s, t_host_s = _read_timestamps(listing)
    missing = [i for i, n in enumerate(names) if not (directory / n).is_file()]
    if missing:
        raise FormatError(f"frame {missing[0]}: {names[missing[0]]} is listed but missing "
                          f"({len(missing)} missing in all)", source=str(listing))
    host_clock = "host time column of timestamps.txt"
    if t_host_s is None:
        t_host_s, host_clock = t_device_s.copy(), "device clock (timestamps.txt has no host column)"
    check_times(listing, t_device_s, t_host_s)

    def frames():
        for i, name in enumerate(names):
            img = cv2.imread(str(directory / name), cv2.IMREAD_UNCHANGED)
            if img is None or img.dtype != np.uint16 or img.shape != (HEIGHT, WIDTH):
                got = "unreadable (truncated?)" if img is None else f"{img.dtype} {img.shape[1::-1]}"
                raise FormatError(f"frame {i}: expected a {WIDTH}×{HEIGHT} 16-bit depth PNG in mm, got {got}",
                                  source=str(directory / name))
            yield img

    return DepthRecording(directory, "kinect-v2", ir_intrinsics(directory), t_device_s, t_host_s, host_clock, frames)
