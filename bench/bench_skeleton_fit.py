"""Skeleton fit (gtcapture fit) of simulated trials against the simulator's true motion, both
fitters (capsules-v2 and the capsules-v1 baseline) in the same run.

Prints one JSON: the load average at the start and end (the machine is shared), per model a
summary over the trials, and per trial and model: frames, runtime and frames per second (and
the seconds a 600-frame, 20 s trial would take at that rate), fitted vs true stature
(BodyDimensions.stature_m: the vertex above the floor in the T-pose) and segment lengths and
hip height, the fitted girth and clothing (v2), joint position error (mm; mean, p95, max over
joints and frames; frames with a joint over 10 cm) at the frames' own times (v2: exposure
times; v1: host times), the lag (ms) at which the fit matches the truth best (0 for a fit
without lag), jitter (mean joint acceleration, m/s²) beside the truth's at the same times, and
the paper's 12 joint-angle errors split into swing (of the child bone's direction) and twist
(about it).  Reference measured in the same run: the same errors of the first frame's pose held
for the whole trial (the fit that does nothing), v1 beside v2, and (with --models
v2-no-free-space) v2 without its free-space term.

    .venv/bin/python bench/bench_skeleton_fit.py [TRIAL …] [--motion M …| --all] [--seconds S --seed N]
        [--models v2,v2-no-free-space,v1] [--v1-trials K] [--work DIR]

Without trials it simulates and calibrates a session per --motion (procedural name or a BVH
file; repeatable), or with --all per procedural motion and real clip of ../shared/data/bvh (CMU
131 walk and hops, every Bandai-Namco clip), in --work (reused by later runs) or a temporary
directory.  v1 (≈ 0.1–6 frames/s) runs on the first --v1-trials trials only.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.body import (
    JOINT_NAMES,
    PAPER_JOINTS,
    BodyDimensions,
    body_pose_world,
    paper_joint_rotations,
    segment_bones_m,
)
from gtcapture.bvh import forward_kinematics
from gtcapture.bvh_parse import read_bvh
from gtcapture.cli import main as gtcapture_main
from gtcapture.cli.fit import fit_trial, fit_trial_v2
from gtcapture.errors import InputError
from gtcapture.fit.skeleton import SequenceFit
from gtcapture.layout import Trial
from gtcapture.sim.programs import MOTION_TYPES

MODELS = ("capsules-v2", "capsules-v2-no-free-space", "capsules-v1")
REAL_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "bvh"
SEGMENT_LENGTHS = ("arm", "forearm", "thigh", "shin", "shoulder_half_width", "hip_half_width", "middle_spine",
                   "hip_height")


def _truth_at(truth_bvh, t0_host_s: float, t_s: np.ndarray):
    """Truth joint positions (F, J, 3) (linear) and world rotations (nearest frame) at times t_s (host clock)."""
    pos, R = forward_kinematics(truth_bvh)
    u = (t_s - t0_host_s) / truth_bvh.frame_time_s
    i0 = np.clip(np.floor(u).astype(int), 0, truth_bvh.n_frames - 2)
    w = np.clip(u - i0, 0.0, 1.0)[:, None, None]
    return (1 - w) * pos[i0] + w * pos[i0 + 1], R[np.clip(np.round(u).astype(int), 0, truth_bvh.n_frames - 1)]


def _swing_twist_deg(R_true, R_fit) -> dict:
    """Mean swing and twist errors (deg) of the paper's 12 joints: the error rotation in the
    child's frame, split about the child bone's T-pose axis."""
    bones = segment_bones_m(BodyDimensions())
    rel = [paper_joint_rotations(R) for R in (R_true, R_fit)]
    err = Rotation.from_matrix(np.swapaxes(rel[0], -1, -2).reshape(-1, 3, 3) @ rel[1].reshape(-1, 3, 3))
    axis = np.array([bones[j.child] / np.linalg.norm(bones[j.child]) for j in PAPER_JOINTS])
    axis = np.tile(axis, (len(R_true), 1))
    moved = err.apply(axis)
    swing = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", moved, axis), -1, 1))).reshape(len(R_true), -1)
    q = err.as_quat()
    twist = np.degrees(2 * np.arctan2(np.abs(np.einsum("ni,ni->n", q[:, :3], axis)), np.abs(q[:, 3])))
    twist = twist.reshape(len(R_true), -1)
    return {"swing_deg": {j.name: round(float(swing[:, k].mean()), 1) for k, j in enumerate(PAPER_JOINTS)},
            "swing_deg_mean": round(float(swing.mean()), 2),
            "twist_deg": {j.name: round(float(twist[:, k].mean()), 1) for k, j in enumerate(PAPER_JOINTS)}}


def _jitter(p: np.ndarray, t_s: np.ndarray) -> float:
    """Mean joint acceleration magnitude, m/s², by second differences of positions (F, J, 3)."""
    dt = np.diff(t_s)
    v = np.diff(p, axis=0) / dt[:, None, None]
    a = np.diff(v, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None, None]
    return float(np.linalg.norm(a, axis=-1).mean())


def _errors(truth, t0, t_s, p_fit, R_fit) -> dict:
    p_true, R_true = _truth_at(truth, t0, t_s)
    err_mm = 1000 * np.linalg.norm(p_fit - p_true, axis=-1)
    shifts_ms = np.arange(-100, 101, 2)
    mean_at = [np.linalg.norm(p_fit - _truth_at(truth, t0, t_s - s / 1000)[0], axis=-1).mean() for s in shifts_ms]
    return {"position_error_mm": {"mean": round(float(err_mm.mean()), 1),
                                  "p95": round(float(np.percentile(err_mm, 95)), 1),
                                  "max": round(float(err_mm.max())),
                                  "frames_over_10cm": int((err_mm.max(axis=1) > 100).sum()),
                                  "per_joint_mean": {n: round(float(v), 1) for n, v in zip(JOINT_NAMES, err_mm.mean(0))}},
            "best_lag_ms": int(shifts_ms[int(np.argmin(mean_at))]),
            "jitter_m_s2": round(_jitter(p_fit, t_s), 2), "jitter_truth_m_s2": round(_jitter(p_true, t_s), 2),
            "angles": _swing_twist_deg(R_true, R_fit)}


def _fit(trial: Trial, model: str):
    if model == "capsules-v1":
        return fit_trial(trial)
    return fit_trial_v2(trial, free_space=model == "capsules-v2")


def bench_trial(trial: Trial, models: tuple[str, ...] = MODELS) -> dict:
    """The bench's figures of one simulated trial for each of `models` (MODELS names)."""
    truth = read_bvh(trial.session.truth_dir / trial.trial_id / "motion.bvh")
    t0 = float(trial.meta["t_start_host_s"])
    subject = trial.session.meta["simulated"]["subject"]
    true_dims = BodyDimensions(float(subject["height_m"]), subject["scale"])
    out = {"trial": trial.trial_id, "motion": trial.session.meta["simulated"]["motion"],
           "stature_true_m": round(true_dims.stature_m(), 3)}
    held = None
    for model in models:
        t = time.perf_counter()
        try:
            fit, t_s, _ = _fit(trial, model)
        except InputError as e:  # a trial the fit refuses is reported, and the bench goes on
            out[model] = {"error": str(e)}
            continue
        runtime_s = time.perf_counter() - t
        p_fit, R_fit = body_pose_world(fit.dims, fit.root_position_m(), fit.R_local())
        fps = len(t_s) / runtime_s
        out[model] = {"frames": len(t_s), "runtime_s": round(runtime_s, 1), "frames_per_s": round(fps, 2),
                      "seconds_for_20s_trial": round(600 / fps, 1), "stature_fit_m": round(fit.dims.stature_m(), 3),
                      "segment_length_error_cm": {k: round(100 * (fit.dims.length_m(k) - true_dims.length_m(k)), 1)
                                                  for k in SEGMENT_LENGTHS},
                      "mean_residual_mm": round(float(np.nanmean(fit.mean_residual_m)) * 1000, 1),
                      "inlier_fraction": round(float(np.mean(fit.inlier_fraction)), 3),
                      **_errors(truth, t0, t_s, p_fit, R_fit)}
        if model != "capsules-v1":
            out[model]["start_pose"] = fit.start_pose
            girth = fit.shape.girth
            out[model]["girth"] = ({k: round(float(v), 3) for k, v in girth.items()} if isinstance(girth, dict)
                                   else round(girth, 3))
            out[model]["clothing_mm"] = round(1000 * fit.shape.clothing_m, 1)
            out[model]["predicted_frames"] = int(fit.held.sum())
            forward = SequenceFit(fit.dims, fit.x_forward, fit.n_points, fit.mean_residual_m, fit.inlier_fraction)
            p_fwd = forward.joint_positions_m()
            out[model]["forward_pass_only"] = {"jitter_m_s2": round(_jitter(p_fwd, t_s), 2),
                                               "best_lag_ms": _errors(truth, t0, t_s, p_fwd, R_fit)["best_lag_ms"]}
        if held is None:
            held = (t_s, np.broadcast_to(p_fit[:1], p_fit.shape), np.broadcast_to(R_fit[:1], R_fit.shape))
    if held is None:
        return out
    t_s, p_hold, R_hold = held
    ref = _errors(truth, t0, t_s, p_hold, R_hold)
    out["reference_first_frame_held"] = {"position_error_mm_mean": ref["position_error_mm"]["mean"],
                                         "swing_deg_mean": ref["angles"]["swing_deg_mean"]}
    return out


