"""gtcapture batch on a small dataset with 1 and 2 workers: speed-up, per-frame cost of every
stage, the projected wall time of the paper's dataset, and how far the chunked fit is from the
unchunked one.

Prints JSON: wall time of the whole batch on a fresh copy of the dataset with each worker count
(the 1-worker run is the reference measured in the same run; speed-up = its time over the other's;
and the 1-worker run held to one core, a second reference: a worker alone on a 2-core machine
reads its frames ahead on the spare core, so "1 worker" there is more than one core's work),
the load average around each run (the machine may be shared), the tasks' wall seconds and the CPU
seconds of their worker processes (which other load on a shared machine does not inflate, so
wall over CPU shows what the workers waited), each stage's seconds per Kinect
frame (from the 1-worker run's manifest: task time over the trials' frames, or over their length
× 30 Hz for trials without depth; the fit also per frame it fitted, lead-ins and the shape's
frames included), and from them the projected wall time of 215 trials × 75 s at 30 Hz on 1, 8
and 64 workers (ideal division of the work; the fit at the batch's default chunking, whose
chunks make one trial 8 tasks, so 64 workers have work).  With --check-trial it also fits that
trial unchunked (`gtcapture fit`, capsules-v2) and reports the joint-position difference of the
batch's stitched fit from it, and, where the session has the simulator's truth, each one's error
from the true joints at the frames' exposure times.

Without a session it simulates its own dataset, the representative case: 4 trials × 20 s of
arm-swing with both Kinects' depth (the T-pose held 3 s, then the arms lower and swing), calibrated
with the simulator's true extrinsics (calibration is not a batch stage), the subject's shape
stored by `gtcapture fit` of the first trial (as a dataset's subjects are fitted once), fitted in
chunks of 110 frames with a 20-frame lead-in — so each trial has a seam in the middle of the
arms' lowering and others in the swings — and checks its first trial.  Long enough
that the batch's start-up (its imports, the cluster's, the planning) is a small part of the
1-worker run.  A session of your own:

    .venv/bin/gtcapture simulate /tmp/b4 --motion arm-swing --seconds 20 --trials 4 --seed 1 --quiet
    .venv/bin/gtcapture calibrate /tmp/b4
    .venv/bin/python bench/bench_batch.py /tmp/b4 --fit-chunk-frames 110 --fit-overlap-frames 20 \
        --check-trial arm-swing-01
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from eval.evaluate import GroundTruth
from gtcapture.bvh_parse import read_bvh
from gtcapture.cli.batch_timeline import timeline_summary
from gtcapture.cli.chunked_fit import DEFAULT_CHUNK_FRAMES, DEFAULT_OVERLAP_FRAMES, plan_chunks
from gtcapture.fit.tracking import SHAPE_WINDOW_S
from gtcapture.tables import read_csv_numeric

ROOT = Path(__file__).resolve().parents[1]
PAPER_TRIALS, PAPER_TRIAL_S, KINECT_HZ = 215, 75.0, 30.0


def run_batch(session: Path, workers: int, extra: list[str], cores: set[int] | None = None) -> dict:
    """One batch run on a session copy; cores: the CPUs it (and its workers) may use, default all."""
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "gtcapture", "batch", str(session), "--workers", str(workers),
                           "--quiet", *extra], cwd=ROOT, check=False, capture_output=True, text=True,
                          preexec_fn=None if cores is None else lambda: os.sched_setaffinity(0, cores))
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"batch failed:\n{proc.stderr}")
    manifest = json.loads(max((session / "batch").glob("manifest-*.json")).read_text())
    stages = [e for t in manifest["trials"].values() for e in t["stages"].values()]
    task_s = sum(e["seconds"] or 0.0 for e in stages)
    return {"workers": workers, "cores": sorted(cores) if cores else "all", "wall_s": round(wall, 2),
            "task_s": round(task_s, 2),
            "task_cpu_s": round(sum(e["cpu_seconds"] or 0.0 for e in stages), 2),
            # per stage, so that what more CPU the tasks cost beside another worker shows where
            "task_cpu_s_per_stage": {name: round(sum(t["stages"][name]["cpu_seconds"] or 0.0
                                                     for t in manifest["trials"].values() if name in t["stages"]), 2)
                                     for name in dict.fromkeys(n for t in manifest["trials"].values()
                                                               for n in t["stages"])},
            # what the wall time holds beyond the tasks' work divided over the workers: start-up of
            # the batch and its cluster, planning, idle workers, the tables and the manifest
            "wall_beyond_tasks_s": round(wall - task_s / workers, 2),
            # where the seconds went: the client's phases, the cluster's start beside them, each
            # worker's busy and idle seconds between the first task's start and the last's end
            "timeline": timeline_summary(manifest["timeline"], wall), "loadavg_1_5_15_before": load_before,
            "loadavg_1_5_15_after": os.getloadavg(), "summary": proc.stderr.strip().splitlines()[-1]}


def stage_costs(session: Path) -> dict:
    """Seconds of every stage's tasks (the 1-worker run's manifest) per Kinect frame of the trials,
    and the fit's per frame it fitted (plan_chunks' chunks with their lead-ins, and the frames
    the subject's shape was fitted to)."""
    manifest = json.loads(max((session / "batch").glob("manifest-*.json")).read_text())
    seconds: dict[str, float] = {}
    cpu_seconds: dict[str, float] = {}
    frames = fitted = 0
    for entry in manifest["trials"].values():
        trial = session / "trials" / entry["trial_id"]
        frames_csv = trial / "kinect" / "cam0" / "frames.csv"
        if frames_csv.is_file():
            n = sum(1 for _ in frames_csv.open()) - 1
            frames += n
            fit = entry["stages"]["fit"]["settings"]
            made = json.loads((trial / "trial.json").read_text())["provenance"]["gt/skeleton.bvh"]["settings"]
            fitted += fitted_frames(n, fit["chunk_frames"], fit["overlap_frames"], made["shape"] == "fitted")
        else:  # no depth: the Kinect frames the trial's length would have
            meta = json.loads((trial / "trial.json").read_text())
            frames += round(meta["seconds"] * meta.get("rates", {}).get("kinect", KINECT_HZ))
        for stage, e in entry["stages"].items():
            seconds[stage] = seconds.get(stage, 0.0) + (e["seconds"] or 0.0)
            cpu_seconds[stage] = cpu_seconds.get(stage, 0.0) + (e["cpu_seconds"] or 0.0)
    out = {"frames": frames, "stage_s": {k: round(v, 2) for k, v in seconds.items()},
           "stage_cpu_s": {k: round(v, 2) for k, v in cpu_seconds.items()},
           "stage_s_per_frame": {k: v / frames for k, v in seconds.items()}}
    if fitted:
        out["fitted_frames"] = fitted
        out["fit_s_per_fitted_frame"] = seconds["fit"] / fitted
    return out


