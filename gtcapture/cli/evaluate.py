"""`gtcapture evaluate TRIAL|SESSION`: compare a trial's garment joint angles with its ground truth.

Reads TRIAL/wearable/joint_angles.csv (from `gtcapture fuse`) and the ground-truth motion, and
writes TRIAL/eval/ (per_joint.csv, error_vs_speed.csv, error_correlation.csv, profile.csv,
displacement.csv from TRIAL/wearable/orientations.npz, figures, report.md) and TRIAL/trial.rrd.
Every estimator's joint angles present (joint_angles.csv = the paper's, joint_angles_<method>.csv)
are compared side by side in TRIAL/eval/methods.csv and report.md — against the ground truth
and, when that is a fit of a simulated session, also against the simulator's truth.  Given a
session, it evaluates every trial that has joint angles and writes SESSION/eval/table_iii.csv
(mean error per motion type and joint, the paper's method) and table_iii_methods.csv (the same
per ground truth and method) and SESSION/session.rrd.  trial.rrd: docs/viewing.md; the motion's
start on its timeline goes into trial.json for `gtcapture view`.

Ground truth: gt/skeleton.bvh fitted to both Kinects by `gtcapture fit` (frame times in
gt/confidence.csv), or for a simulated session the simulator's true motion
(truth/<trial>/motion.bvh, frame 0 at trial.json's t_start_host_s); `--ground-truth` chooses,
and the report says which it used and, for a fit of a simulated session, how far the fit is
from the truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from eval.confidence import MIN_SEGMENT_POINTS, confident_joints
from eval.evaluate import GroundTruth, compare, displacement_series
from eval.report import (
    JOINT_LABELS,
    TrialErrors,
    methods_motion_table_from_reports,
    motion_table_markdown,
    write_motion_table,
    write_trial_report,
)
from eval.rerun_log import CapsuleTrack
from eval.trial_recording import SESSION_RRD, Displacement, recording_frames, write_recording, write_session_recording
from fusion.displacement import displacement_summary
from fusion.estimators import METHODS
from fusion.garment import load_garment
from gtcapture import layout
from gtcapture.body import BodyDimensions
from gtcapture.bvh import forward_kinematics
from gtcapture.bvh_parse import read_bvh
from gtcapture.errors import FormatError, InputError
from gtcapture.fit.skeleton import CapsuleBody
from gtcapture.stage_files import joint_angle_methods, joint_angles_path, read_confidence_csv, read_joint_angles_csv

FIT_NOTE = "Ground truth: the skeleton fitted to both Kinects"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="garment joint angles against ground truth: tables, figures, trial.rrd")
    p.add_argument("path", type=Path, help="a trial directory, or a session directory (all trials)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    p.add_argument("--ground-truth", choices=GT_SOURCES, default="auto",
                   help="gt/skeleton.bvh from `gtcapture fit`, the simulator's truth, or auto (the fit if present)")
    p.set_defaults(func=run)


GT_SOURCES = ("auto", "fit", "truth")


def fitted_ground_truth(trial: layout.Trial) -> GroundTruth:
    """gt/skeleton.bvh from `gtcapture fit`; frame i is at gt/confidence.csv's t_host_s[i]."""
    if not trial.skeleton_path.is_file():
        raise InputError("no fitted skeleton (run `gtcapture fit` first)", source=str(trial.skeleton_path))
    t_s = read_confidence_csv(trial.confidence_path)["t_host_s"]
    bvh = read_bvh(trial.skeleton_path)
    if len(t_s) != bvh.n_frames:
        raise FormatError(f"{len(t_s)} rows for the {bvh.n_frames} frames of skeleton.bvh",
                          source=str(trial.confidence_path))
    return dataclasses.replace(GroundTruth.from_bvh(bvh, float(t_s[0])), t_s=t_s)


def simulated_ground_truth(trial: layout.Trial) -> GroundTruth:
    """truth/<trial>/motion.bvh of a simulated session; frame 0 at trial.json's t_start_host_s."""
    truth_bvh = trial.session.truth_dir / trial.trial_id / "motion.bvh"
    if not truth_bvh.is_file():
        raise InputError("not a simulated session: no true motion", source=str(truth_bvh))
    meta = trial.meta
    if "t_start_host_s" not in meta:
        raise FormatError("trial.json lacks t_start_host_s (the trial-clock time of the motion's frame 0)",
                          source=str(trial.path / "trial.json"))
    return GroundTruth.from_bvh(read_bvh(truth_bvh), float(meta["t_start_host_s"]))