def summary(results: list[dict], model: str) -> dict:
    """Over the trials fitted with `model`: mean of the trials' mean errors, the worst p95 and
    max, frames over 10 cm, the mean swing error, how many trials the fit refused, the largest |lag|, mean jitter (and truth's),
    frames per second over all frames."""
    rs = [r[model] for r in results if model in r and "error" not in r[model]]
    refused = sum(1 for r in results if "error" in r.get(model, {}))
    if not rs:
        return {"refused": refused}
    return {"trials": len(rs), "refused": refused,
            "position_error_mm_mean": round(float(np.mean([r["position_error_mm"]["mean"] for r in rs])), 1),
            "position_error_mm_p95_worst": max(r["position_error_mm"]["p95"] for r in rs),
            "position_error_mm_max": max(r["position_error_mm"]["max"] for r in rs),
            "frames_over_10cm": sum(r["position_error_mm"]["frames_over_10cm"] for r in rs),
            "swing_deg_mean": round(float(np.mean([r["angles"]["swing_deg_mean"] for r in rs])), 2),
            "best_lag_ms_largest": max((r["best_lag_ms"] for r in rs), key=abs),
            "jitter_m_s2_mean": round(float(np.mean([r["jitter_m_s2"] for r in rs])), 2),
            "jitter_truth_m_s2_mean": round(float(np.mean([r["jitter_truth_m_s2"] for r in rs])), 2),
            "frames_per_s": round(sum(r["frames"] for r in rs) / sum(r["runtime_s"] for r in rs), 2)}


