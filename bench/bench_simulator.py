"""Simulator benchmark: wall time of a 75 s trial (target ≤ 3 min on the 2-core machine;
reference: the trial's real duration) with the rendering share; whole sessions as `gtcapture
simulate` writes them (the board recording, the empty room, one trial), each calibrated and
checked against the truth; and the garment-displacement error table the paper's baseline sees
(T-pose calibration, one IMU per segment, Eq. 2, perfect orientation filters), next to the
paper's Table III.

    .venv/bin/python bench/bench_simulator.py [--seconds 75] [--motion upper-arms] [--no-table]
        [--table-seconds 40] [--table-seeds 2] [--skip-trial] [--sessions 20:0,4:0,4:1] [--baseline REV]

--sessions: SECONDS:SEED trials simulated with the defaults of `gtcapture simulate` (the demo
runs 20 s, seed 0): wall time of the board recording, the empty room and the trial, the board
recording's milliseconds per frame beside the trial's in the same run (its reference), then
`calibrate_session` on the session: T_cam0_cam1's rotation / translation error against
truth/extrinsics.json, cam0's height error and the QA.  '' = none.
Before each session, `reference_s`: the wall seconds of a fixed CPU load (sorting random numbers),
the machine's speed at that moment on a shared machine.

--baseline REV: each session is simulated and calibrated first by the code at git revision REV
(this repository's, extracted to a temporary directory and run by its own bench_simulator.py in
a subprocess), then by this code, one after the other: "before" and "after" side by side with
their references, the ratios after / before of the board recording's and the trial's wall
time and of the session's CPU time, and the change of every calibration figure.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from calibration.calibrate import calibrate_session
from calibration.quality import pair_error
from fusion.garment import load_garment
from gtcapture.body import BodyDimensions
from gtcapture.layout import read_extrinsics
from gtcapture.sim.garment import baseline_joint_errors, simulate_garment
from gtcapture.sim.programs import MOTION_TYPES, procedural_motion
from gtcapture.sim.session import SimulationConfig, simulate_session

# Xiao & Zarar, Table III: mean estimation error, norm of Euler angle (deg), PAPER_JOINTS order.
PAPER_TABLE_III = {
    "upper-arms": [8.7655, 11.544, 45.611, 47.165, 55.509, 37.146, 8.7738, 4.792, 5.6409, 8.5375, 12.792, 11.433],
    "lower-arms": [5.9076, 9.3416, 24.241, 53.602, 21.485, 45.103, 6.7996, 4.2821, 3.8721, 8.0608, 14.192, 11.61],
    "arm-swing": [7.1241, 13.171, 35.044, 45.901, 32.43, 31.499, 7.3654, 5.4035, 5.8525, 8.4775, 15.635, 13.137],
    "boxing": [9.9247, 15.929, 33.679, 50.91, 43.939, 42.817, 11.162, 6.1338, 5.5107, 11.533, 12.635, 11.122],
    "walking": [8.5368, 13.814, 27.774, 38.49, 32.475, 31.875, 16.76, 18.161, 14.535, 13.827, 22.365, 18.115],
}


ROOT = Path(__file__).resolve().parents[1]
# What --baseline compares: the timings (after / before) and the calibration figures (after − before).
TIMINGS = ("board_wall_s", "trial_wall_s", "simulate_wall_s", "simulate_cpu_s")
CALIBRATION = ("T_cam0_cam1_error_deg", "T_cam0_cam1_error_mm", "cam0_height_error_mm", "poses_paired", "score_mm")


def reference_s() -> float:
    """Wall seconds of a fixed CPU load: sorting 2 M random float64 numbers five times."""
    values = np.random.default_rng(0).random(2_000_000)
    t0 = time.perf_counter()
    for _ in range(5):
        np.sort(values)
    return round(time.perf_counter() - t0, 3)


def _count_png(path: Path) -> int:
    return sum(1 for _ in path.rglob("*.png"))


def bench_trial(motion: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "session"
        t0 = time.perf_counter()
        simulate_session(out, SimulationConfig(motion=motion, seconds=seconds, board_poses=3, background_frames=2,
                                               seed=0), progress=False)
        total = time.perf_counter() - t0
        rec = json.loads((out / "truth" / "session.json").read_text())["recordings"]
        trial = rec[f"{motion}-01"]["wall_time_s"]
        n_png = _count_png(out / "trials")
    trial_s = sum(trial.values())
    return {"motion": motion, "trial_duration_s": seconds, "trial_wall_s": round(trial_s, 1),
            "trial_wall_over_real": round(trial_s / seconds, 2), "target_wall_s": 180.0,
            "meets_target": trial_s <= 180.0, "phases_s": {k: round(v, 2) for k, v in trial.items()},
            "rendering_share": round(trial.get("depth", 0.0) / trial_s, 3), "depth_frames": n_png,
            "ms_per_depth_frame_wall": round(1000 * trial.get("depth", 0.0) / max(n_png, 1), 1),
            "board_and_background_wall_s": round(total - trial_s, 1)}


def _cpu_s() -> float:
    """CPU seconds of this process and of its finished child processes (the render workers)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def bench_session(seconds: float, seed: int) -> dict:
    """One session with `gtcapture simulate`'s defaults and a `seconds` trial of upper-arms:
    wall time per recording and the CPU time of the whole (less sensitive to a shared
    machine's load), then its calibration against the truth."""
    reference = reference_s()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "session"
        t0, cpu0 = time.perf_counter(), _cpu_s()
        session = simulate_session(out, SimulationConfig(motion="upper-arms", seconds=seconds, seed=seed),
                                   progress=False)
        total_s, cpu_s = time.perf_counter() - t0, _cpu_s() - cpu0
        rec = json.loads((out / "truth" / "session.json").read_text())["recordings"]
        trial_s = sum(rec["upper-arms-01"]["wall_time_s"].values())
        board_s = rec["board"]["wall_time_s"]
        n_board, n_trial = _count_png(out / "calibration" / "board"), _count_png(out / "trials")
        t0 = time.perf_counter()
        result = calibrate_session(session)
        calibrate_s = time.perf_counter() - t0
        true = read_extrinsics(session.truth_dir / "extrinsics.json", session.camera_names)
    est = result.T_world_cam
    error_deg, error_mm = pair_error(est, true)
    pair = next(iter(result.qa["pairs"].values()))
    return {"trial_s": seconds, "seed": seed, "reference_s": reference,
            "simulate_wall_s": round(total_s, 1), "simulate_cpu_s": round(cpu_s, 1),
            "board_wall_s": round(board_s, 1), "board_duration_s": rec["board"]["duration_s"],
            "board_frames": n_board, "board_ms_per_frame": round(1000 * board_s / n_board, 1),
            "trial_depth_ms_per_frame": round(1000 * rec["upper-arms-01"]["wall_time_s"]["depth"] / n_trial, 1),
            "trial_wall_s": round(trial_s, 1), "rest_wall_s": round(total_s - board_s - trial_s, 1),
            "board_share": round(board_s / total_s, 3), "calibrate_wall_s": round(calibrate_s, 1),
            "T_cam0_cam1_error_deg": round(error_deg, 4), "T_cam0_cam1_error_mm": round(error_mm, 2),
            "cam0_height_error_mm": round(1000 * float(est["cam0"][1, 3] - true["cam0"][1, 3]), 2),
            "qa_passed": result.passed, "poses_paired": pair["n_poses"],
            "score_mm": round(float(result.qa["score_mm"]), 3)}


