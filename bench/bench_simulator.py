"""Simulator benchmark: wall time of a 75 s trial (target ≤ 3 min on the 2-core machine;
reference: the trial's real duration) with the rendering share, and the garment-displacement
error table the paper's baseline sees (T-pose calibration, one IMU per segment, Eq. 2, perfect
orientation filters), next to the paper's Table III.

    .venv/bin/python bench/bench_simulator.py [--seconds 75] [--motion upper-arms] [--no-table]
        [--table-seconds 40] [--table-seeds 2] [--skip-trial]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from fusion.garment import load_garment
from gtcapture.body import BodyDimensions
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


def bench_trial(motion: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "session"
        t0 = time.perf_counter()
        simulate_session(out, SimulationConfig(motion=motion, seconds=seconds, board_poses=3, background_frames=2,
                                               seed=0), progress=False)
        total = time.perf_counter() - t0
        rec = json.loads((out / "truth" / "session.json").read_text())["recordings"]
        trial = rec[f"{motion}-01"]["wall_time_s"]
        n_png = sum(1 for _ in (out / "trials").rglob("*.png"))
    trial_s = sum(trial.values())
    return {"motion": motion, "trial_duration_s": seconds, "trial_wall_s": round(trial_s, 1),
            "trial_wall_over_real": round(trial_s / seconds, 2), "target_wall_s": 180.0,
            "meets_target": trial_s <= 180.0, "phases_s": {k: round(v, 2) for k, v in trial.items()},
            "rendering_share": round(trial.get("depth", 0.0) / trial_s, 3), "depth_frames": n_png,
            "ms_per_depth_frame_wall": round(1000 * trial.get("depth", 0.0) / max(n_png, 1), 1),
            "board_and_background_wall_s": round(total - trial_s, 1)}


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
    args = ap.parse_args()
    result = {}
    if not args.no_table:
        result["baseline_displacement_error"] = bench_table(args.table_seconds, args.table_seeds)
    if not args.skip_trial:
        result["trial"] = bench_trial(args.motion, args.seconds)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
