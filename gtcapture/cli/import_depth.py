"""`gtcapture import-depth`: drop real depth recordings into a session's layout, converted to
uint16 mm with their intrinsics.

Frame files (TUM, NYU, SUN3D, PCL tiff, 16-bit mm PNG) get the dataset's intrinsics and nominal
timestamps (index / rate).  The cameras' own recordings — an Azure Kinect .mkv, a RealSense .bag,
a Kinect v2 dump directory — bring their calibration and each frame's device and host time.

    gtcapture import-depth SESSION --camera cam0 --into background FILE...
    gtcapture import-depth SESSION --camera cam1 --into trial:walk-01 --format tum --rate 30 FILE...
    gtcapture import-depth SESSION --camera cam0 --into board board-cam0.mkv
    gtcapture import-depth SESSION --camera cam1 --into trial:walk-01 walk-01-cam1.bag
    gtcapture import-depth SESSION --camera cam1 --into trial:walk-01 kinect2-dump/

A SESSION that does not exist yet is created with the camera's intrinsics taken from the first
file; an existing one must already list the camera.  Nothing recorded is replaced: importing
into a stream that already has frames is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from gtcapture.depth_formats import FORMATS, import_frames, read_depth
from gtcapture.depth_recording import DepthRecording, import_recording
from gtcapture.errors import InputError
from gtcapture.k4a_recording import read_k4a_recording
from gtcapture.kinect_v2_dump import TIMESTAMPS, read_kinect_v2_dump
from gtcapture.layout import DepthStream, Session, recording_name
from gtcapture.realsense_bag import read_realsense_bag

# The cameras' own recording formats: one file or directory holds a whole timed stream.
RECORDING_READERS = {"k4a-mkv": read_k4a_recording, "realsense-bag": read_realsense_bag,
                     "kinect-v2": read_kinect_v2_dump}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-depth", help="convert real depth recordings (Azure Kinect .mkv, RealSense .bag, "
                       "Kinect v2 dumps, TUM, NYU, SUN3D, PCL) into a session")
    p.add_argument("session", type=Path, help="session directory (created if it does not exist)")
    p.add_argument("files", nargs="+", type=Path, help="depth frames in time order, or one recording "
                   "(.mkv, .bag, or a Kinect v2 dump directory)")
    p.add_argument("--camera", default="cam0", help="camera name (default cam0)")
    p.add_argument("--into", required=True, metavar="board|background|trial:ID",
                   help="the recording to write: the board recording, the background, or a trial's kinect stream")
    p.add_argument("--format", choices=(*RECORDING_READERS, *FORMATS), default=None,
                   help="source format (default: guessed: .mkv k4a-mkv, .bag realsense-bag, a directory with "
                   f"{TIMESTAMPS} kinect-v2, else from the frame file names)")
    p.add_argument("--rate", type=float, default=30.0, help="frame files only: frame rate for the nominal "
                   "timestamps, Hz (default 30)")
    p.set_defaults(func=run)


def recording_format(path: Path) -> str | None:
    """The recording format a path is named like (.mkv, .bag, a dump directory), or None."""
    if path.is_dir():
        return "kinect-v2" if (path / TIMESTAMPS).is_file() else None
    return {".mkv": "k4a-mkv", ".bag": "realsense-bag"}.get(path.suffix.lower())


def _open_stream(args: argparse.Namespace, intrinsics, source: Path, *, calibrated: bool = False) -> DepthStream:
    """The empty target stream; a new session takes `intrinsics`, an existing one keeps its own.
    calibrated: `intrinsics` are the device's own (a recording's calibration), so an existing
    session's camera must have the same ones (else it is another device)."""
    if (args.session / "session.json").is_file():
        session = Session.open(args.session)
        known = session.intrinsics(args.camera)
        if intrinsics is not None and (known.width, known.height) != (intrinsics.width, intrinsics.height):
            raise InputError(f"{args.camera} of {args.session} is {known.width}×{known.height}, the recording is "
                             f"{intrinsics.width}×{intrinsics.height}", source=str(source))
        if calibrated and intrinsics is not None and not np.allclose(
                [known.fx, known.fy, known.cx, known.cy], [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy],
                rtol=0, atol=0.01):
            raise InputError(f"the recording's calibration (fx {intrinsics.fx:.2f}, cx {intrinsics.cx:.2f}) is not "
                             f"{args.camera}'s in {args.session} (fx {known.fx:.2f}, cx {known.cx:.2f}): another "
                             f"device, or another camera name?", source=str(source))
        intrinsics = known
    elif intrinsics is None:
        raise InputError("no intrinsics in this recording; write cameras/<cam>.json into an existing session first",
                         source=str(source))
    else:
        session = Session.create(args.session, {args.camera: intrinsics})
    stream = session.recording(args.camera, args.into, source="import-depth")
    if stream.frames_path.exists() or (stream.depth_dir.is_dir() and any(stream.depth_dir.iterdir())):
        raise FileExistsError(f"{stream.path} already holds frames; import into a new recording")
    stream.intrinsics = intrinsics
    return stream


def run(args: argparse.Namespace) -> int:
    recording_name(args.into)
    if not args.rate > 0:
        raise InputError(f"--rate must be > 0 Hz, got {args.rate}")
    missing = [str(f) for f in args.files if not Path(f).exists()]
    if missing:
        raise InputError(f"{len(missing)} of the {len(args.files)} files do not exist (first: {missing[0]})")
    fmt = args.format or recording_format(args.files[0])
    if fmt in RECORDING_READERS:
        if len(args.files) != 1:
            raise InputError(f"a {fmt} recording is one file or directory; got {len(args.files)}")
        recording: DepthRecording = RECORDING_READERS[fmt](args.files[0])
        stream = _open_stream(args, recording.intrinsics, args.files[0], calibrated=True)
        n = import_recording(recording, stream)
        print(f"imported {n} frames ({fmt}, host time: {recording.host_clock}) into {stream.path}", file=sys.stderr)
        return 0
    first = read_depth(args.files[0], fmt)
    stream = _open_stream(args, first.intrinsics, args.files[0])
    n = import_frames(list(args.files), stream, fmt, rate_hz=args.rate)
    print(f"imported {n} frames ({first.source_format}) into {stream.path}", file=sys.stderr)
    return 0
