"""`gtcapture import-depth`: drop real depth recordings (TUM, NYU, SUN3D, PCL tiff, 16-bit mm PNG)
into a session's layout, converted to uint16 mm with the dataset's intrinsics.

    gtcapture import-depth SESSION --camera cam0 --into background FILE...
    gtcapture import-depth SESSION --camera cam1 --into trial:walk-01 --format tum --rate 30 FILE...

A SESSION that does not exist yet is created with the camera's intrinsics taken from the first
file; an existing one must already list the camera.  Nothing recorded is replaced: importing
into a stream that already has frames is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gtcapture.depth_formats import FORMATS, import_frames, read_depth
from gtcapture.errors import InputError
from gtcapture.layout import DepthStream, Session


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-depth", help="convert real depth frames (TUM, NYU, SUN3D, PCL) into a session")
    p.add_argument("session", type=Path, help="session directory (created if it does not exist)")
    p.add_argument("files", nargs="+", type=Path, help="depth frames, in time order")
    p.add_argument("--camera", default="cam0", help="camera name (default cam0)")
    p.add_argument("--into", required=True, metavar="board|background|trial:ID",
                   help="the recording to write: the board recording, the background, or a trial's kinect stream")
    p.add_argument("--format", choices=FORMATS, default=None, help="source format (default: guessed from the name)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate for the nominal timestamps, Hz (default 30)")
    p.set_defaults(func=run)


def _target_stream(session: Session, camera: str, into: str) -> DepthStream:
    if into == "board":
        return session.board(camera)
    if into == "background":
        return session.background(camera)
    if into.startswith("trial:") and len(into) > len("trial:"):
        trial_id = into.split(":", 1)[1]
        trial = session.trial(trial_id) if trial_id in session.trial_ids() else \
            session.create_trial(trial_id, source="import-depth")
        return trial.kinect(camera)
    raise InputError(f"--into must be board, background or trial:ID, got {into!r}")


def run(args: argparse.Namespace) -> int:
    first = read_depth(args.files[0], args.format)
    if first.intrinsics is None:
        raise InputError("no intrinsics for this format; write cameras/<cam>.json into an existing session first",
                         source=str(args.files[0]))
    if (args.session / "session.json").is_file():
        session = Session.open(args.session)
        intrinsics = session.intrinsics(args.camera)
    else:
        session = Session.create(args.session, {args.camera: first.intrinsics})
        intrinsics = first.intrinsics
    stream = _target_stream(session, args.camera, args.into)
    if stream.frames_path.exists() or (stream.depth_dir.is_dir() and any(stream.depth_dir.iterdir())):
        raise FileExistsError(f"{stream.path} already holds frames; import into a new recording")
    stream.intrinsics = intrinsics
    n = import_frames(list(args.files), stream, args.format, rate_hz=args.rate)
    print(f"imported {n} frames ({first.source_format}) into {stream.path}", file=sys.stderr)
    return 0
