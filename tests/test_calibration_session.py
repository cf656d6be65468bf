"""End to end on small simulated sessions (gtcapture.sim.board, Kinect v2 noise): calibration
accuracy against truth, the write rules, the CLI, the camera-moved check, and broken inputs."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.calibrate import CalibrationFailed, calibrate_session, write_calibration
from calibration.drift import check_session
from calibration.extrinsics import DegenerateCalibration, PoseSetGates
from gtcapture.cli import main
from gtcapture.errors import FormatError
from gtcapture.frames import invert_transform, make_transform, rotation_angle_rad
from gtcapture.layout import Session, read_extrinsics
from gtcapture.sim.board import BoardTrajectory, board_mesh, simulate_background, simulate_board_recording
from gtcapture.sim.kinect import CameraClock, DepthCamera, kinect_intrinsics, place_cameras, record_stream

HOLD_S, MOVE_S = 0.5, 0.25  # short holds keep the rendering cheap; frame_step=1 keeps 10+ frames a pose


def _cameras(seed):
    rng = np.random.default_rng(seed)
    intr = kinect_intrinsics("v2")
    T = place_cameras(2, rng=rng)
    return rng, intr, {c: DepthCamera(intr, T[c], "v2") for c in T}


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory):
    rng, intr, cams = _cameras(11)
    session = Session.create(tmp_path_factory.mktemp("calib") / "s", {c: intr for c in cams})
    # Ten empty-room frames, as simulate_session records: with the Kinect v2 image-edge noise a
    # median of three is too noisy a reference for the 2.5 mm camera-moved limit.
    simulate_background(session, cams, np.random.default_rng(111), n_frames=10)
    simulate_board_recording(session, cams, rng, n_poses=7, hold_s=HOLD_S, transition_s=MOVE_S)
    return session


@pytest.fixture(scope="module")
def result(sim_session):
    return calibrate_session(sim_session, frame_step=1)


def _copy(session, tmp_path) -> Session:
    shutil.copytree(session.path, tmp_path / "copy")
    return Session.open(tmp_path / "copy")


def test_calibration_matches_truth_and_reports_quality(sim_session, result):
    truth = read_extrinsics(sim_session.truth_dir / "extrinsics.json")
    T = result.T_world_cam
    d = invert_transform(invert_transform(truth["cam0"]) @ truth["cam1"]) @ (invert_transform(T["cam0"]) @ T["cam1"])
    assert np.degrees(rotation_angle_rad(d)) < 0.1
    assert np.linalg.norm(d[:3, 3]) < 0.003
    for cam in ("cam0", "cam1"):
        assert np.degrees(np.arccos(np.clip(T[cam][1, :3] @ truth[cam][1, :3], -1, 1))) < 0.2
        assert abs(T[cam][1, 3] - truth[cam][1, 3]) < 0.003
    # The world convention (origin below where the cameras look, +z bisecting them) is the one
    # place_cameras uses: the calibrated world is the simulator's.
    T_truth_world = truth["cam0"] @ invert_transform(T["cam0"])
    assert np.degrees(rotation_angle_rad(T_truth_world)) < 0.1
    assert np.linalg.norm(T_truth_world[:3, 3]) < 0.005
    assert result.passed, result.summary
    pair = result.qa["pairs"]["cam0-cam1"]
    assert pair["n_poses"] >= 6
    assert len(pair["leave_one_out"]["held_out_offset_mm"]) == pair["n_poses"]
    assert max(abs(p["offset_mm"]) for p in pair["poses"]) < result.qa["thresholds"]["max_pose_offset_mm"]
    assert pair["floor_agreement"]["angle_deg"] < 0.2
    assert result.qa["coverage"]["floor_area_m2"] > 0
    assert all(f"advice: {w}" in result.summary for w in result.qa["warnings"])
    text = result.summary
    assert "PASSED" in text and "leave-one-out" in text and "thresholds" in text


def test_write_rules_never_lose_a_better_calibration(sim_session, result, tmp_path):
    session = _copy(sim_session, tmp_path)
    path = write_calibration(session, result)
    saved = read_extrinsics(path)
    np.testing.assert_allclose(saved["cam1"], result.T_world_cam["cam1"])
    qa = json.loads(path.read_text())["qa"]
    assert all((session.path / p).is_file() for p in qa["reference_backgrounds"].values())
    rerun = dataclasses.replace(result, qa={**result.qa, "score_mm": result.qa["score_mm"] * 1.01})
    write_calibration(session, rerun)  # the same recording again: a last-digit difference is no worse
    before = path.read_bytes()
    worse = dataclasses.replace(result, qa={**result.qa, "score_mm": result.qa["score_mm"] + 1.0})
    with pytest.raises(FileExistsError, match="better calibration"):
        write_calibration(session, worse)
    failed = dataclasses.replace(result, qa={**result.qa, "passed": False, "failures": ["a pose is off"]})
    with pytest.raises(CalibrationFailed, match="nothing was written"):
        write_calibration(session, failed, force=True)
    assert path.read_bytes() == before
    write_calibration(session, worse, force=True)
    assert json.loads(path.read_text())["qa"]["score_mm"] == worse.qa["score_mm"]


def test_cli_calibrates_then_checks_and_detects_a_bumped_camera(sim_session, tmp_path, capsys):
    session = _copy(sim_session, tmp_path)
    assert main(["calibrate", str(session.path), "--frame-step", "1"]) == 0
    assert "PASSED" in capsys.readouterr().out
    assert session.calibration_path.is_file()
    assert main(["calibrate", str(session.path), "--check"]) == 0
    assert "MOVED" not in capsys.readouterr().out

    rng, intr, _ = _cameras(11)
    truth = read_extrinsics(session.truth_dir / "extrinsics.json")
    bump = make_transform(Rotation.from_euler("y", 0.8, degrees=True), np.zeros(3))
    trial = session.create_trial("bumped")
    for cam, T in truth.items():
        record_stream(trial.kinect(cam), DepthCamera(intr, T @ bump if cam == "cam1" else T, "v2"),
                      CameraClock.random(rng), lambda t: [], 0.3, rng)
    drifts = {d.camera: d for d in check_session(session, trial_id="bumped")}
    assert drifts["cam1"].moved and not drifts["cam0"].moved
    assert drifts["cam1"].rotation_deg == pytest.approx(0.8, abs=0.1)
    assert main(["calibrate", str(session.path), "--check", "--trial", "bumped"]) == 1
    assert "cam1: MOVED" in capsys.readouterr().out


def test_broken_recordings_give_clear_errors(sim_session, tmp_path):
    session = _copy(sim_session, tmp_path)
    # A corrupted PNG: the error names the file.
    png = session.board("cam1").frame_path(int(session.board("cam1").frames().frame[8]))
    png.write_bytes(png.read_bytes()[:100])
    with pytest.raises(FormatError, match=png.name):
        calibrate_session(session, frame_step=1)
    # One camera never sees the board: its board frames show the empty room.
    empty = session.background("cam1").frame_path(int(session.background("cam1").frames().frame[0]))
    for i in session.board("cam1").frames().frame:
        shutil.copyfile(empty, session.board("cam1").frame_path(int(i)))
    with pytest.raises(CalibrationFailed, match="cam1 never saw the whole board"):
        calibrate_session(session, frame_step=1)
    # A recording of 5 frames.
    csv = session.board("cam0").path / "frames.csv"
    csv.write_text("\n".join(csv.read_text().splitlines()[:6]) + "\n")
    with pytest.raises(CalibrationFailed, match="only 5 frames"):
        calibrate_session(session)


def test_board_turned_about_one_axis_only_is_refused_with_advice(tmp_path):
    rng, intr, cams = _cameras(12)
    session = Session.create(tmp_path / "s", {c: intr for c in cams})
    simulate_background(session, cams, rng, n_frames=3)
    centre = np.mean([c.T_world_cam[:3, 3] for c in cams.values()], axis=0)
    poses = []
    for k in range(4):
        position = np.array([0.0, 1.3, 0.0]) + [0.25 * (k % 3 - 1), 0.1 * (k % 2), -0.15 * (k % 2)]
        towards = (centre - position) * [1, 0, 1]
        towards /= np.linalg.norm(towards)
        face = np.column_stack([np.cross([0.0, 1.0, 0.0], towards), [0.0, 1.0, 0.0], towards])
        yaw = Rotation.from_euler("y", (-1) ** k * (10 + 3 * k), degrees=True).as_matrix()
        poses.append(make_transform(face @ yaw, position))
    traj = BoardTrajectory(np.stack(poses), HOLD_S, 0.15)
    mesh = board_mesh()
    for cam, dc in cams.items():
        record_stream(session.board(cam), dc, CameraClock.random(rng), lambda t: [mesh.copy().apply_transform(
            traj.pose_at(t))], traj.duration_s, rng)
    with pytest.raises(DegenerateCalibration, match="one axis only.*forward-back"):
        calibrate_session(session, frame_step=1, pose_gates=PoseSetGates(min_poses=3))


def test_a_camera_bumped_during_the_recording_fails_the_quality_gate(sim_session, tmp_path):
    """cam1's second half is shifted by 3 pixels (≈ 0.5° of pan): no single transform fits all
    poses, the report says so, and nothing is written."""
    session = _copy(sim_session, tmp_path)
    stream = session.board("cam1")
    frames = stream.frames().frame
    for i in frames[len(frames) // 2:]:
        path = stream.frame_path(int(i))
        cv2.imwrite(str(path), np.roll(stream.read_frame(int(i)), 3, axis=1))
    bumped = calibrate_session(session, frame_step=1)
    assert not bumped.passed
    assert any("pose" in f or "leave-one-out" in f for f in bumped.qa["failures"])
    assert "FAILED" in bumped.summary
    with pytest.raises(CalibrationFailed, match="nothing was written"):
        write_calibration(session, bumped)
    assert not session.calibration_path.exists()
