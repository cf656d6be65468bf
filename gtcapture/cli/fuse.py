"""`gtcapture fuse TRIAL`: sensor orientations and joint angles from a trial's ingested IMU samples.

Reads TRIAL/wearable/imu.npz (GarmentSamples on the trial clock, written by `gtcapture ingest`),
runs the orientation filter over all IMUs, finds the initial T-pose, calibrates the mountings
and applies Eq. (2).  Writes
- TRIAL/wearable/orientations.npz: t_s (N,) s on the trial clock; q_earth_imu (N, I, 4) x,y,z,w,
  earth = ENU (NaN where the samples were not valid); q_seg_imu (I, 4) x,y,z,w, the T-pose
  calibration; tpose_window_s (2,); facing_heading_rad (); filter, beta, imu_choice (strings/0-d).
- TRIAL/wearable/joint_angles.csv: column t_s, then for each of the 12 joints (named by the
  child segment, PAPER_JOINTS order) <joint>_qx, _qy, _qz, _qw (q_parent_child) and
  <joint>_z_deg, _x_deg, _y_deg (intrinsic Z-X-Y Euler angles, degrees); empty cells where NaN.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fusion.filters import DEFAULT_BETA, FILTERS, estimate_orientations
from fusion.garment import load_garment
from fusion.kinematics import joint_angles
from fusion.samples import GarmentSamples
from fusion.tpose import calibrate_segments, detect_tpose_window
from gtcapture import atomic
from gtcapture.errors import InputError
from gtcapture.layout import Trial
from gtcapture.stage_files import write_joint_angles_csv


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuse", help="sensor orientations and joint angles from TRIAL/wearable/imu.npz")
    p.add_argument("trial", type=Path, help="trial directory (SESSION/trials/<trial_id>)")
    p.add_argument("--filter", choices=FILTERS, default="madgwick", help="orientation filter (default madgwick)")
    p.add_argument("--beta", type=float, default=DEFAULT_BETA,
                   help=f"Madgwick gain, rad/s (default {DEFAULT_BETA}, the best common gain on BROAD)")
    p.add_argument("--zeta", type=float, default=0.0, help="Madgwick gyroscope-bias gain, rad/s² (default 0, off)")
    p.add_argument("--imu-only", action="store_true", help="ignore the magnetometers (6-axis mode)")
    p.add_argument("--imu-choice", choices=("first", "robust"), default="first",
                   help="one IMU per segment (the paper) or the L1 mean of all IMUs on it")
    p.add_argument("--facing", default="estimate",
                   help='T-pose facing: "north" (the paper\'s assumption, the filter\'s north), '
                        '"estimate" (from the nominal mountings; default), or a heading in degrees')
    p.set_defaults(func=run_fuse)


def _facing(text: str) -> str | float:
    if text in ("north", "estimate"):
        return text
    try:
        return float(np.radians(float(text)))
    except ValueError:
        raise InputError(f'--facing must be "north", "estimate" or degrees, got {text!r}') from None


def run_fuse(args: argparse.Namespace) -> int:
    trial = Trial.open(args.trial)
    garment = load_garment()
    samples = GarmentSamples.load(trial.imu_path)
    if samples.n_imus != len(garment.imus):
        raise InputError(f"{samples.n_imus} IMUs in the samples, the garment has {len(garment.imus)}",
                         source=str(trial.imu_path))
    if len(samples.t_s) < 2:
        raise InputError("fewer than 2 samples", source=str(trial.imu_path))
    dt = np.diff(samples.t_s)
    if not np.allclose(dt, dt.mean(), rtol=1e-3, atol=1e-6):
        raise InputError(f"samples are not on a uniform grid (steps {dt.min():.6f}–{dt.max():.6f} s); "
                         f"run `gtcapture ingest` first", source=str(trial.imu_path))
    rate_hz = 1.0 / dt.mean()
    q = estimate_orientations(samples.acc_mps2, samples.gyr_radps, None if args.imu_only else samples.mag_uT,
                              rate_hz, filter=args.filter, beta=args.beta, zeta=args.zeta, valid=samples.valid)
    window = detect_tpose_window(samples.t_s, samples.gyr_radps, samples.acc_mps2, valid=samples.valid,
                                 source=str(trial.imu_path))
    facing = _facing(args.facing)
    calib = calibrate_segments(q, window, facing=facing, garment=garment)
    heading = calib.facing_heading_rad
    uncalibrated = np.flatnonzero(~np.isfinite(calib.q_seg_imu).all(axis=1))
    if uncalibrated.size:
        print(f"warning: IMUs {uncalibrated.tolist()} have no valid sample in the T-pose window; they stay "
              f"uncalibrated and the joints they carry are NaN", file=sys.stderr)
    q_pc = joint_angles(q, calib.q_seg_imu, garment, imu_choice=args.imu_choice)

    atomic.write_npz(trial.orientations_path, t_s=samples.t_s, q_earth_imu=q, q_seg_imu=calib.q_seg_imu,
                     tpose_window_s=np.array([window.t_start_s, window.t_stop_s]),
                     facing_heading_rad=np.array(heading), filter=np.array(args.filter),
                     beta=np.array(args.beta), imu_choice=np.array(args.imu_choice))
    write_joint_angles_csv(trial.joint_angles_path, samples.t_s, q_pc)
    trial.record_outputs("fuse", [trial.orientations_path, trial.joint_angles_path],
                         filter=args.filter, beta=args.beta, zeta=args.zeta, imu_only=args.imu_only,
                         imu_choice=args.imu_choice, facing=args.facing)
    print(f"{args.filter}: {len(samples.t_s)} samples × {samples.n_imus} IMUs at {rate_hz:.1f} Hz; T-pose "
          f"{window.t_start_s:.2f}–{window.t_stop_s:.2f} s, facing {np.degrees(heading):+.1f}° → "
          f"{trial.orientations_path}, {trial.joint_angles_path}", file=sys.stderr)
    return 0
