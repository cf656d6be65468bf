"""Azure Kinect / Orbbec Femto recordings (.mkv from k4arecorder): the depth track, read directly.

No SDK is needed: the Matroska container is read by gtcapture.matroska.  The layout of a
recording, from the Azure Kinect Sensor SDK (src/record/sdk/record.cpp, src/record/internal/
matroska_write.cpp and matroska_read.cpp):
- the depth track is named "DEPTH" (or the track whose UID the tag K4A_DEPTH_TRACK holds), codec
  V_MS/VFW/FOURCC whose BITMAPINFOHEADER has FOURCC "b16g": 16-bit samples, **big-endian**, in mm;
- a block's timestamp is the frame's device timestamp minus the tag K4A_START_OFFSET_NS, in ticks
  of the segment's TimestampScale (k4arecorder uses 1 µs);
- the tag K4A_DEPTH_MODE names the depth mode (NFOV_UNBINNED, NFOV_2X2BINNED, WFOV_2X2BINNED,
  WFOV_UNBINNED); the attachment "calibration.json" is the device's factory calibration;
- the segment's DateUTC is the host's wall clock when recording started (whole seconds).

The depth camera ("CALIBRATION_CameraLocationD0") is calibrated on its 1024×1024 sensor with
unitized parameters (cx, cy, fx, fy divided by the sensor size, origin at the top-left pixel's
corner).  Each depth mode bins and crops that sensor; the SDK's
transformation_get_mode_specific_depth_camera_calibration (src/transformation/
mode_specific_calibration.c) scales by the binned resolution, subtracts the crop offset and
moves the origin to the top-left pixel's centre (−0.5 px): `DEPTH_MODES` holds its table.
The distortion model is Brown–Conrady with six radial terms: OpenCV's rational model
(k1, k2, p1, p2, k3, k4, k5, k6).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from gtcapture import matroska
from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_recording import DepthRecording, check_times
from gtcapture.errors import FormatError

# depth mode → (binned calibration resolution, crop offset, output resolution), pixels
DEPTH_MODES = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
}
DEPTH_FOURCC = b"b16g"
_BITMAPINFOHEADER = struct.Struct("<IiiHH4s")
_BROWN_CONRADY = "CALIBRATION_LensDistortionModelBrownConrady"


def depth_intrinsics(calibration: dict, depth_mode: str, *, source: str = "calibration.json") -> CameraIntrinsics:
    """The depth camera's pixel intrinsics in `depth_mode` from a device's calibration.json.

    ModelParameters order (k4atypes.h): cx, cy, fx, fy, k1…k6, codx, cody, p2, p1.
    """
    if depth_mode not in DEPTH_MODES:
        raise FormatError(f"depth mode {depth_mode!r} has no depth image; expected one of {sorted(DEPTH_MODES)}",
                          source=source)
    try:
        cameras = calibration["CalibrationInformation"]["Cameras"]
        cam = next(c for c in cameras if c.get("Location") == "CALIBRATION_CameraLocationD0")
        model = cam["Intrinsics"]["ModelType"]
        p = [float(v) for v in cam["Intrinsics"]["ModelParameters"]]
        sensor = (int(cam["SensorWidth"]), int(cam["SensorHeight"]))
    except (KeyError, TypeError, ValueError, StopIteration) as e:
        raise FormatError(f"not an Azure Kinect calibration: no depth camera (CALIBRATION_CameraLocationD0) "
                          f"with Intrinsics, SensorWidth and SensorHeight ({type(e).__name__}: {e})",
                          source=source) from None
    if model != _BROWN_CONRADY or len(p) < 14:
        raise FormatError(f"depth intrinsics must be {_BROWN_CONRADY} with 14 parameters, got {model} with "
                          f"{len(p)}", source=source)
    if sensor != (1024, 1024):
        raise FormatError(f"depth sensor calibrated at {sensor[0]}×{sensor[1]}, expected 1024×1024", source=source)
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, _codx, _cody, p2, p1 = p[:14]
    (bw, bh), (ox, oy), (w, h) = DEPTH_MODES[depth_mode]
    return CameraIntrinsics(width=w, height=h, fx=fx * bw, fy=fy * bh, cx=cx * bw - ox - 0.5, cy=cy * bh - oy - 0.5,
                            distortion=(k1, k2, p1, p2, k3, k4, k5, k6), depth_scale_m=0.001, model="azure-kinect")


def _depth_track(mf: matroska.MatroskaFile) -> matroska.Track:
    uid = mf.tag("K4A_DEPTH_TRACK")
    track = next((t for t in mf.tracks if uid is not None and str(t.uid) == uid), None) or \
        next((t for t in mf.tracks if t.name == "DEPTH"), None)
    if track is None:
        raise FormatError(f"no depth track (tracks: {[t.name for t in mf.tracks]}); recorded with depth off?",
                          source=str(mf.path))
    if track.codec_id != "V_MS/VFW/FOURCC" or len(track.codec_private) < _BITMAPINFOHEADER.size:
        raise FormatError(f"depth track codec is {track.codec_id!r}, expected V_MS/VFW/FOURCC", source=str(mf.path))
    _, _, _, _, bits, fourcc = _BITMAPINFOHEADER.unpack_from(track.codec_private)
    if fourcc != DEPTH_FOURCC or bits != 16:
        raise FormatError(f"depth track is {fourcc!r} with {bits} bits, expected b16g (16-bit big-endian)",
                          source=str(mf.path))
    return track


def read_k4a_recording(path: str | Path) -> DepthRecording:
    """Open the depth stream of an Azure Kinect recording (see the module docstring).

    t_device_s: block time + K4A_START_OFFSET_NS.  t_host_s: the segment's DateUTC (host wall
    clock at the start, Unix seconds) plus the device time elapsed since the first frame; without a
    DateUTC, the device time.  Raises FormatError naming the file (and the frame) for a recording
    that is not a k4a depth recording, is truncated, or has a frame of the wrong size.
    """
    mf = matroska.scan(path)
    path = mf.path
    track = _depth_track(mf)
    if mf.truncated_at is not None:
        n_ok = sum(b.track == track.number for b in mf.blocks)
        raise FormatError(f"truncated at byte {mf.truncated_at}: depth frame {n_ok} is incomplete "
                          f"(frames 0–{n_ok - 1} are whole; was the recorder stopped cleanly?)", source=str(path))
    mode = mf.tag("K4A_DEPTH_MODE")
    if mode is None:
        raise FormatError("no K4A_DEPTH_MODE tag: not a k4arecorder recording", source=str(path))
    if "calibration.json" not in mf.attachments:
        raise FormatError("no calibration.json attachment (the device calibration)", source=str(path))
    try:
        calibration = json.loads(mf.attachments["calibration.json"])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"calibration.json attachment is not JSON ({e})", source=str(path)) from None
    intrinsics = depth_intrinsics(calibration, mode, source=f"{path}:calibration.json")
    if (track.pixel_width, track.pixel_height) != (intrinsics.width, intrinsics.height):
        raise FormatError(f"depth track is {track.pixel_width}×{track.pixel_height}, mode {mode} is "
                          f"{intrinsics.width}×{intrinsics.height}", source=str(path))
    blocks = [b for b in mf.blocks if b.track == track.number]
    if not blocks:
        raise FormatError("the depth track has no frames", source=str(path))
    try:
        offset_ns = int(mf.tag("K4A_START_OFFSET_NS") or 0)
    except ValueError:
        raise FormatError(f"K4A_START_OFFSET_NS is not an integer: {mf.tag('K4A_START_OFFSET_NS')!r}",
                          source=str(path)) from None
    ticks = np.array([b.timestamp for b in blocks], dtype=np.int64)
    t_device_s = (ticks * mf.timestamp_scale_ns + offset_ns) / 1e9
    if mf.date_utc is not None:
        t_host_s = mf.date_utc.timestamp() + (t_device_s - t_device_s[0])
        host_clock = "recording start (segment DateUTC) + device time elapsed"
    else:
        t_host_s = t_device_s.copy()
        host_clock = "device clock (the recording has no DateUTC)"
    check_times(path, t_device_s, t_host_s)
    n_bytes = intrinsics.width * intrinsics.height * 2

    def frames():
        for i, block in enumerate(blocks):
            payload = mf.payload(block)
            if len(payload) != n_bytes:
                raise FormatError(f"depth frame {i} has {len(payload)} bytes, expected {n_bytes} "
                                  f"({intrinsics.width}×{intrinsics.height} × 2)", source=str(path))
            yield np.frombuffer(payload, dtype=">u2").reshape(intrinsics.height, intrinsics.width).astype(np.uint16)

    return DepthRecording(path, "k4a-mkv", intrinsics, t_device_s, t_host_s, host_clock, frames)
