"""Benchmark of the whiteboard calibration on simulated sessions (Kinect v2 noise and effects).

For each seed: a new camera placement (place_cameras), each camera its own device with the
Kinect v2 effects (gtcapture.sim.sensor_effects; `--without interference,...` switches some off,
`--without all` leaves the noise model alone, `--with multipath` adds it), a board recording of about 30 s
(15 poses, 1 s still, 1 s moving; the holder's hands and body in view), empty-room frames on
even seeds only (odd seeds use the recording's own temporal median); then
- accuracy of T_cam0_cam1 (rotation deg, translation mm) and of the floor (angle deg,
  camera height mm) against truth/extrinsics.json, and how far the calibrated world frame is
  from the simulator's (the same convention: calibration.world);
- runtime of `calibrate_session`, beside two references measured in the same run: the
  recording's duration and one open3d point-to-plane ICP of 20k against 20k points;
- the camera-moved check on trials of empty-room frames: cam1 untouched, rotated 0.5°, moved
  5 mm (random axis / direction), cam0 always untouched.
Prints one JSON object.  Usage: python bench/bench_calibration.py [--seeds 5] [--poses 15]
[--without EFFECTS] [--with multipath] [--no-compensation] [--compensation-albedo A] [--workers 2] [--workdir DIR]  (sessions kept in DIR are reused: only the
calibration and checks run again).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from calibration.calibrate import calibrate_session, write_calibration
from calibration.drift import check_session
from calibration.multipath import MultipathCompensation
from calibration.quality import pair_error
from gtcapture.frames import invert_transform, make_transform, rotation_angle_rad
from gtcapture.layout import Session, read_extrinsics
from gtcapture.sim.board import simulate_background, simulate_board_recording
from gtcapture.sim.kinect import (
    CameraClock,
    DepthCamera,
    kinect_intrinsics,
    place_cameras,
    record_stream,
    studio_cameras,
)
from gtcapture.sim.sensor_effects import EFFECT_NAMES, default_effects


def icp_reference_s(rng: np.random.Generator) -> float:
    """Seconds for one legacy point-to-plane ICP, 20k vs 20k points of a noisy wavy surface."""
    xy = rng.uniform(-1, 1, (20000, 2))
    pts = np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1])])
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    target.estimate_normals()
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts + rng.normal(0, 0.002, pts.shape)))
    t0 = time.perf_counter()
    o3d.pipelines.registration.registration_icp(
        source, target, 0.05, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane())
    return time.perf_counter() - t0


def floor_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(angle between the world up axes seen from the camera (deg), camera height error (mm))."""
    up_est, up_true = T_est[1, :3], T_true[1, :3]
    return (float(np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1)))),
            1000.0 * float(T_est[1, 3] - T_true[1, 3]))