def fitted_frames(n_frames: int, chunk_frames: int, overlap_frames: int, shape_fitted: bool) -> int:
    """Frames the batch fits for a trial of n_frames: its chunks with their lead-ins, and, when
    the subject's shape was not stored, the first SHAPE_WINDOW_S of frames for the shape."""
    chunks = plan_chunks(n_frames, chunk_frames, overlap_frames)
    shape = min(n_frames, round(SHAPE_WINDOW_S * KINECT_HZ) + 1) if shape_fitted else 0
    return sum(len(c.frames) for c in chunks) + shape


def truth_errors_mm(session: Path, trial_id: str, skeleton_bvh: Path) -> dict | None:
    """Mean, p95 and max joint position error (mm) of a fit's gt/skeleton.bvh from the simulator's
    true motion at the fit's frame times (its gt/confidence.csv beside it); None without truth."""
    from bench_skeleton_fit import _truth_at

    truth_path = session / "truth" / trial_id / "motion.bvh"
    if not truth_path.is_file():
        return None
    t0 = float(json.loads((session / "trials" / trial_id / "trial.json").read_text())["t_start_host_s"])
    t_s = read_csv_numeric(skeleton_bvh.with_name("confidence.csv"), required=("t_host_s",))["t_host_s"]
    fit = GroundTruth.from_bvh(read_bvh(skeleton_bvh), 0.0)
    seen = np.isfinite(t_s)
    e_mm = 1000 * np.linalg.norm(fit.positions_m[seen] - _truth_at(read_bvh(truth_path), t0, t_s[seen])[0], axis=-1)
    worst = e_mm.max(axis=1)
    return {"mean": round(float(e_mm.mean()), 2), "p95": round(float(np.percentile(e_mm, 95)), 1),
            "max": round(float(e_mm.max()), 1), "frames_over_10cm": int((worst > 100).sum())}


