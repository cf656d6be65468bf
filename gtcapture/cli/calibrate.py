"""`gtcapture calibrate SESSION [--check [--trial ID]] [--force]`."""

from __future__ import annotations

import argparse
import json

from tqdm import tqdm

from calibration.calibrate import CalibrationFailed, calibrate_session, write_calibration
from calibration.drift import check_session, drift_dict, drift_summary
from gtcapture.errors import InputError
from gtcapture.layout import Session


def _board_size(text: str) -> tuple[float, float]:
    try:
        w, h = (float(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"board size is WIDTHxHEIGHT in metres, e.g. 1.2x0.9; got {text!r}") from None
    if not (w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"board size must be positive, got {text!r}")
    return w, h


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibrate the depth cameras from the whiteboard recording, or check them",
                       description="Calibrate the session's depth cameras from calibration/board/ and write "
                                   "calibration.json (only when it passes its quality checks), or with --check "
                                   "report whether a camera moved since.")
    p.add_argument("session", help="session directory")
    p.add_argument("--check", action="store_true",
                   help="compare a recording with the stored calibration instead of calibrating")
    p.add_argument("--trial", help="with --check: the trial to check (default: the session's board recording)")
    p.add_argument("--force", action="store_true", help="replace a better previous calibration")
    p.add_argument("--board-size", type=_board_size, default=None, metavar="WxH",
                   help="board width x height in metres (default: session.json board_size_m, else 1.2x0.9)")
    p.add_argument("--stride", type=int, default=2, help="use every N-th pixel (default 2)")
    p.add_argument("--frame-step", type=int, default=2, help="use every N-th frame (default 2)")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.trial and not args.check:
        raise InputError("--trial only goes with --check")
    if args.stride < 1 or args.frame_step < 1:
        raise InputError("--stride and --frame-step must be ≥ 1")
    session = Session.open(args.session)
    if args.check:
        drifts = check_session(session, trial_id=args.trial)
        print(json.dumps(drift_dict(drifts), indent=2) if args.json else drift_summary(drifts))
        return 1 if any(d.moved for d in drifts) else 0
    n_frames = sum(-(-len(session.board(c).frames()) // args.frame_step) for c in session.camera_names
                   if session.board(c).frames_path.is_file())
    with tqdm(total=n_frames, desc="detecting the board", unit="frame", disable=args.json) as bar:
        result = calibrate_session(session, board_size_m=args.board_size, stride=args.stride,
                                   frame_step=args.frame_step, progress=bar.update)
    print(json.dumps(result.qa, indent=2) if args.json else result.summary)
    try:
        path = write_calibration(session, result, force=args.force)
    except CalibrationFailed:
        print("calibration failed its quality checks: nothing was written")
        return 1
    print(f"wrote {path}")
    return 0
