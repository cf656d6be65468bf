"""Readers for real depth recordings, converted to the layout's camera model (uint16 mm + intrinsics).

Formats (facts from each dataset's documentation, see ../shared/data/README.md):
- ``tum``: TUM RGB-D 16-bit PNG, metres = value / 5000; intrinsics "ROS default"
  fx = fy = 525, cx = 319.5, cy = 239.5 (TUM RGB-D benchmark, file formats page).
- ``nyu``: NYU Depth v2 raw PGM, 640×480; the bytes are little-endian although PGM says
  big-endian; metres = 351.3 / (1092.5 − raw), raw 2047 = no reading.  Intrinsics from the NYU
  toolbox ``camera_params.m``: fx = 582.62, fy = 582.69, cx = 313.04, cy = 238.44.
- ``sun``: SUN3D PNG whose 16-bit values are rotated by 3 bits:
  mm = ((v >> 3) | (v << 13)) & 0xFFFF.  SUN3D ships intrinsics per sequence; without them we
  use the OpenNI Kinect default fx = fy = 570.3, cx = 320, cy = 240.
- ``pcl-tiff``: PCL grabber TIFF, uint16 mm; intrinsics from the sibling ``pclzf/<stem>.xml``
  when present, else fx = fy = 525, cx = 320, cy = 240.
- ``gtcapture``: the layout's own 16-bit PNG in mm.

These are single frames without trustworthy times.  The cameras' own recordings, which carry
their calibration and each frame's timestamps, have readers of their own returning a
gtcapture.depth_recording.DepthRecording: k4a_recording (.mkv), realsense_bag (.bag),
kinect_v2_dump (PNG directory + timestamps.txt).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import FormatError, InputError
from gtcapture.layout import DepthStream, read_depth_png

FORMATS = ("tum", "nyu", "sun", "pcl-tiff", "gtcapture")
_MAX_MM = np.iinfo(np.uint16).max

_DEFAULT_INTRINSICS = {
    "tum": CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5),
    "nyu": CameraIntrinsics(640, 480, 582.62448167737955, 582.69103270988637, 313.04475870804731, 238.44389626620386),
    "sun": CameraIntrinsics(640, 480, 570.3422, 570.3422, 320.0, 240.0),
    "pcl-tiff": CameraIntrinsics(640, 480, 525.0, 525.0, 320.0, 240.0),
}


@dataclass(frozen=True)
class DepthImage:
    """depth_mm : (H, W) uint16 millimetres, 0 = no reading; intrinsics in the layout's model."""

    depth_mm: np.ndarray
    intrinsics: CameraIntrinsics | None
    source_format: str


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres (NaN/≤0 = no reading) → uint16 mm, 0 where invalid or beyond 65.535 m."""
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
    mm[(mm <= 0) | (mm > _MAX_MM)] = 0
    return mm.astype(np.uint16)


def guess_format(path: Path) -> str:
    """Format from the file name: .pgm → nyu, .tif(f) → pcl-tiff, PNG named *tum*/*sun* → those, else gtcapture."""
    name = path.name.lower()
    if name.endswith(".pgm"):
        return "nyu"
    if name.endswith((".tif", ".tiff")):
        return "pcl-tiff"
    for fmt in ("tum", "sun"):
        if fmt in name:
            return fmt
    return "gtcapture"


def _read_uint16_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError("not a readable image", source=str(path))
    if img.dtype != np.uint16 or img.ndim != 2:
        raise FormatError(f"expected a single-channel 16-bit depth image, got {img.dtype} {img.shape}", source=str(path))
    return img


def _read_nyu_pgm(path: Path) -> np.ndarray:
    data = path.read_bytes()
    m = re.match(rb"P5\s+(\d+)\s+(\d+)\s+(\d+)\s", data)
    if not m:
        raise FormatError("not a binary PGM (P5) header", source=str(path))
    width, height, maxval = (int(g) for g in m.groups())
    if maxval < 256:
        raise FormatError(f"expected a 16-bit PGM (maxval > 255), got maxval {maxval}", source=str(path))
    body = data[m.end():]
    if len(body) < width * height * 2:
        raise FormatError(f"truncated: {len(body)} bytes of pixel data, expected {width * height * 2}",
                          source=str(path))
    # NYU's raw dumps are little-endian despite PGM's big-endian rule (data README).
    return np.frombuffer(body, dtype="<u2", count=width * height).reshape(height, width)


def _pcl_intrinsics(path: Path) -> CameraIntrinsics:
    stem = path.name.removesuffix("_depth.tiff").removesuffix("_depth.tif")
    xml_path = path.parent.parent / "pclzf" / f"{stem}.xml"
    if not xml_path.is_file():
        return _DEFAULT_INTRINSICS["pcl-tiff"]
    # PCL writes two top-level elements (<rgb>, <depth>): wrap them so the XML is well formed.
    text = re.sub(r"<\?xml[^>]*\?>", "", xml_path.read_text(encoding="utf-8"))
    try:
        depth = ET.fromstring(f"<grabber>{text}</grabber>").find("depth")
    except ET.ParseError as e:
        raise FormatError(f"bad intrinsics XML ({e})", source=str(xml_path)) from e
    if depth is None:
        raise FormatError("no <depth> element", source=str(xml_path))
    tags = ("focal_length_x", "focal_length_y", "principal_point_x", "principal_point_y")
    missing = [tag for tag in tags if depth.findtext(tag) is None]
    if missing:
        raise FormatError(f"<depth> lacks {missing}", source=str(xml_path))
    return CameraIntrinsics(640, 480, *(float(depth.findtext(tag)) for tag in tags))


def read_depth(path: str | Path, fmt: str | None = None, *, intrinsics: CameraIntrinsics | None = None) -> DepthImage:
    """Read a real depth frame and convert it to uint16 mm with the layout's intrinsics.

    fmt : one of FORMATS, or None to guess from the file name.  intrinsics overrides the
    dataset default (e.g. a SUN3D sequence's own intrinsics.txt).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("missing depth file", source=str(path))
    fmt = fmt or guess_format(path)
    if fmt not in FORMATS:
        raise InputError(f"unknown depth format {fmt!r}; known: {FORMATS}", source=str(path))
    if fmt == "tum":
        depth_mm = metres_to_mm(_read_uint16_image(path) / 5000.0)
    elif fmt == "nyu":
        raw = _read_nyu_pgm(path).astype(np.float64)
        with np.errstate(divide="ignore"):
            depth_m = np.where(raw < 2047, 351.3 / (1092.5 - raw), 0.0)
        depth_mm = metres_to_mm(depth_m)
    elif fmt == "sun":
        v = _read_uint16_image(path).astype(np.uint32)
        depth_mm = (((v >> 3) | (v << 13)) & 0xFFFF).astype(np.uint16)
    elif fmt == "pcl-tiff":
        depth_mm = _read_uint16_image(path)
    else:
        depth_mm = read_depth_png(path)
    if intrinsics is None:
        intrinsics = _pcl_intrinsics(path) if fmt == "pcl-tiff" else _DEFAULT_INTRINSICS.get(fmt)
    if intrinsics is not None and depth_mm.shape != (intrinsics.height, intrinsics.width):
        raise FormatError(f"image is {depth_mm.shape[1]}×{depth_mm.shape[0]}, {fmt} camera is "
                          f"{intrinsics.width}×{intrinsics.height}", source=str(path))
    return DepthImage(depth_mm, intrinsics, fmt)


def import_frames(paths: list[Path], stream: DepthStream, fmt: str | None = None, *, rate_hz: float = 30.0) -> int:
    """Convert real depth frames into a layout DepthStream (frames numbered 0…, t = index / rate).

    Real files carry no timestamps we can trust, so device and host times are the nominal
    frame times.  Returns the number of frames written.
    """
    for i, p in enumerate(paths):
        img = read_depth(p, fmt, intrinsics=stream.intrinsics)
        stream.write_frame(i, img.depth_mm, i / rate_hz, i / rate_hz)
    stream.close()
    return len(paths)