def chunk_check(session: Path, trial_id: str) -> dict:
    """Unchunked `gtcapture fit` of the trial against the batch's stitched gt/skeleton.bvh, and
    both against the truth."""
    trial = session / "trials" / trial_id
    chunked = GroundTruth.from_bvh(read_bvh(trial / "gt" / "skeleton.bvh"), 0.0)
    settings = json.loads((trial / "trial.json").read_text())["provenance"]["gt/skeleton.bvh"]["settings"]
    whole = Path(tempfile.mkdtemp()) / "s"
    shutil.copytree(session, whole)
    proc = subprocess.run([sys.executable, "-m", "gtcapture", "fit", str(whole / "trials" / trial_id), "--force",
                           "--quiet"], cwd=ROOT, check=False, capture_output=True, text=True)
    if proc.returncode:
        sys.exit(f"fit failed:\n{proc.stderr}")
    unchunked = GroundTruth.from_bvh(read_bvh(whole / "trials" / trial_id / "gt" / "skeleton.bvh"), 0.0)
    d_mm = 1000 * np.linalg.norm(chunked.positions_m - unchunked.positions_m, axis=-1)
    worst = d_mm.max(axis=1)
    errors = {"chunked": truth_errors_mm(session, trial_id, trial / "gt" / "skeleton.bvh"),
              "unchunked": truth_errors_mm(whole, trial_id, whole / "trials" / trial_id / "gt" / "skeleton.bvh")}
    shutil.rmtree(whole.parent)
    return {"trial": trial_id, "chunk_frames": settings["chunk_frames"], "overlap_frames": settings["overlap_frames"],
            "seam_mm": settings["seam_mm"], "mean_joint_difference_mm": float(d_mm.mean()),
            "p95_joint_difference_mm": float(np.percentile(d_mm, 95)), "max_joint_difference_mm": float(d_mm.max()),
            "frames_differing_over_2cm": np.flatnonzero(worst > 20).tolist(),
            "error_from_truth_mm": errors if errors["chunked"] else None}


def fresh_copy(session: Path, copy: Path) -> Path:
    """A copy of the session without its batch manifests and evaluation tables."""
    shutil.copytree(session, copy)
    for generated in ("batch", "eval"):
        shutil.rmtree(copy / generated, ignore_errors=True)
    return copy


