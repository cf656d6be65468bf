"""Calibrate a session's depth cameras from its whiteboard recording, and write the result.

`calibrate_session` reads ``calibration/board/<cam>/`` (and ``background/<cam>/`` when
present), detects the board in every frame, pairs still poses across the unsynchronised
streams, estimates every camera relative to the reference camera (the first), builds the world
frame from the floor, and computes the quality report.  It writes nothing.
`write_calibration` writes ``calibration.json`` and the reference backgrounds used by
`calibration.drift` — only for a passing calibration, and never over a better one without
``force``.
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from calibration.background import BackgroundModel, stream_background
from calibration.board import BoardNotFound, detect_board
from calibration.extrinsics import PoseSetGates, check_pose_set
from calibration.multipath import MultipathCompensation, applies_to, compensated_pose, multipath_bias_from_depth
from calibration.poses import StreamDetections, pair_poses
from calibration.quality import (
    QualityThresholds,
    coverage,
    coverage_warnings,
    estimate,
    floor_agreement,
    leave_one_out,
    pose_error,
    summary_text,
    thresholds_dict,
    verdict,
)
from calibration.world import detect_floor, world_from_floor
from gtcapture import atomic
from gtcapture.errors import InputError
from gtcapture.frames import apply_transform, invert_transform
from gtcapture.layout import DepthFrames, DepthStream, Session, extrinsics_to_json

DEFAULT_BOARD_SIZE_M = (1.2, 0.9)
MIN_FRAMES = 30  # one second at 30 Hz: fewer cannot hold the board still in several poses
REFERENCE_DIR = Path("calibration") / "reference"
# A new calibration is "worse" when its leave-one-out score exceeds the stored one by more than
# this (a re-run of the same recording differs in the last digits: open3d's RANSAC is threaded).
WORSE_FACTOR, WORSE_MARGIN_MM = 1.1, 0.01


class CalibrationFailed(InputError):
    """The recording cannot be calibrated; the message says why and what to do."""


@dataclass(frozen=True)
class CalibrationResult:
    """T_world_cam : {cam: (4, 4)}; qa : the report (calibration.json "qa"); backgrounds :
    {cam: BackgroundModel} used (stored as references for drift checks)."""

    T_world_cam: dict[str, np.ndarray]
    qa: dict
    backgrounds: dict[str, BackgroundModel]

    @property
    def passed(self) -> bool:
        return bool(self.qa["passed"])

    @property
    def summary(self) -> str:
        return summary_text(self.qa)


def session_background(session: Session, cam: str, recording: DepthStream) -> BackgroundModel:
    """Empty-room frames when the session has them, else the recording's farthest readings."""
    bg = session.background(cam)
    if bg.frames_path.is_file() and len(bg.frames()):
        return stream_background(bg, "empty-room")
    return stream_background(recording, "temporal-far")


def detect_stream(stream: DepthStream, camera: str, background: BackgroundModel, board_size_m, *,
                  stride: int = 2, frame_step: int = 2, workers: int = 2,
                  progress: Callable[[int], object] | None = None) -> StreamDetections:
    """Board detections in every `frame_step`-th frame of a stream, every `stride`-th pixel
    (decoding and detecting on `workers` threads).  At 30 Hz, neighbouring frames of a still
    board repeat each other; every second frame halves the time and keeps ≥ 10 frames a pose."""
    table = stream.frames()
    table = DepthFrames(table.frame[::frame_step], table.t_device_s[::frame_step], table.t_host_s[::frame_step])

    def one(i):
        depth = stream.read_frame(int(i))
        try:
            return detect_board(depth, stream.intrinsics, background, board_size_m, stride=stride, seed=int(i))
        except BoardNotFound as e:
            return str(e)

    frames, times, dets, rejected = [], [], [], Counter()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for i, t, out in zip(table.frame, table.t_host_s, pool.map(one, table.frame)):
            if progress is not None:
                progress(1)
            if isinstance(out, str):
                rejected[_reason_kind(out)] += 1
            else:
                frames.append(int(i))
                times.append(float(t))
                dets.append(out)
    return StreamDetections(camera, np.array(frames, dtype=np.int64), np.array(times), dets, len(table), dict(rejected))