def ground_truth_kind(trial: layout.Trial, source: str = "auto") -> str:
    """"fit" or "truth": which ground truth `ground_truth(trial, source)` uses."""
    if source not in GT_SOURCES:
        raise InputError(f"ground-truth source must be one of {GT_SOURCES}, got {source!r}")
    return "truth" if source == "truth" or (source == "auto" and not trial.skeleton_path.is_file()) else "fit"


def method_errors(trial: layout.Trial, truths: dict[str, GroundTruth], confident: np.ndarray | None
                  ) -> dict[tuple[str, str], TrialErrors]:
    """Errors of every estimator whose joint angles the trial has (wearable/joint_angles*.csv)
    against each ground truth in `truths` ("fit" and/or "truth"); against the fit, the joint
    samples not `confident` (F, 12) bool are left out, as in the trial's own tables."""
    methods = joint_angle_methods(trial.wearable_dir, METHODS)
    motion = str(trial.meta.get("motion", ""))
    estimates = {m: read_joint_angles_csv(joint_angles_path(trial.wearable_dir, m)) for m in methods}
    out = {}
    for kind, g in truths.items():
        for m in methods:
            err = compare(g, *estimates[m], motion=motion)
            out[(kind, m)] = _without(err, confident) if kind == "fit" and confident is not None else err
    return out


def _without(err: TrialErrors, confident: np.ndarray) -> TrialErrors:
    """err with the ground-truth joint samples that are not `confident` (F, 12) bool set to NaN."""
    return dataclasses.replace(err, q_gt=np.where(confident[..., None], err.q_gt, np.nan))


def ground_truth(trial: layout.Trial, source: str = "auto") -> tuple[GroundTruth, list[str]]:
    """The trial's ground truth and sentences saying where it comes from (and, for a fit of a
    simulated session, how far the fit is from the simulator's truth).

    source : "fit" (gt/skeleton.bvh), "truth" (the simulator's motion), or "auto": the fit when
    there is one, else the simulator's truth.
    """
    if ground_truth_kind(trial, source) == "truth":
        if source == "auto" and not _has_truth(trial):
            raise InputError("no ground truth: run `gtcapture fit` on the trial first", source=str(trial.path))
        return simulated_ground_truth(trial), ["Ground truth: the simulator's true motion (truth/…/motion.bvh)."]
    gt = fitted_ground_truth(trial)
    notes = [f"{FIT_NOTE} (gt/skeleton.bvh, `gtcapture fit`)."]
    if _has_truth(trial):
        fit_err = compare(simulated_ground_truth(trial), gt.t_s, gt.q_joints)
        notes.append(f"Against the simulator's true motion the fit's joint angles are off by "
                     f"{np.nanmean(fit_err.geodesic_deg):.1f}° on average (geodesic; max joint mean "
                     f"{np.nanmax(np.nanmean(fit_err.geodesic_deg, axis=0)):.1f}°).")
    return gt, notes


def evaluate_trial(trial: layout.Trial, *, rrd: bool = True, gt_source: str = "auto") -> TrialErrors:
    """Evaluate one trial; writes TRIAL/eval/ and (unless rrd=False) TRIAL/trial.rrd."""
    gt, notes = ground_truth(trial, gt_source)
    t_est, q_est = read_joint_angles_csv(trial.joint_angles_path)
    err = compare(gt, t_est, q_est, motion=str(trial.meta.get("motion", "")))
    fitted = ground_truth_kind(trial, gt_source) == "fit"
    truth = simulated_ground_truth(trial) if fitted and _has_truth(trial) else None
    ok = None
    if fitted:
        # joints the fit did not see well leave the error tables (the lag used every frame)
        ok = confident_joints(read_confidence_csv(trial.confidence_path))
        err = _without(err, ok)
        notes.append(f"Excluded as low-confidence ground truth: {1 - ok.mean():.1%} of the joint samples "
                     f"({(~ok.all(axis=1)).mean():.1%} of the frames have at least one; a joint needs its frame "
                     f"fitted and ≥ {MIN_SEGMENT_POINTS} points on each of its two segments).")
    disp, summary, garment = None, None, load_garment()
    if trial.orientations_path.is_file():
        with np.load(trial.orientations_path) as z:
            t_disp, q_seg_imu = displacement_series(gt, err.lag_s, z["t_s"], z["q_earth_imu"], z["q_seg_imu"], garment)
            disp = Displacement(t_disp, q_seg_imu, z["q_seg_imu"])
        summary = displacement_summary(disp.q_seg_imu, disp.q_seg_imu_calib, garment)
    truths = {"fit" if fitted else "truth": gt} | ({"truth": truth} if truth is not None else {})
    by_method = method_errors(trial, truths, ok)
    report = write_trial_report(err, trial.eval_dir, title=f"Trial {trial.trial_id}: garment joint angles vs ground truth",
                                notes=notes, displacement=summary, by_method=by_method)
    outputs = [trial.report_path, trial.eval_dir / "per_joint.csv"] + ([trial.eval_dir / "methods.csv"] if by_method else [])
    settings = {}
    if rrd:
        dims = _fitted_dimensions(trial) if fitted else None
        body = _fitted_body(gt, recording_frames(gt, err), dims) if dims is not None else None
        _, settings["motion_start_s"] = write_recording(
            trial, gt, err, gt_label="ground truth (Kinect fit)" if fitted else "ground truth (simulator)",
            truth=truth, displacement=disp, garment=garment, body=body, dims=dims, report_md=report.read_text())
        outputs.append(trial.rrd_path)
    trial.record_outputs("evaluate", outputs, ground_truth=notes[0], lag_s=round(err.lag_s, 4), **settings)
    return err


