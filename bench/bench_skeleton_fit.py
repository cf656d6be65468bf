"""Skeleton fit (gtcapture fit) of a simulated trial against the simulator's true motion.

Prints JSON: runtime, frames, fitted vs true height, per-joint position error (cm) at the same
host times, and the paper's 12 joint-angle errors (deg, geodesic and Euler norm) of the fit.
Reference measured in the same run: the same position and angle errors of the T-pose held
in place (the fit that does nothing), so the figures show how much of the motion the fit explains.

    .venv/bin/gtcapture simulate /tmp/fitsess --motion upper-arms --seconds 12 --seed 1 --quiet
    .venv/bin/gtcapture calibrate /tmp/fitsess
    .venv/bin/python bench/bench_skeleton_fit.py /tmp/fitsess/trials/upper-arms-01 [--write]

Without a trial it simulates and calibrates that session itself in a temporary directory.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from eval.metrics import joint_errors
from gtcapture.body import JOINT_NAMES, PAPER_JOINTS, body_pose_world, paper_joint_rotations
from gtcapture.bvh import forward_kinematics
from gtcapture.bvh_parse import read_bvh
from gtcapture.cli import main as gtcapture_main
from gtcapture.cli.fit import fit_trial, write_ground_truth
from gtcapture.layout import Trial


def _interp_truth(truth_bvh, t0_host_s: float, t_host_s: np.ndarray):
    """Truth joint positions (F, J, 3) (linear) and world rotations (nearest frame) at host times."""
    pos, R = forward_kinematics(truth_bvh)
    u = (t_host_s - t0_host_s) / truth_bvh.frame_time_s
    i0 = np.clip(np.floor(u).astype(int), 0, truth_bvh.n_frames - 2)
    w = np.clip(u - i0, 0.0, 1.0)[:, None, None]
    p = (1 - w) * pos[i0] + w * pos[i0 + 1]
    return p, R[np.clip(np.round(u).astype(int), 0, truth_bvh.n_frames - 1)]


def _angle_errors(R_true, R_fit) -> dict:
    q = [Rotation.from_matrix(paper_joint_rotations(R).reshape(-1, 3, 3)).as_quat().reshape(len(R), -1, 4)
         for R in (R_true, R_fit)]
    e = joint_errors(q[0], q[1])
    return {k: {j.name: round(float(np.nanmean(e[k][:, n])), 1) for n, j in enumerate(PAPER_JOINTS)}
            for k in ("geodesic_deg", "euler_norm_deg")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trial", nargs="?", help="a simulated, calibrated trial (default: simulate a 12 s upper-arms "
                                              "trial and calibrate it in a temporary directory)")
    ap.add_argument("--write", action="store_true", help="also write gt/skeleton.bvh and gt/confidence.csv")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.trial is None:
            session = Path(tmp) / "session"
            for argv in (["simulate", str(session), "--motion", "upper-arms", "--seconds", "12", "--seed", "1",
                          "--quiet"], ["calibrate", str(session)]):
                with contextlib.redirect_stdout(sys.stderr):  # stdout carries only the JSON
                    code = gtcapture_main(argv)
                if code:
                    raise SystemExit(f"bench: gtcapture {argv[0]} failed")
            args.trial = str(next((session / "trials").iterdir()))
        run(Trial.open(args.trial), args.write)


def run(trial: Trial, write: bool) -> None:
    t = time.perf_counter()
    fit, t_host_s, damaged = fit_trial(trial)
    runtime_s = time.perf_counter() - t
    if write:
        write_ground_truth(trial, fit, t_host_s, damaged, overwrite=True)
    truth = read_bvh(trial.session.truth_dir / trial.trial_id / "motion.bvh")
    p_true, R_true = _interp_truth(truth, float(trial.meta["t_start_host_s"]), t_host_s)
    p_fit, R_fit = body_pose_world(fit.dims, fit.root_position_m(), fit.R_local())
    # Reference: the first frame's fitted T-pose held for the whole trial.
    p_hold = np.broadcast_to(p_fit[:1], p_fit.shape)
    R_hold = np.broadcast_to(R_fit[:1], R_fit.shape)
    err_cm = 100 * np.linalg.norm(p_fit - p_true, axis=-1)
    hold_cm = 100 * np.linalg.norm(p_hold - p_true, axis=-1)
    print(json.dumps({
        "frames": len(t_host_s), "runtime_s": round(runtime_s, 1),
        "height_fit_m": round(fit.dims.height_m, 3),
        "height_true_m": round(float(trial.session.meta["simulated"]["subject"]["height_m"]), 3),
        "mean_residual_mm": round(float(np.nanmean(fit.mean_residual_m)) * 1000, 1),
        "inlier_fraction": round(float(np.mean(fit.inlier_fraction)), 3),
        "position_error_cm": {"mean": round(float(err_cm.mean()), 2), "p95": round(float(np.percentile(err_cm, 95)), 2),
                              "per_joint_mean": {n: round(float(v), 1) for n, v in zip(JOINT_NAMES, err_cm.mean(axis=0))}},
        "angle_error_deg": _angle_errors(R_true, R_fit),
        "reference_tpose_held": {"position_error_cm_mean": round(float(hold_cm.mean()), 2),
                                 "angle_error_deg": _angle_errors(R_true, R_hold)},
    }, indent=1))


if __name__ == "__main__":
    main()
