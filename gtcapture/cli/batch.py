"""`gtcapture batch SESSION...`: regenerate the wearable and evaluation outputs of whole datasets.

For every trial of every session it runs the stages in order — ingest (packets.bin →
imu.npz), fuse (→ orientations.npz, joint_angles.csv), fit (both Kinects → gt/skeleton.bvh;
skipped for a trial without depth streams), evaluate (→ eval/) — and then each session's
Table III.  It is resumable: a stage whose outputs are all newer than its
inputs is skipped, so an interrupted batch picks up where it stopped (`--force` redoes
everything).  A trial that fails is reported and the batch goes on with the next one; the exit
code is 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from eval.report import motion_table_from_reports
from gtcapture.errors import InputError
from gtcapture.layout import Session, Trial


@dataclass(frozen=True)
class Stage:
    name: str
    inputs: Callable[[Trial], list[Path]]
    outputs: Callable[[Trial], list[Path]]
    argv: Callable[[Trial], list[str]]
    applies: Callable[[Trial], bool] = lambda trial: True


STAGES = (
    Stage("ingest", lambda t: [t.packets_path], lambda t: [t.imu_path, t.ingest_report_path],
          lambda t: ["ingest", str(t.path)]),
    Stage("fuse", lambda t: [t.imu_path],
          lambda t: [t.orientations_path, t.joint_angles_path],
          lambda t: ["fuse", str(t.path)]),
    Stage("fit", lambda t: [t.kinect(cam).frames_path for cam in t.session.camera_names],
          lambda t: [t.skeleton_path, t.confidence_path],
          lambda t: ["fit", str(t.path), "--quiet", "--force"],
          lambda t: all(t.kinect(cam).frames_path.is_file() for cam in t.session.camera_names)),
    Stage("evaluate", lambda t: [t.joint_angles_path, t.orientations_path, t.skeleton_path],
          lambda t: [t.report_path], lambda t: ["evaluate", str(t.path), "--no-rrd"]),
)


def is_current(stage: Stage, trial: Trial) -> bool:
    """True when every output exists and is newer than every input (the stage can be skipped)."""
    outs, ins = stage.outputs(trial), [p for p in stage.inputs(trial) if p.exists()]
    if not all(p.is_file() for p in outs):
        return False
    return not ins or min(p.stat().st_mtime for p in outs) >= max(p.stat().st_mtime for p in ins)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="ingest, fuse and evaluate every trial of whole sessions, resumably")
    p.add_argument("sessions", nargs="+", type=Path, help="session directories")
    p.add_argument("--stages", default="ingest,fuse,fit,evaluate",
                   help="comma-separated subset (default all: ingest, fuse, fit, evaluate)")
    p.add_argument("--force", action="store_true", help="redo stages whose outputs are up to date")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gtcapture.cli import main as gtcapture_main

    wanted = [s.strip() for s in args.stages.split(",") if s.strip()]
    unknown = sorted(set(wanted) - {s.name for s in STAGES})
    if unknown:
        raise InputError(f"unknown stages {unknown}; known: {[s.name for s in STAGES]}")
    stages = [s for s in STAGES if s.name in wanted]
    sessions = [Session.open(p) for p in args.sessions]
    work = [(session, session.trial(tid)) for session in sessions for tid in session.trial_ids()]
    failed, ran, skipped, not_applicable = [], 0, 0, 0
    for session, trial in tqdm(work, desc="trials", unit="trial", file=sys.stderr):
        for stage in stages:
            if not stage.applies(trial):
                not_applicable += 1
                continue
            if not args.force and is_current(stage, trial):
                skipped += 1
                continue
            code = gtcapture_main(stage.argv(trial))
            ran += 1
            if code:
                failed.append(f"{trial.path} ({stage.name}, exit {code})")
                break
    if any(s.name == "evaluate" for s in stages):
        for session in sessions:
            reports = [(str(t.meta.get("motion", "")), t.eval_dir / "per_joint.csv")
                       for t in (session.trial(tid) for tid in session.trial_ids())
                       if (t.eval_dir / "per_joint.csv").is_file()]
            if reports:
                motion_table_from_reports(reports, session.path / "eval" / "table_iii.csv")
    print(f"batch: {len(work)} trials, {ran} stage runs, {skipped} up to date, {not_applicable} not applicable, "
          f"{len(failed)} failed", file=sys.stderr)
    for line in failed:
        print(f"  failed: {line}", file=sys.stderr)
    return 1 if failed else 0
