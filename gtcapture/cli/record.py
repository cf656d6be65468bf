"""`gtcapture record`: live depth capture from one or more cameras into a session's layout.

    gtcapture record SESSION --into board --camera cam0=realsense:123456789012 --camera cam1=realsense:210987654321
    gtcapture record SESSION --into trial:walk-01 --camera cam0=k4a:0 --camera cam1=k4a:1 --duration 75
    gtcapture record SESSION --into trial:walk-01 --recover       # after a killed recording

Each frame is stamped with the host clock at arrival beside the device's timestamp and written
by a thread per camera (gtcapture.depth_recorder); frames the disk could not keep up with are
dropped and counted.  Stop with Ctrl-C (or --duration).  A SESSION that does not exist yet is
created with the devices' own intrinsics; an existing one must list the cameras with the same
image size.  Devices: gtcapture.depth_devices (realsense, k4a, replay).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

from gtcapture.depth_devices import open_device
from gtcapture.depth_recorder import JOURNAL, QUEUE_FRAMES, CameraRecorder, Recorder, finish_stream, journal_path
from gtcapture.errors import InputError
from gtcapture.layout import Session


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record depth live from RealSense / Azure Kinect cameras into a session")
    p.add_argument("session", type=Path, help="session directory (created if it does not exist)")
    p.add_argument("--into", required=True, metavar="board|background|trial:ID", help="the recording to write")
    p.add_argument("--camera", action="append", default=[], type=_camera_device, metavar="CAM=DEVICE",
                   help="a camera and its device: realsense[:SERIAL], k4a[:INDEX[:MODE]] or replay:STREAM_DIR "
                   "(repeat for each camera)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    p.add_argument("--queue", type=int, default=QUEUE_FRAMES, metavar="FRAMES",
                   help=f"frames held per camera while the disk catches up (default {QUEUE_FRAMES})")
    p.add_argument("--recover", action="store_true", help="finish the streams of a killed recording into "
                   "--into from their journals (no capture)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.set_defaults(func=run)


def _camera_device(text: str) -> tuple[str, str]:
    cam, sep, device = text.partition("=")
    if not sep or not cam or not device:
        raise argparse.ArgumentTypeError(f"expected CAM=DEVICE (e.g. cam0=realsense), got {text!r}")
    return cam, device


def _recover(args: argparse.Namespace) -> int:
    session = Session.open(args.session)
    trial_id = args.into.removeprefix("trial:")
    if args.into.startswith("trial:") and trial_id not in session.trial_ids():
        raise InputError(f"no trial {trial_id!r} to recover (have: {session.trial_ids()})", source=str(args.session))
    report = {}
    for cam in session.camera_names:
        stream = session.recording(cam, args.into, source="record")
        if journal_path(stream).is_file():
            report[cam] = dataclasses.asdict(finish_stream(stream))
    if not report:
        raise InputError(f"no unfinished recording (no {JOURNAL}) in {args.into}", source=str(args.session))
    print(json.dumps(report, indent=2))
    return 0


def run(args: argparse.Namespace) -> int:
    if args.recover:
        return _recover(args)
    if not args.camera:
        raise InputError("name at least one --camera CAM=DEVICE")
    names = [cam for cam, _ in args.camera]
    if len(set(names)) != len(names):
        raise InputError(f"each camera once: got {names}")
    devices = {cam: open_device(spec) for cam, spec in args.camera}
    if (args.session / "session.json").is_file():
        session = Session.open(args.session)
        for cam, dev in devices.items():
            known = session.intrinsics(cam)
            if (known.width, known.height) != (dev.intrinsics.width, dev.intrinsics.height):
                raise InputError(f"{cam} of the session is {known.width}×{known.height}, device {dev.spec!r} gives "
                                 f"{dev.intrinsics.width}×{dev.intrinsics.height}", source=str(args.session))
    else:
        session = Session.create(args.session, {cam: dev.intrinsics for cam, dev in devices.items()})
    recorder = Recorder([CameraRecorder(cam, dev, session.recording(cam, args.into, source="record"),
                                        queue_frames=args.queue) for cam, dev in devices.items()])
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: recorder.stop())
    print(f"recording {', '.join(f'{c}={d.spec}' for c, d in devices.items())} into {args.into} "
          f"(Ctrl-C to stop)", file=sys.stderr, flush=True)
    summary = recorder.run(duration_s=args.duration, status_out=None if args.quiet else sys.stderr)
    print(json.dumps(summary, indent=2))
    errors = {cam: c["error"] for cam, c in summary["cameras"].items() if c["error"]}
    if errors:
        print(f"gtcapture record: error: writing stopped: {errors}", file=sys.stderr)
        return 1
    return 0