def _reason_kind(reason: str) -> str:
    """The gate of a rejection, without its numbers (for counting)."""
    return reason.split(":")[0]


def calibrate_session(session: Session, *, board_size_m=None, stride: int = 2, frame_step: int = 2,
                      thresholds: QualityThresholds = QualityThresholds(), pose_gates: PoseSetGates = PoseSetGates(),
                      multipath: MultipathCompensation | None = MultipathCompensation(),
                      progress: Callable[[int], object] | None = None) -> CalibrationResult:
    """Calibrate every camera of the session from its board recording (see module docstring).

    board_size_m : (width, height) m; default session.json "board_size_m" or 1.2 × 0.9.
    stride : pixel step of the detector; frame_step : use every frame_step-th frame.
    multipath : how the multipath of time-of-flight cameras is compensated
        (calibration.multipath) in the board poses and the floor; None = not at all.  It is
        kept for a pair of cameras only where it makes them agree better on the board's
        tilt (qa pairs.<pair>.multipath says which and by how much).
    Raises CalibrationFailed (or DegenerateCalibration) with advice when it cannot be done;
    returns a result whose qa says pass or fail otherwise.
    """
    cams = session.camera_names
    if len(cams) < 2:
        raise CalibrationFailed(f"need two or more cameras to calibrate, the session has {cams}")
    board_size_m = tuple(board_size_m or session.meta.get("board_size_m") or DEFAULT_BOARD_SIZE_M)
    ref = cams[0]
    backgrounds, detections, floors, cam_qa = {}, {}, {}, {}
    for cam in cams:
        stream = session.board(cam)
        if not stream.frames_path.is_file():
            raise CalibrationFailed(f"no board recording for {cam}", source=str(stream.path))
        table = stream.validate()
        if len(table) < MIN_FRAMES:
            raise CalibrationFailed(f"the board recording of {cam} has only {len(table)} frames (need ≥ {MIN_FRAMES}; "
                                    "record about a second of stillness in each of ≥ 6 board poses)",
                                    source=str(stream.path))
        backgrounds[cam] = session_background(session, cam, stream)
        detections[cam] = det = detect_stream(stream, cam, backgrounds[cam], board_size_m, stride=stride,
                                              frame_step=frame_step, progress=progress)
        if len(det.detections) == 0:
            reasons = "; ".join(f"{n}× {r}" for r, n in sorted(det.rejected.items(), key=lambda kv: -kv[1])[:3])
            raise CalibrationFailed(f"{cam} never saw the whole board in {det.n_frames} frames ({reasons}): check that "
                                    "the camera is on and that the board is fully in its view", source=str(stream.path))
        cam_qa.setdefault(cam, {}).update({"frames_recorded": len(table), "frames": det.n_frames,
                                           "frames_with_board": len(det.detections),
                                           "rejected": det.rejected, "background": backgrounds[cam].source})

    T_ref_cam, pairs, all_poses, compensate_floor = {ref: np.eye(4)}, {}, [], set()
    for cam in cams[1:]:
        poses = pair_poses(detections[ref], detections[cam])
        check_pose_set(np.stack([p.plane_a.normal for p in poses]) if poses else np.zeros((0, 3)), pose_gates, ref)
        T_ref_cam[cam], rms = estimate(poses)
        errors = [pose_error(T_ref_cam[cam], p) for p in poses]
        multipath_qa = None
        if multipath is not None and (applies_to(session.board(ref).intrinsics) or applies_to(session.board(cam).intrinsics)):
            compensated = _compensated_poses(poses, session.board(ref), session.board(cam), multipath)
            T_comp, rms_comp = estimate(compensated)
            errors_comp = [pose_error(T_comp, p) for p in compensated]
            # Kept only where it makes the two cameras agree better on the board's tilt, the
            # sharpest sign of multipath (each camera sees the board's lower part read too far by
            # its own amount); a scene without it is only made worse by subtracting a prediction.
            angle_raw, angle_comp = _rms_angle_deg(errors), _rms_angle_deg(errors_comp)
            multipath_qa = {"compensated": bool(angle_comp < angle_raw),
                            "rms_pose_angle_deg": {"as_measured": round(angle_raw, 4), "compensated": round(angle_comp, 4)}}
            if multipath_qa["compensated"]:
                poses, T_ref_cam[cam], rms, errors = compensated, T_comp, rms_comp, errors_comp
                compensate_floor.update(c for c in (ref, cam) if applies_to(session.board(c).intrinsics))
        pair = {"n_poses": len(poses), "refined_rms_mm": 1000.0 * rms,
                "poses": [{"offset_mm": round(o, 3), "angle_deg": round(a, 4), "window_host_s": p.window_s.round(3).tolist(),
                           "frames": [len(p.frames_a), len(p.frames_b)]} for (o, a), p in zip(errors, poses)],
                "leave_one_out": leave_one_out(T_ref_cam[cam], poses), "multipath": multipath_qa}
        pairs[f"{ref}-{cam}"] = pair
        all_poses.extend(poses)
    for cam in cams:
        try:
            floors[cam] = detect_floor(_compensated_background(backgrounds[cam], session.board(cam).intrinsics,
                                                               multipath if cam in compensate_floor else None),
                                       session.board(cam).intrinsics)
        except InputError as e:
            floors[cam] = None
            cam_qa[cam]["floor_error"] = str(e)
        cam_qa[cam]["floor_multipath_compensated"] = cam in compensate_floor
    if floors[ref] is None:
        raise CalibrationFailed(f"no floor in {ref}'s view, so no world frame: {cam_qa[ref]['floor_error']}")
    centers_ref = np.stack([p.center_a for p in all_poses])
    T_world_cam, floor_joint = world_from_floor(T_ref_cam, {c: f for c, f in floors.items() if f is not None},
                                              centers_ref, ref)
    origin_ref = apply_transform(invert_transform(T_world_cam[ref]), np.zeros((1, 3)))[0]
    for cam in cams:
        cam_qa[cam]["height_m"] = float(T_world_cam[cam][1, 3])
        if floors[cam] is not None:
            cam_qa[cam]["floor_plane_cam"] = [*floors[cam].plane.normal.tolist(), floors[cam].plane.offset_m]
            if cam != ref:
                pairs[f"{ref}-{cam}"]["floor_agreement"] = floor_agreement(T_ref_cam[cam], floors[ref].plane,
                                                                           floors[cam].plane, origin_ref)
    failures = [f"{name}: {f}" for name, pair in pairs.items() for f in verdict(pair, thresholds)]
    cov = coverage(apply_transform(T_world_cam[ref], centers_ref), np.stack([p.plane_a.normal for p in all_poses]))
    qa = {"passed": not failures, "failures": failures, "warnings": coverage_warnings(cov, thresholds),
          "reference": ref, "board_size_m": list(board_size_m),
          "stride": stride, "frame_step": frame_step, "cameras": cam_qa, "pairs": pairs,
          "multipath_compensation": None if multipath is None else dataclasses.asdict(multipath),
          "floor_plane_ref": [*floor_joint.normal.tolist(), floor_joint.offset_m],
          "coverage": cov,
          "thresholds": thresholds_dict(thresholds),
          "score_mm": max(p["leave_one_out"]["rms_offset_mm"] for p in pairs.values()),
          "world_frame": "origin on the floor below the point the cameras look at, +y up, +z the horizontal "
                         "bisector of the directions to the cameras"}
    return CalibrationResult(T_world_cam, qa, backgrounds)


