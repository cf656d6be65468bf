"""Gather a trial's recording from its files: the I/O edge in front of eval.rerun_log.

Rates and density (the size budget, `bench/bench_rrd_size.py` measures it): skeletons, IMU
axes and errors at the Kinect rate (RECORDING_RATE_HZ); each camera's cloud at CLOUD_RATE_HZ,
every CLOUD_STRIDE_PX-th pixel in both directions around the person (within PERSON_MARGIN_M of
the ground truth's joints) and every BACKGROUND_STRIDE_PX-th pixel elsewhere (floor, walls),
so the fit can be judged against a dense body at a fraction of the bytes; each depth image
decimated by IMAGE_STRIDE_PX and stored as 16-bit PNG at CLOUD_RATE_HZ.  IR distances at
IR_RATE_HZ.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from eval.alignment import resample_rotations
from eval.evaluate import GroundTruth, estimate_skeleton
from eval.report import JOINT_LABELS, TrialErrors
from eval.rerun_log import (
    CAMERA_COLOR_NAMES,
    CAMERA_COLORS,
    ERROR_COLORMAP,
    ERROR_COLORMAP_SPAN,
    ERROR_RANGE_DEG,
    GT_COLOR,
    SESSION_APPLICATION_ID,
    TRUTH_COLOR,
    CameraTrack,
    CapsuleTrack,
    ImuTrack,
    Series,
    SkeletonTrack,
    TrialRecording,
    bone_errors_deg,
    error_colors,
    write_trial_recording,
)
from eval.rerun_log import write_recording as write_recording_file
from eval.viewer_blueprint import ERROR_GROUPS, error_group, session_blueprint, trial_blueprint
from fusion.garment import Garment
from gtcapture import layout
from gtcapture.body import PAPER_JOINTS, SEGMENT_LABELS, SEGMENTS, BodyDimensions
from gtcapture.bvh import forward_kinematics
from gtcapture.camera import CameraIntrinsics, depth_to_points
from gtcapture.errors import FormatError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw
from gtcapture.stage_files import read_confidence_csv

RECORDING_RATE_HZ = 30.0
CLOUD_RATE_HZ = 10.0
CLOUD_STRIDE_PX = 3
BACKGROUND_STRIDE_PX = 9  # a multiple of CLOUD_STRIDE_PX
PERSON_MARGIN_M = 0.25
IMAGE_STRIDE_PX = 2
IR_RATE_HZ = 25.0
SESSION_RRD = "session.rrd"  # SESSION/session.rrd: the session's Table III

# Colours of the error series: one family per group.
_GROUP_COLORS = {
    "torso_head": [(80, 160, 255), (40, 90, 200)],
    "arms": [(255, 170, 60), (230, 110, 30), (255, 90, 120), (200, 40, 80)],
    "legs": [(190, 140, 255), (140, 90, 230), (100, 50, 180), (230, 180, 255), (170, 120, 240), (120, 70, 200)],
}


@dataclass(frozen=True)
class Displacement:
    """Sensor mountings over the trial: t_s (M,) s trial clock, q_seg_imu (M, I, 4) xyzw
    (`eval.evaluate.displacement_series`), q_seg_imu_calib (I, 4) the T-pose calibration."""

    t_s: np.ndarray
    q_seg_imu: np.ndarray
    q_seg_imu_calib: np.ndarray


def recording_frames(gt: GroundTruth, err: TrialErrors, rate_hz: float = RECORDING_RATE_HZ) -> np.ndarray:
    """Indices of the ground-truth frames the recording shows: ≈ rate_hz, from the first to the
    last frame with a garment estimate (so the recording's ends show both skeletons)."""
    step = max(1, int(round(1.0 / (gt.bvh.frame_time_s * rate_hz))))
    ok = np.flatnonzero(np.all(np.isfinite(err.q_est), axis=(1, 2)))
    first, last = (ok[0], ok[-1]) if len(ok) else (0, len(gt.t_s) - 1)
    return np.arange(first, last + 1, step)


def decimated_intrinsics(intr: CameraIntrinsics, stride: int) -> CameraIntrinsics:
    """The camera model of image[::stride, ::stride]: pixel (u, v) there is (stride·u, stride·v)."""
    return CameraIntrinsics(-(-intr.width // stride), -(-intr.height // stride), intr.fx / stride, intr.fy / stride,
                            intr.cx / stride, intr.cy / stride, intr.distortion, intr.depth_scale_m, intr.model)


def person_dense_cloud(depth_raw: np.ndarray, intr: CameraIntrinsics, T_world_cam: np.ndarray,
                       joints_world_m: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) m of a depth image: every CLOUD_STRIDE_PX-th pixel inside the
    box of the joints (J, 3) world m grown by PERSON_MARGIN_M, every BACKGROUND_STRIDE_PX-th outside."""
    points_cam, index = depth_to_points(depth_raw, intr, stride=CLOUD_STRIDE_PX)
    width = -(-intr.width // CLOUD_STRIDE_PX)
    every = BACKGROUND_STRIDE_PX // CLOUD_STRIDE_PX
    on_grid = ((index // width) % every == 0) & ((index % width) % every == 0)
    ok = np.isfinite(joints_world_m).all(axis=1)
    if not ok.any():
        return points_cam[on_grid]
    lo = joints_world_m[ok].min(axis=0) - PERSON_MARGIN_M
    hi = joints_world_m[ok].max(axis=0) + PERSON_MARGIN_M
    world = points_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    near = np.all((world >= lo) & (world <= hi), axis=1)
    return points_cam[near | on_grid]


def camera_tracks(trial: layout.Trial, t_s: np.ndarray, joints_world_m: np.ndarray) -> dict[str, CameraTrack]:
    """Clouds and depth images of every recorded camera at CLOUD_RATE_HZ over t_s (F,) s, trial
    clock, with the ground truth's joints (F, J, 3) world m at those times (the person's place);
    {} when the session has no extrinsics (calibration.json, or the simulator's truth)."""
    session = trial.session
    extrinsics_path = session.calibration_path if session.calibration_path.is_file() \
        else session.truth_dir / "extrinsics.json"
    if not extrinsics_path.is_file():
        return {}
    T_world = layout.read_extrinsics(extrinsics_path, session.camera_names)
    step = max(1, int(round(RECORDING_RATE_HZ / CLOUD_RATE_HZ)))
    t_cloud, joints = t_s[::step], joints_world_m[::step]
    tracks = {}
    for k, cam in enumerate(session.camera_names):
        stream = trial.kinect(cam)
        if not stream.frames_path.is_file():
            continue
        intr = session.intrinsics(cam)
        points, images = [], []
        for f, joints_f in zip(stream.frames().nearest_to_host_time(t_cloud)[0], joints):
            depth = stream.read_frame(int(f))
            points.append(person_dense_cloud(depth, intr, T_world[cam], joints_f))
            ok, png = cv2.imencode(".png", np.ascontiguousarray(depth[::IMAGE_STRIDE_PX, ::IMAGE_STRIDE_PX]))
            if not ok:
                raise FormatError("depth frame could not be encoded as PNG", source=str(stream.frame_path(int(f))))
            images.append(png.tobytes())
        tracks[cam] = CameraTrack(T_world[cam], t_cloud, points, images, decimated_intrinsics(intr, IMAGE_STRIDE_PX),
                                  CAMERA_COLORS[k % len(CAMERA_COLORS)])
    return tracks


def imu_track(gt: GroundTruth, frames: np.ndarray, lag_s: float, disp: Displacement, garment: Garment,
              dims: BodyDimensions) -> ImuTrack:
    """The IMUs on the ground-truth body at frames: nominal positions on their segments, axes as
    calibrated at the T-pose and as recovered (displacement series shifted by the lag)."""
    names = list(gt.bvh.skeleton.names)
    positions, R_world = forward_kinematics(gt.bvh)
    positions, R_world = positions[frames], R_world[frames]
    seg = np.array([names.index(m.segment) for m in garment.imus])
    p_seg = garment.nominal_positions_seg(dims)
    R_ws = R_world[:, seg]  # (F, I, 3, 3)
    p_world = positions[:, seg] + np.einsum("fiab,ib->fia", R_ws, p_seg)
    R_mount = R_ws @ _matrices(disp.q_seg_imu_calib)[None]
    t_imu = gt.t_s[frames] + lag_s  # the garment's sample that shows this ground-truth frame
    q_est = resample_rotations(disp.t_s, disp.q_seg_imu, t_imu)
    return ImuTrack(p_world, R_mount, R_ws @ _matrices(q_est))


def _matrices(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw → (..., 3, 3), NaN where the quaternion is NaN."""
    ok = np.all(np.isfinite(q_xyzw), axis=-1)
    R = Rotation.from_quat(np.where(ok[..., None], q_xyzw, [0.0, 0.0, 0.0, 1.0]).reshape(-1, 4)).as_matrix()
    R = R.reshape(*q_xyzw.shape[:-1], 3, 3)
    R[~ok] = np.nan
    return R


def displacement_series_deg(disp: Displacement, garment: Garment) -> list[Series]:
    """Per segment, the mean geodesic displacement (degrees) of its IMUs from the T-pose mounting."""
    delta = quat_multiply_xyzw(disp.q_seg_imu, quat_conjugate_xyzw(disp.q_seg_imu_calib)[None])  # NaN stays NaN
    angle_deg = np.degrees(2.0 * np.arccos(np.clip(np.abs(delta[..., 3]), 0.0, 1.0)))
    out = []
    for seg in SEGMENTS:
        ids = [m.id for m in garment.imus_on_segment(seg)]
        if ids and np.isfinite(angle_deg[:, ids]).any():
            finite = np.isfinite(angle_deg[:, ids])
            n = finite.sum(axis=1)
            values = np.where(n > 0, np.where(finite, angle_deg[:, ids], 0.0).sum(axis=1) / np.maximum(n, 1), np.nan)
            out.append(Series(f"displacement/{seg}", SEGMENT_LABELS[seg], disp.t_s, values))
    return out


def error_series(t_s: np.ndarray, errors_deg: np.ndarray) -> list[Series]:
    """The 12 joint errors (F, 12) degrees as errors/<group>/<joint>, coloured by group."""
    used = {g: 0 for g in ERROR_GROUPS}
    out = []
    for k, label in enumerate(JOINT_LABELS):
        g = error_group(label.lower())
        color = _GROUP_COLORS[g][used[g] % len(_GROUP_COLORS[g])]
        used[g] += 1
        out.append(Series(f"errors/{g}/{label.replace(' ', '_')}", label, t_s, errors_deg[:, k], color, 2.0))
    return out


def confidence_series(trial: layout.Trial) -> list[Series]:
    """The fit's per-frame confidence from gt/confidence.csv: inlier share (%) and mean residual (mm)."""
    if not trial.confidence_path.is_file():
        return []
    conf = read_confidence_csv(trial.confidence_path)
    missing = [c for c in ("inlier_fraction", "mean_residual_mm") if c not in conf]
    if missing:
        raise FormatError(f"missing columns {missing}", source=str(trial.confidence_path))
    t = conf["t_host_s"]
    return [Series("fit/inliers", "points within 3 cm of the body (%)", t, 100.0 * conf["inlier_fraction"],
                   (90, 200, 250)),
            Series("fit/residual", "mean residual of the inliers (mm)", t, conf["mean_residual_mm"], (250, 200, 90))]


def ir_series(trial: layout.Trial, garment: Garment) -> list[Series]:
    """IR proximity distances (mm) from wearable/imu.npz at ≈ IR_RATE_HZ; NaN = nothing in range."""
    if not trial.imu_path.is_file():
        return []
    with np.load(trial.imu_path) as z:
        t, mm, valid = z["ir_t_s"], z["ir_mm"], z["ir_valid"]
    if len(t) < 2:
        return []
    step = max(1, int(round(1.0 / (np.median(np.diff(t)) * IR_RATE_HZ))))
    mm = np.where(valid, mm, np.nan)[::step]
    return [Series(f"ir/{s.name}", s.name, t[::step], mm[:, s.id]) for s in garment.ir_sensors if s.id < mm.shape[1]]


def legend_markdown(gt_label: str, cameras: dict[str, CameraTrack], has_truth: bool) -> str:
    """What each colour means, including the error colour map and its range."""
    lo, hi = ERROR_RANGE_DEG
    parts = [f"**{gt_label}**: green, thick · **garment IMUs**: each bone coloured by its joint's error, colour map "
             f"`{ERROR_COLORMAP}` (its first {ERROR_COLORMAP_SPAN:.0%}) from dark blue at {lo:.0f}° to orange at "
             f"≥ {hi:.0f}°, bones without a joint angle light grey"]
    if has_truth:
        parts.append("**simulator truth**: thin, dark grey")
    clouds = ", ".join(f"{cam} {CAMERA_COLOR_NAMES.get(tuple(t.color), str(tuple(t.color)))}"
                       for cam, t in cameras.items())
    text = " · ".join(parts)
    if clouds:
        text += f"  \nclouds: {clouds}"
    return text + ("  \nIMU axes x, y, z in red, green, blue: pale and thin = T-pose mounting, "
                   "bright = recovered now (the difference is the sensor's displacement)")


def write_recording(trial: layout.Trial, gt: GroundTruth, err: TrialErrors, *, gt_label: str,
                    truth: GroundTruth | None = None, displacement: Displacement | None = None,
                    garment: Garment | None = None, body: CapsuleTrack | None = None,
                    dims: BodyDimensions | None = None, report_md: str = "") -> tuple[Path, float]:
    """Write TRIAL/trial.rrd with its default blueprint; returns its path and the motion's start on
    its timeline (s), where a viewer should put the time cursor.

    truth : the simulator's true motion when the ground truth is a fit (drawn as a thin third
    skeleton).  displacement, garment : the IMUs' mountings over time (axes on the body).
    body : the fitted body's capsules on the recording's frames (`recording_frames`).
    """
    frames = recording_frames(gt, err)
    t_s = gt.t_s[frames]
    sk = gt.bvh.skeleton
    parents = sk.parents
    errors = err.euler_norm_deg[frames]
    est = estimate_skeleton(gt, err.q_est)[frames]
    bone_err = bone_errors_deg(errors, parents, sk.names, [j.child for j in PAPER_JOINTS])
    skeletons = [SkeletonTrack("ground_truth", gt_label, gt.positions_m[frames], GT_COLOR, 0.014),
                 SkeletonTrack("garment", "garment IMUs", est, (255, 170, 40), 0.012, error_colors(bone_err))]
    if truth is not None:
        i = np.clip(np.searchsorted(truth.t_s, t_s), 0, len(truth.t_s) - 1)
        pos = truth.positions_m[i]
        pos[(t_s < truth.t_s[0]) | (t_s > truth.t_s[-1])] = np.nan
        skeletons.append(SkeletonTrack("truth", "simulator truth", pos, TRUTH_COLOR, 0.004))
    cameras = camera_tracks(trial, t_s, gt.positions_m[frames])
    series = error_series(t_s, errors) + confidence_series(trial)
    imus = None
    if displacement is not None and garment is not None:
        imus = imu_track(gt, frames, err.lag_s, displacement, garment, dims or BodyDimensions())
        series += displacement_series_deg(displacement, garment)
    ir = ir_series(trial, garment) if garment is not None else []
    series += ir
    data = TrialRecording(t_s, sk.names, parents, skeletons, cameras, imus, body, series,
                          {"report": report_md, "legend": legend_markdown(gt_label, cameras, truth is not None)},
                          recording_id=trial.trial_id)
    est_ok = np.all(np.isfinite(est), axis=(1, 2))
    start = _motion_start_s(trial, t_s, est_ok)
    top = float(np.nanpercentile(errors, 99)) if np.isfinite(errors).any() else ERROR_RANGE_DEG[1]
    start -= data.t0_s
    blueprint = trial_blueprint(cameras=list(cameras), motion_s=(start, float(t_s[-1] - data.t0_s)),
                                error_max_deg=max(10.0, 5.0 * np.ceil(1.1 * top / 5.0)),
                                has_body=body is not None, has_ir=bool(ir))
    return write_trial_recording(trial.rrd_path, data, blueprint), start


def _motion_start_s(trial: layout.Trial, t_s: np.ndarray, est_ok: np.ndarray) -> float:
    """The trial-clock time the motion starts: the end of the T-pose window found by `fuse`
    (wearable/orientations.npz), else the first frame with a garment estimate."""
    if trial.orientations_path.is_file():
        with np.load(trial.orientations_path) as z:
            if "tpose_window_s" in z:
                return float(np.clip(z["tpose_window_s"][1], t_s[0], t_s[-1]))
    return float(t_s[np.argmax(est_ok)] if est_ok.any() else t_s[0])


def motion_start_timeline_s(trial: layout.Trial) -> float | None:
    """Where `gtcapture view` puts the time cursor: the motion start on the recording's timeline
    (s since its first frame), as recorded by `evaluate` in trial.json; None if not recorded."""
    entry = trial.meta.get("provenance", {}).get(trial.rrd_path.name, {})
    value = entry.get("settings", {}).get("motion_start_s")
    return None if value is None else float(value)


def write_session_recording(path: Path, table_iii_md: str, session_id: str) -> Path:
    """SESSION/session.rrd: Table III as a document, opened beside the trials' recordings."""
    return write_recording_file(
        path, lambda rec: rec.log("docs/table_iii", rr.TextDocument(table_iii_md, media_type=rr.MediaType.MARKDOWN),
                                  static=True),
        blueprint=session_blueprint(), recording_id=f"session-{session_id}", application_id=SESSION_APPLICATION_ID)