def simulate_dataset(out: Path) -> None:
    """The representative dataset (module docstring): 4 trials × 20 s of arm-swing with depth, the
    subject's shape stored from the first trial's held start."""
    from gtcapture.sim.session import SimulationConfig, simulate_session

    session = simulate_session(out, SimulationConfig(motion="arm-swing", seconds=20.0, trials=4, seed=1,
                                                     board_poses=3), progress=False)
    shutil.copy(out / "truth" / "extrinsics.json", out / "calibration.json")
    first = session.trial(min(session.trial_ids()))
    subprocess.run([sys.executable, "-m", "gtcapture", "fit", str(first.path), "--quiet"], cwd=ROOT, check=True,
                   stdout=sys.stderr)
    for output in (first.skeleton_path, first.confidence_path):  # the batch makes the ground truth
        output.unlink()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path, nargs="?",
                    help="a calibrated session (copied, never changed); default: the representative dataset")
    ap.add_argument("--workers", default="1,2", help="worker counts to compare (default 1,2)")
    ap.add_argument("--fit-chunk-frames", type=int, default=None)
    ap.add_argument("--fit-overlap-frames", type=int, default=None)
    ap.add_argument("--check-trial", help="also compare this trial's chunked fit with an unchunked one")
    ap.add_argument("--one-core-reference", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the batch with 1 worker held to one core (default on)")
    args = ap.parse_args()
    load_start = os.getloadavg()
    simulated_s = None
    if args.session is None:  # `make bench`: the representative dataset, simulated here
        args.session = Path(tempfile.mkdtemp(prefix="bench_batch_")) / "s"
        print(f"simulating {args.session} …", file=sys.stderr)
        t0 = time.perf_counter()
        simulate_dataset(args.session)
        simulated_s = round(time.perf_counter() - t0, 1)
        args.fit_chunk_frames = args.fit_chunk_frames or 110
        args.fit_overlap_frames = args.fit_overlap_frames or 20
        args.check_trial = args.check_trial or min(p.name for p in (args.session / "trials").iterdir())
    extra = []
    if args.fit_chunk_frames is not None:
        extra += ["--fit-chunk-frames", str(args.fit_chunk_frames)]
    if args.fit_overlap_frames is not None:
        extra += ["--fit-overlap-frames", str(args.fit_overlap_frames)]
    runs, costs, check, one_core = [], None, None, None
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(w) for w in args.workers.split(",")):
            copy = fresh_copy(args.session, Path(tmp) / f"w{n}")
            print(f"batch with {n} workers …", file=sys.stderr)
            runs.append(run_batch(copy, n, extra))
            if costs is None:
                costs = stage_costs(copy)
                if args.check_trial:
                    check = chunk_check(copy, args.check_trial)
        if args.one_core_reference and hasattr(os, "sched_setaffinity"):
            print("batch with 1 worker on one core …", file=sys.stderr)
            one_core = run_batch(fresh_copy(args.session, Path(tmp) / "one-core"), 1, extra, cores={0})
    paper_frames = PAPER_TRIALS * PAPER_TRIAL_S * KINECT_HZ
    per_frame = dict(costs["stage_s_per_frame"])
    if "fit_s_per_fitted_frame" in costs:  # the fit at the default chunking of a 75 s trial
        n = round(PAPER_TRIAL_S * KINECT_HZ)
        per_frame["fit"] = costs["fit_s_per_fitted_frame"] * fitted_frames(n, DEFAULT_CHUNK_FRAMES,
                                                                           DEFAULT_OVERLAP_FRAMES, False) / n
    out = {
        "dataset": str(args.session), "trials": len(list((args.session / "trials").iterdir())),
        "simulated_s": simulated_s, "cpu_count": os.cpu_count(), "loadavg_1_5_15_at_start": load_start, "runs": runs,
        "speedup": {f"{r['workers']}_vs_{runs[0]['workers']}": round(runs[0]["wall_s"] / r["wall_s"], 3)
                    for r in runs[1:]},
        "reference": f"the {runs[0]['workers']}-worker run of the same dataset, measured in the same run",
        # the same 1-worker batch held to one core (its read-ahead threads included): how the
        # batch scales from one core to the machine, beside the speed-up over a 1-worker run that
        # spreads its read-ahead over the spare cores
        "one_core_run": one_core,
        "speedup_over_one_core": None if one_core is None else
        {f"{r['workers']}_workers": round(one_core["wall_s"] / r["wall_s"], 3) for r in runs},
        **costs,
        "paper_trial_s_per_frame": per_frame,
        "projected_paper_dataset_h": {str(n): round(sum(per_frame.values()) * paper_frames / n / 3600, 2)
                                      for n in (1, 8, 64)},
        "projection": f"{PAPER_TRIALS} trials × {PAPER_TRIAL_S:.0f} s × {KINECT_HZ:.0f} Hz = "
                      f"{paper_frames:.0f} frames "
                      "at the summed per-frame cost of the stages (the fit's per fitted frame, at the default "
                      f"chunks of {DEFAULT_CHUNK_FRAMES} frames with {DEFAULT_OVERLAP_FRAMES}-frame lead-ins), "
                      "divided evenly over the workers",
        "chunked_vs_unchunked_fit": check,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