def _rms_angle_deg(errors: list[tuple[float, float]]) -> float:
    """RMS (deg) over the poses of the angle between the two cameras' board normals, from their
    (offset mm, angle deg) `pose_error`s."""
    return float(np.sqrt(np.mean([angle ** 2 for _, angle in errors])))


def _compensated_poses(poses: list, stream_a: DepthStream, stream_b: DepthStream, multipath: MultipathCompensation,
                       workers: int = 2) -> list:
    """The poses with their board points corrected for multipath (calibration.multipath), the
    error predicted per camera and pose from the pose's middle frame (on `workers` threads)."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        bias_a = list(pool.map(lambda p: _pose_bias(stream_a, p.frames_a, multipath), poses))
        bias_b = list(pool.map(lambda p: _pose_bias(stream_b, p.frames_b, multipath), poses))
    return [compensated_pose(p, a, b, stream_a.intrinsics, stream_b.intrinsics, multipath)
            for p, a, b in zip(poses, bias_a, bias_b)]


def _pose_bias(stream: DepthStream, frames: np.ndarray, multipath: MultipathCompensation,
               n_frames: int = 15) -> np.ndarray | None:
    """The predicted multipath error (H, W) m of a still pose, from the per-pixel median of
    n_frames of its frames spread over the pose (less noise, fewer holes); None for a camera
    without multipath."""
    if not applies_to(stream.intrinsics):
        return None
    picks = frames[np.unique(np.linspace(0, len(frames) - 1, n_frames).round().astype(int))]
    stack = np.stack([stream.read_frame(int(i)) for i in picks]).astype(np.float32)
    stack[stack == 0] = np.nan
    stack[:, np.isnan(stack).all(axis=0)] = 0.0  # no reading in any frame: stays 0 (no all-NaN median)
    depth_m = np.nanmedian(stack, axis=0) * np.float32(stream.intrinsics.depth_scale_m)
    return multipath_bias_from_depth(depth_m, stream.intrinsics, multipath)


def _compensated_background(background: BackgroundModel, intrinsics, multipath: MultipathCompensation | None
                            ) -> BackgroundModel:
    """The background with its median depth corrected for multipath (for finding the floor)."""
    if multipath is None:
        return background
    bias = multipath_bias_from_depth(background.median_m, intrinsics, multipath)
    return dataclasses.replace(background, median_m=np.where(background.median_m > 0, background.median_m - bias,
                                                             0.0).astype(np.float32))


def write_calibration(session: Session, result: CalibrationResult, *, force: bool = False) -> Path:
    """Write the reference backgrounds (calibration/reference/<utc>/<cam>.png), then calibration.json.

    Each calibration gets its own reference directory and the replaced calibration.json is kept
    as calibration/previous/calibration-<utc>.json, so a crash between the two writes, or a
    replacement, never leaves a calibration pointing at another one's references.  Refuses (CalibrationFailed) a failed calibration, and (FileExistsError) replacing a passed
    calibration whose leave-one-out score is clearly better (WORSE_FACTOR, WORSE_MARGIN_MM),
    unless force.
    """
    if not result.passed:
        raise CalibrationFailed("calibration failed its quality checks; nothing was written:\n  "
                                + "\n  ".join(result.qa["failures"]))
    path = session.calibration_path
    if path.is_file() and not force:
        try:
            old_qa = json.loads(path.read_text(encoding="utf-8")).get("qa", {})
        except json.JSONDecodeError:
            old_qa = {}
        old_score = float(old_qa.get("score_mm", np.inf))
        if old_qa.get("passed") and result.qa["score_mm"] > WORSE_FACTOR * old_score + WORSE_MARGIN_MM:
            raise FileExistsError(f"{path} holds a better calibration (leave-one-out {old_score:.3f} mm vs "
                                  f"{result.qa['score_mm']:.3f} mm now); use --force to replace it (e.g. after a "
                                  "camera was moved)")
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    refs = {}
    for cam, bg in result.backgrounds.items():
        rel = REFERENCE_DIR / stamp / f"{cam}.png"
        ok, png = cv2.imencode(".png", bg.median_mm())
        if not ok:
            raise OSError(f"could not encode the reference background of {cam}")
        atomic.write_bytes(session.path / rel, png.tobytes(), overwrite=False)
        refs[cam] = rel.as_posix()
    qa = dict(result.qa, reference_backgrounds=refs)
    if path.is_file():
        atomic.write_bytes(session.path / "calibration" / "previous" / f"calibration-{stamp}.json", path.read_bytes(),
                           overwrite=False)
    atomic.write_json(path, {"cameras": extrinsics_to_json(result.T_world_cam), "qa": qa})
    return path