def _has_truth(trial: layout.Trial) -> bool:
    return (trial.session.truth_dir / trial.trial_id / "motion.bvh").is_file()


def _fitted_dimensions(trial: layout.Trial) -> BodyDimensions | None:
    """The body the fit used (its height, from trial.json's provenance of gt/skeleton.bvh)."""
    height = trial.meta.get("provenance", {}).get("gt/skeleton.bvh", {}).get("settings", {}).get("height_m")
    return None if height is None else BodyDimensions(float(height))


def _fitted_body(gt: GroundTruth, frames: np.ndarray, dims: BodyDimensions) -> CapsuleTrack:
    """The fit's capsules posed by the ground truth at `frames` (its frame indices)."""
    positions, R_world = forward_kinematics(gt.bvh)
    model = CapsuleBody(dims)
    a, b = model.axes_world(positions[frames], R_world[frames])
    return CapsuleTrack(a, b, 0.5 * (model.r0 + model.r1))


def print_summary(trial_id: str, err: TrialErrors, out=None) -> None:
    out = sys.stdout if out is None else out  # looked up per call: a default bound at import goes stale
    mean = np.nanmean(err.euler_norm_deg, axis=0)
    print(f"{trial_id} ({err.motion}): lag {err.lag_s * 1000:+.0f} ms, mean error per joint (Euler norm, deg):", file=out)
    for label, m in zip(JOINT_LABELS, mean):
        print(f"  {label:15s} {m:6.1f}", file=out)


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if (path / "trial.json").is_file():
        trial = layout.Trial.open(path)
        err = evaluate_trial(trial, rrd=not args.no_rrd, gt_source=args.ground_truth)
        print_summary(trial.trial_id, err)
        print(f"report: {trial.report_path}" + ("" if args.no_rrd else f"; recording: {trial.rrd_path}"))
        return 0
    session = layout.Session.open(path)
    results = []
    for tid in session.trial_ids():
        trial = session.trial(tid)
        if not trial.joint_angles_path.is_file():
            print(f"{tid}: no joint angles, skipped (run `gtcapture fuse`)", file=sys.stderr)
            continue
        results.append(evaluate_trial(trial, rrd=not args.no_rrd, gt_source=args.ground_truth))
        print_summary(tid, results[-1])
    if not results:
        raise InputError("no trial has joint angles to evaluate", source=str(path))
    table = write_motion_table(results, session.path / "eval" / "table_iii.csv")
    print(f"Table III (mean error per motion type and joint): {table}")
    reports = [(str(session.trial(tid).meta.get("motion", "")), session.trial(tid).eval_dir / "methods.csv")
               for tid in session.trial_ids() if (session.trial(tid).eval_dir / "methods.csv").is_file()]
    if reports:
        table = methods_motion_table_from_reports(reports, session.path / "eval" / "table_iii_methods.csv")
        print(f"Table III per estimator and ground truth: {table}")
    if not args.no_rrd:
        rrd = write_session_recording(session.path / SESSION_RRD, motion_table_markdown(results), session.path.name)
        print(f"session recording (Table III; `gtcapture view {session.path}` opens it with every trial): {rrd}")
    return 0
