"""`gtcapture demo`: a whole synthetic studio session, end to end.

Runs the stages a studio day would, each through its own subcommand so the demo shows the
CLI a user runs: simulate (board recording, background, a trial with both Kinects and the
garment's packet capture) → calibrate (whiteboard extrinsics, checked against the simulator's
true extrinsics) → ingest (decode, clock sync, resample) → fuse (Madgwick, T-pose calibration,
Eq. 2) → fit (the ground-truth skeleton from both Kinects) → evaluate (alignment, the paper's
error analyses against the fitted ground truth, trial.rrd).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from calibration.quality import pair_error
from gtcapture.errors import InputError
from gtcapture.layout import Session, read_extrinsics


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate a studio session and run the whole pipeline on it")
    p.add_argument("out", nargs="?", type=Path,
                   help="new session directory (default: demo-session, or demo-session-N if that exists)")
    p.add_argument("--motion", default="upper-arms", help="motion type of the trial (default upper-arms)")
    p.add_argument("--seconds", type=float, default=20.0, help="trial length, s (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--joint-map", metavar="FILE.json", help="with --motion FILE.bvh: its joint map (docs/bvh.md)")
    p.set_defaults(func=run)


def extrinsics_error(session: Session) -> tuple[float, float]:
    """Rotation (deg) and translation (mm) error of the calibrated T_cam0_cam1 against the truth."""
    cam_a, cam_b = session.camera_names[:2]
    return pair_error(session.read_calibration(),
                      read_extrinsics(session.truth_dir / "extrinsics.json", session.camera_names), cam_a, cam_b)


def run(args: argparse.Namespace) -> int:
    from gtcapture.cli import main as gtcapture_main

    if args.out is None:
        args.out = next(Path(name) for name in ("demo-session", *(f"demo-session-{n}" for n in range(2, 10000)))
                        if not Path(name).exists())
    if (args.out / "session.json").exists():
        raise InputError("already holds a session; give the demo a new directory", source=str(args.out))
    started = time.perf_counter()

    def stage(name: str, argv: list[str]) -> None:
        t0 = time.perf_counter()
        print(f"\n== gtcapture {' '.join(argv)}", flush=True)
        code = gtcapture_main(argv)
        if code:
            raise SystemExit(f"demo: stage {name} failed with exit code {code}")
        print(f"   ({name}: {time.perf_counter() - t0:.1f} s)", flush=True)

    out = str(args.out)
    stage("simulate", ["simulate", out, "--motion", args.motion, "--seconds", str(args.seconds),
                       "--seed", str(args.seed), *(["--joint-map", args.joint_map] if args.joint_map else [])])
    session = Session.open(args.out)
    stage("calibrate", ["calibrate", out])
    rot_deg, trans_mm = extrinsics_error(session)
    trial_dir = session.trial(session.trial_ids()[0]).path
    stage("ingest", ["ingest", str(trial_dir)])
    stage("fuse", ["fuse", str(trial_dir)])
    stage("fit", ["fit", str(trial_dir)])  # minutes: its progress bar shows them
    stage("evaluate", ["evaluate", str(trial_dir)])
    print(f"\nDemo finished in {time.perf_counter() - started:.0f} s.", file=sys.stdout)
    print(f"Calibration against the simulator's truth: T_cam0_cam1 off by {rot_deg:.3f}° and {trans_mm:.2f} mm.")
    print(f"Open the recording with `gtcapture view {trial_dir}` (docs/viewing.md); the report is {trial_dir / 'eval' / 'report.md'}.")
    return 0