def run_seed(seed: int, n_poses: int, root: Path, without: tuple[str, ...], with_: tuple[str, ...],
             workers: int, compensation: MultipathCompensation | None) -> dict:
    rng = np.random.default_rng(seed)
    intr = kinect_intrinsics("v2")
    T_true = place_cameras(2, rng=rng)
    effects = dataclasses.replace(default_effects("v2", intr), **{n: True for n in with_}).without(*without)
    cameras = studio_cameras(T_true, "v2", rng=np.random.default_rng([seed, 1]), effects=effects)
    path = root / f"seed{seed}"
    t0 = time.perf_counter()
    if (path / "truth" / "board_poses.json").is_file():  # kept from an earlier run (--workdir)
        session = Session.open(path)
        truth = json.loads((path / "truth" / "board_poses.json").read_text())
    else:
        session = Session.create(path, {c: intr for c in T_true})
        if seed % 2 == 0:
            simulate_background(session, cameras, rng, n_frames=10)
        truth = simulate_board_recording(session, cameras, rng, n_poses=n_poses, workers=workers)
    simulate_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = calibrate_session(session, multipath=compensation)
    runtime_s = time.perf_counter() - t0
    if result.passed:  # a failed calibration is reported (its errors, its QA failures) but not written
        write_calibration(session, result, force=True)
    T_true = read_extrinsics(session.truth_dir / "extrinsics.json")
    T = result.T_world_cam
    rotation_error_deg, translation_error_mm = pair_error(T, T_true)
    floors = [floor_errors(T[c], T_true[c]) for c in ("cam0", "cam1")]
    # The world's heading and in-floor origin are conventions (calibration.world); place_cameras
    # follows the same one, so the two worlds should coincide up to calibration error.
    T_truth_world = T_true["cam0"] @ invert_transform(T["cam0"])

    drift = {}
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    moves = {"none": np.eye(4),
             "rot_0.5deg": make_transform(Rotation.from_rotvec(np.deg2rad(0.5) * axis), np.zeros(3)),
             "trans_5mm": make_transform(np.eye(3), 0.005 * direction)}
    for name, T_cam_moved in (moves.items() if result.passed else ()):
        if f"check-{name}" in session.trial_ids():
            trial = session.trial(f"check-{name}")
        else:
            trial = session.create_trial(f"check-{name}")
            for cam, T_wc in T_true.items():
                moved = T_wc @ T_cam_moved if cam == "cam1" else T_wc
                camera = DepthCamera(intr, moved, "v2", effects=effects, device=cameras[cam].device,
                                     other_cameras=cameras[cam].other_cameras)
                record_stream(trial.kinect(cam), camera, CameraClock.random(rng), lambda t: [], 0.5, rng)
        report = {r.camera: r for r in check_session(session, trial_id=trial.trial_id)}
        drift[name] = {"cam1_moved": report["cam1"].moved, "cam0_moved": report["cam0"].moved,
                       "cam1_rotation_deg": round(report["cam1"].rotation_deg, 4),
                       "cam1_translation_mm": round(report["cam1"].translation_mm, 3),
                       "cam0_rotation_deg": round(report["cam0"].rotation_deg, 4),
                       "cam0_translation_mm": round(report["cam0"].translation_mm, 3)}
    return {"seed": seed, "empty_room_frames": seed % 2 == 0, "passed": result.passed,
            "effects_on": list(effects.enabled), "qa_failures": result.qa["failures"],
            "n_poses_paired": result.qa["pairs"]["cam0-cam1"]["n_poses"],
            "rotation_error_deg": rotation_error_deg, "translation_error_mm": translation_error_mm,
            "floor_angle_error_deg": max(f[0] for f in floors),
            "floor_height_error_mm": max(abs(f[1]) for f in floors),
            "world_vs_simulator_deg": float(np.degrees(rotation_angle_rad(T_truth_world))),
            "world_vs_simulator_mm": 1000.0 * float(np.linalg.norm(T_truth_world[:3, 3])),
            "loo_max_offset_mm": result.qa["pairs"]["cam0-cam1"]["leave_one_out"]["max_offset_mm"],
            "runtime_s": runtime_s, "recording_s": truth["duration_s"], "simulate_s": simulate_s,
            "frames_per_camera": result.qa["cameras"]["cam0"]["frames"],
            "icp_20k_reference_s": icp_reference_s(rng), "drift": drift}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--poses", type=int, default=15)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--without", default="", help=f"effects to switch off, comma separated, or 'all' ({EFFECT_NAMES})")
    ap.add_argument("--with", dest="with_", default="", help="effects to switch on beyond the defaults (multipath)")
    ap.add_argument("--compensation-albedo", type=float, default=MultipathCompensation().albedo,
                    help="albedo the calibration's multipath compensation assumes (the simulator's is 0.6)")
    ap.add_argument("--no-compensation", action="store_true", help="calibrate without multipath compensation")
    ap.add_argument("--workers", type=int, default=2, help="processes recording the board (one camera each)")
    ap.add_argument("--workdir", help="keep the simulated sessions here (default: a temporary directory)")
    args = ap.parse_args()
    without = EFFECT_NAMES if args.without == "all" else tuple(n for n in args.without.split(",") if n)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.workdir or tmp)
        with_ = tuple(n for n in args.with_.split(",") if n)
        compensation = None if args.no_compensation else MultipathCompensation(albedo=args.compensation_albedo)
        runs = [run_seed(seed, args.poses, root, without, with_, args.workers, compensation)
                for seed in range(args.first_seed, args.first_seed + args.seeds)]
    summary = {
        "effects_off": list(without),
        "multipath_compensation": None if compensation is None else dataclasses.asdict(compensation),
        "max_rotation_error_deg": max(r["rotation_error_deg"] for r in runs),
        "max_translation_error_mm": max(r["translation_error_mm"] for r in runs),
        "max_floor_angle_error_deg": max(r["floor_angle_error_deg"] for r in runs),
        "max_floor_height_error_mm": max(r["floor_height_error_mm"] for r in runs),
        "max_world_vs_simulator_deg": max(r["world_vs_simulator_deg"] for r in runs),
        "max_world_vs_simulator_mm": max(r["world_vs_simulator_mm"] for r in runs),
        "max_runtime_s": max(r["runtime_s"] for r in runs),
        "runtime_over_recording": max(r["runtime_s"] / r["recording_s"] for r in runs),
        "runtime_over_icp_20k": max(r["runtime_s"] / r["icp_20k_reference_s"] for r in runs),
        "all_passed": all(r["passed"] for r in runs),
        "moves_detected": all(r["drift"][m]["cam1_moved"] for r in runs if r["drift"] for m in ("rot_0.5deg", "trans_5mm")),
        "false_alarms": sum(r["drift"]["none"]["cam1_moved"] + sum(r["drift"][m]["cam0_moved"] for m in r["drift"])
                            for r in runs if r["drift"]),
        "targets": {"rotation_deg": 0.1, "translation_mm": 2.0, "floor_deg": 0.2, "floor_mm": 2.0, "runtime_s": 10.0},
    }
    print(json.dumps({"summary": summary, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