def extract_revision(rev: str, into: Path) -> Path:
    """This repository's files at git revision rev, written under `into`; returns that directory."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as archive:
        archive.extractall(into, filter="data")
    return into


def baseline_session(code: Path, seconds: float, seed: int) -> dict:
    """`bench_session` as the code in directory `code` (an `extract_revision`) measures it,
    with this bench's `reference_s` measured before it."""
    reference = reference_s()
    proc = subprocess.run([sys.executable, str(code / "bench" / "bench_simulator.py"), "--no-table", "--skip-trial",
                           "--sessions", f"{seconds}:{seed}"], cwd=code, env={**os.environ, "PYTHONPATH": str(code)},
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"the baseline's bench_simulator.py failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
    return {**json.loads(proc.stdout)["sessions"][0], "reference_s": reference}


def compare_sessions(before: dict, after: dict) -> dict:
    """The session before and after side by side: timing ratios after / before, calibration
    changes after − before (and whether QA passes in each)."""
    return {"trial_s": after["trial_s"], "seed": after["seed"], "before": before, "after": after,
            "after_over_before": {k: round(after[k] / before[k], 3) for k in (*TIMINGS, "reference_s")},
            "calibration_change": {k: round(after[k] - before[k], 4) for k in CALIBRATION},
            "qa_passed_before_after": [before["qa_passed"], after["qa_passed"]]}


def bench_table(seconds: float, seeds: int) -> dict:
    garment = load_garment()
    out = {}
    for kind in MOTION_TYPES:
        rows = []
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            dims = BodyDimensions(float(rng.uniform(1.6, 1.9)))
            start = (0.0, -1.0) if kind == "walking" else (0.0, 0.0)
            m = procedural_motion(kind, dims=dims, seconds=seconds, rng=rng, start_world_m=start)
            truth = simulate_garment(m, garment, np.random.default_rng(100 + seed))
            e = baseline_joint_errors(truth, garment)
            rows.append([v["euler_norm_deg"] for v in e.values()])
        ours = np.mean(rows, axis=0)
        paper = np.array(PAPER_TABLE_III[kind])
        names = list(e)
        out[kind] = {"ours_euler_norm_deg": dict(zip(names, np.round(ours, 1).tolist())),
                     "paper_table_iii_deg": dict(zip(names, np.round(paper, 1).tolist())),
                     "ratio_ours_over_paper": dict(zip(names, np.round(ours / paper, 2).tolist()))}
    upper = [j for j in names if "shoulder" in j or "forearm" in j]
    lower = [j for j in names if j not in upper]
    all_ours = {k: v["ours_euler_norm_deg"] for k, v in out.items()}
    summary = {"upper_limbs_range_deg": [min(min(v[j] for j in upper) for v in all_ours.values()),
                                         max(max(v[j] for j in upper) for v in all_ours.values())],
               "torso_head_legs_range_deg": [min(min(v[j] for j in lower) for v in all_ours.values()),
                                             max(max(v[j] for j in lower) for v in all_ours.values())],
               "paper_upper_limbs_range_deg": _paper_range(names, upper),
               "paper_torso_head_legs_range_deg": _paper_range(names, lower),
               "trial_seconds": seconds, "seeds": seeds}
    return {"per_motion": out, "summary": summary}


def _paper_range(names: list[str], joints: list[str]) -> list[float]:
    """[min, max] of the paper's Table III over all motions for the given joints."""
    cols = [names.index(j) for j in joints]
    values = np.array(list(PAPER_TABLE_III.values()))[:, cols]
    return [float(values.min()), float(values.max())]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=75.0)
    ap.add_argument("--motion", default="upper-arms", choices=MOTION_TYPES)
    ap.add_argument("--table-seconds", type=float, default=40.0)
    ap.add_argument("--table-seeds", type=int, default=2)
    ap.add_argument("--no-table", action="store_true")
    ap.add_argument("--skip-trial", action="store_true")
    ap.add_argument("--sessions", default="20:0,4:0,4:1", help="SECONDS:SEED,... sessions to simulate and calibrate")
    ap.add_argument("--baseline", metavar="REV", help="git revision whose code simulates each session first")
    args = ap.parse_args()
    result = {"load_average_at_start": list(os.getloadavg())}
    if not args.no_table:
        result["baseline_displacement_error"] = bench_table(args.table_seconds, args.table_seeds)
    if not args.skip_trial:
        result["trial"] = bench_trial(args.motion, args.seconds)
    sessions = [(float(sec), int(seed)) for sec, seed in (item.split(":") for item in args.sessions.split(","))
                ] if args.sessions else []
    if args.baseline:
        import gtcapture

        if not Path(gtcapture.__file__).resolve().is_relative_to(ROOT):
            raise SystemExit(f"--baseline compares with this checkout's code, but gtcapture is imported from "
                             f"{Path(gtcapture.__file__).parent}; run with PYTHONPATH={ROOT}")
        result["baseline"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.baseline], capture_output=True,
                                            text=True, check=True).stdout.strip()
        with tempfile.TemporaryDirectory() as tmp:
            code = extract_revision(args.baseline, Path(tmp))
            result["sessions"] = [compare_sessions(baseline_session(code, sec, seed), bench_session(sec, seed))
                                  for sec, seed in sessions]
    elif sessions:
        result["sessions"] = [bench_session(sec, seed) for sec, seed in sessions]
    result["load_average_at_end"] = list(os.getloadavg())
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