def all_motions() -> list[str]:
    """The issue's bench: the five procedural motions and every real clip in ../shared/data/bvh
    (CMU walk and hops, every Bandai-Namco clip) that is present."""
    clips = [REAL_DATA / "cmu" / "131_01.bvh", REAL_DATA / "cmu" / "131_03.bvh",
             *sorted((REAL_DATA / "bandai_namco").glob("dataset-1_*.bvh"))]
    present = [str(c) for c in clips if c.is_file()]
    if len(present) < len(clips):
        print(f"bench: {REAL_DATA} lacks {len(clips) - len(present)} of the real clips; benched without them",
              file=sys.stderr)
    return list(MOTION_TYPES) + present


def simulated_trial(work: Path, motion: str, seconds: float, seed: int) -> Path:
    """The trial of a simulated, calibrated session of `motion` in work/ (made if absent, reused
    if a run made it before: its name holds motion, seconds and seed)."""
    session = work / f"{Path(motion).stem}-{seconds:g}s-seed{seed}"
    if not (session / "calibration.json").is_file():
        for argv in (["simulate", str(session), "--motion", motion, "--seconds", str(seconds), "--seed",
                      str(seed), "--quiet"], ["calibrate", str(session)]):
            with contextlib.redirect_stdout(sys.stderr):  # stdout carries only the JSON
                code = gtcapture_main(argv)
            if code:
                raise SystemExit(f"bench: gtcapture {argv[0]} {motion} failed")
    return next((session / "trials").iterdir())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trials", nargs="*", help="simulated, calibrated trials (default: simulate one per --motion)")
    ap.add_argument("--motion", action="append", default=None, help="motion to simulate (default: upper-arms)")
    ap.add_argument("--all", action="store_true", help="every procedural motion and every real clip (the issue's bench)")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--models", default="v2,v1",
                    help="comma-separated: v2 (capsules-v2), v2-no-free-space (the same without the free-space "
                         "term), v1 (capsules-v1, slow); default %(default)s")
    ap.add_argument("--v1-trials", type=int, default=1,
                    help="v1 runs on the first this many trials only (the reference; default %(default)s)")
    ap.add_argument("--work", type=Path, default=None,
                    help="keep the simulated sessions here and reuse them in later runs (default: a temporary directory)")
    args = ap.parse_args()
    names = {"v2": "capsules-v2", "v2-no-free-space": "capsules-v2-no-free-space", "v1": "capsules-v1"}
    try:
        models = tuple(names[m] for m in args.models.split(","))
    except KeyError as e:
        raise SystemExit(f"bench: --models takes {', '.join(names)}, got {e}") from None
    load_start = [round(v, 2) for v in os.getloadavg()]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        trials = [Path(t) for t in args.trials]
        motions = [] if trials else (all_motions() if args.all else (args.motion or ["upper-arms"]))
        trials += [simulated_trial(work, m, args.seconds, args.seed) for m in motions]
        for k, path in enumerate(trials):
            run = tuple(m for m in models if m != "capsules-v1" or k < args.v1_trials)
            results.append(bench_trial(Trial.open(str(path)), run))
            print(f"bench: {path.name} done", file=sys.stderr)
    print(json.dumps({"load_average_start": load_start, "load_average_end": [round(v, 2) for v in os.getloadavg()],
                      "seconds": args.seconds, "seed": args.seed,
                      "summary": {m: summary(results, m) for m in models}, "trials": results}, indent=1))


if __name__ == "__main__":
    main()
