"""Simulated whiteboard and background recordings (gtcapture.sim.board)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.camera import depth_to_points
from gtcapture.errors import InputError
from gtcapture.frames import apply_transform, invert_transform, make_transform
from gtcapture.layout import Session, read_extrinsics
from gtcapture.sim.board import BoardTrajectory, holder_meshes, simulate_background, simulate_board_recording
from gtcapture.sim.depth_noise import measure_plane_noise
from gtcapture.sim.kinect import CameraClock, DepthCamera, kinect_intrinsics, place_cameras
from gtcapture.sim.sensor_effects import SensorEffects

N_POSES = 20
HOLD_S, MOVE_S = 0.4, 0.2
RATE_HZ = 5.0  # a slow clock keeps the test fast; the layout does not care about the rate


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    rng = np.random.default_rng(2024)
    intr = kinect_intrinsics("v2")
    # The truth bookkeeping is checked on the noise model alone (SensorEffects()); the effects of
    # a two-Kinect studio have their own tests (test_sensor_effects, test_calibration_session).
    cameras = {c: DepthCamera(intr, T, "v2", effects=SensorEffects()) for c, T in place_cameras(rng=rng).items()}
    session = Session.create(tmp_path_factory.mktemp("board") / "session", {c: intr for c in cameras})
    clocks = {c: CameraClock(offset_s=10.0 * i + 3.0, drift_ppm=30.0 - 60.0 * i, jitter_s=0.001, drop_prob=0.02,
                             rate_hz=RATE_HZ, latency_s=0.02) for i, c in enumerate(cameras)}
    truth = simulate_board_recording(session, cameras, rng, n_poses=N_POSES, hold_s=HOLD_S, transition_s=MOVE_S,
                                     clocks=clocks, host_offset_s=50.0)
    background = simulate_background(session, cameras, rng, n_frames=4,
                                     clocks={c: CameraClock(rate_hz=RATE_HZ) for c in cameras})
    return session, cameras, truth, background


def test_streams_and_truth_files_are_written(recorded):
    session, cameras, truth, background = recorded
    session.validate()
    for cam in cameras:
        table = session.board(cam).frames()
        assert len(table) > 0.9 * truth["duration_s"] * RATE_HZ
        assert len(session.background(cam).frames()) == background[cam]["n_frames"] >= 3
    on_disk = json.loads((session.truth_dir / "board_poses.json").read_text())
    assert on_disk["poses"] == truth["poses"] and len(truth["poses"]) == N_POSES >= 20
    T_true = read_extrinsics(session.truth_dir / "extrinsics.json")
    assert set(T_true) == set(cameras)
    for cam, dc in cameras.items():
        assert np.allclose(T_true[cam], dc.T_world_cam)
    # The two cameras are not synchronised: their host stamps interleave, not coincide.
    t0, t1 = (session.board(c).frames().t_host_s for c in cameras)
    assert np.min(np.abs(t0[:, None] - t1[None, :]), axis=1).max() > 1e-3


def test_poses_span_two_tilt_axes_depths_and_heights(recorded):
    _, cameras, truth, _ = recorded
    T = np.array([p["T_world_board"] for p in truth["poses"]])
    centre = np.mean([c.T_world_cam[:3, 3] for c in cameras.values()], axis=0)
    normals = T[:, :3, 2]
    yaw = np.rad2deg(np.arctan2(normals[:, 0], normals[:, 2]))
    pitch = np.rad2deg(np.arcsin(normals[:, 1]))
    assert np.ptp(yaw) > 30 and np.ptp(pitch) > 30  # tilted both ways about both axes
    dist = np.hypot(*(T[:, :3, 3] - centre)[:, [0, 2]].T)
    assert np.ptp(dist) > 0.8 and np.ptp(T[:, 1, 3]) > 0.3
    # Every front corner sees both cameras from the front.
    for p in truth["poses"]:
        for dc in cameras.values():
            corners_cam = apply_transform(invert_transform(dc.T_world_cam), np.array(p["corners_world"]))
            assert np.all(corners_cam[:, 2] > 0.5)
            n = np.array(p["plane_world"][:3])
            assert n @ (dc.T_world_cam[:3, 3] - np.array(p["T_world_board"])[:3, 3]) > 0


def test_held_board_is_where_the_truth_says(recorded):
    """Fit the board plane in a held frame of each camera: it matches truth to < 1° and < 1 cm."""
    session, cameras, truth, _ = recorded
    for k in (0, 7, 13):
        pose = truth["poses"][k]
        n_w, d_w = np.array(pose["plane_world"][:3]), pose["plane_world"][3]
        for cam, dc in cameras.items():
            stream = session.board(cam)
            table = stream.frames()
            mid_host = (pose["t_hold_start_host_s"] + pose["t_hold_end_host_s"]) / 2
            i = int(np.argmin(np.abs(table.t_host_s - mid_host - dc_latency(truth, cam))))
            depth = stream.read_frame(int(table.frame[i]))
            points_world = apply_transform(dc.T_world_cam, depth_to_points(depth, dc.intrinsics)[0])
            # Crop to the truth board's inner 80 %.
            T_bw = invert_transform(np.array(pose["T_world_board"]))
            p_b = apply_transform(T_bw, points_world)
            w, h = truth["board_size_m"]
            inner = (np.abs(p_b[:, 0]) < 0.4 * w) & (np.abs(p_b[:, 1]) < 0.4 * h) & (np.abs(p_b[:, 2]) < 0.05)
            assert inner.sum() > 500
            fit = measure_plane_noise(apply_transform(invert_transform(dc.T_world_cam), points_world[inner]))
            n_cam = fit.plane_cam.normal
            n_true_cam = dc.T_world_cam[:3, :3].T @ n_w
            assert np.rad2deg(np.arccos(min(abs(n_cam @ n_true_cam), 1.0))) < 1.0
            # Front face: the fitted plane passes within 1 cm of the true one.
            c_world = np.array(pose["T_world_board"])[:3, 3]
            c_cam = apply_transform(invert_transform(dc.T_world_cam), c_world[None])[0]
            assert abs(fit.plane_cam.distance_m(c_cam[None])[0]) < 0.01
            assert n_w @ c_world + d_w == pytest.approx(0.0, abs=1e-9)


def dc_latency(truth, cam):
    return truth["clocks"][cam]["clock"]["latency_s"]


def test_background_has_no_board(recorded):
    session, cameras, _, _ = recorded
    for cam, dc in cameras.items():
        stream = session.background(cam)
        depth = stream.read_frame(int(stream.frames().frame[0])) / 1000.0
        clean = dc.render_clean([])
        ok = (depth > 0) & np.isfinite(clean)
        assert ok.mean() > 0.3 and np.percentile(np.abs(depth[ok] - clean[ok]), 99) < 0.05


def test_trajectory_holds_then_moves_smoothly():
    T0 = make_transform(np.eye(3), [0, 1, 0])
    T1 = make_transform(Rotation.from_euler("y", 40, degrees=True), [1, 1.5, 0])
    traj = BoardTrajectory(np.stack([T0, T1]), hold_s=1.0, transition_s=1.0)
    assert traj.duration_s == 3.0
    assert np.allclose(traj.pose_at(0.5), T0) and np.allclose(traj.pose_at(2.5), T1)
    ts = np.linspace(1.0, 2.0, 201)
    x = np.array([traj.pose_at(t)[0, 3] for t in ts])
    assert np.all(np.diff(x) >= -1e-12) and x[100] == pytest.approx(0.5)
    v = np.diff(x) / np.diff(ts)
    assert abs(v[0]) < 0.01 and abs(v[-1]) < 0.01 and v.max() == pytest.approx(1.875, rel=0.01)  # min-jerk peak 15/8


def test_refuses_bad_input_and_overwrites(recorded, tmp_path):
    session, cameras, _, _ = recorded
    rng = np.random.default_rng(0)
    with pytest.raises(InputError):
        simulate_board_recording(session, cameras, rng, n_poses=2)
    other = Session.create(tmp_path / "v1", {c: kinect_intrinsics("v1") for c in cameras})
    with pytest.raises(InputError, match="intrinsics"):
        simulate_background(other, cameras, rng)
    # Cameras facing away from each other share no view: no pose can be placed.
    intr = kinect_intrinsics("v2")
    T = place_cameras(2, separation_deg=179.0)
    apart = {c: DepthCamera(intr, t, "v2", static_world=[]) for c, t in T.items()}
    s2 = Session.create(tmp_path / "apart", {c: intr for c in apart})
    with pytest.raises(InputError, match="every camera"):
        simulate_board_recording(s2, apart, rng, n_poses=3)
    with pytest.raises(FileExistsError):
        simulate_background(session, cameras, rng, n_frames=2)


def test_holder_stands_on_the_floor_behind_the_board():
    T_wb = make_transform(Rotation.from_euler("YX", [20, -15], degrees=True), [0.3, 1.2, 0.4])
    hands_l, hands_r, body = holder_meshes(T_wb, (1.2, 0.9))
    assert body.bounds[0, 1] == pytest.approx(0.0, abs=1e-6) and body.bounds[1, 1] == pytest.approx(1.75, abs=1e-6)
    centre_b = apply_transform(invert_transform(T_wb), body.bounds.mean(axis=0)[None])[0]
    assert centre_b[2] < -0.2  # behind the front face
    for hand in (hands_l, hands_r):  # over a side edge, in front of the face
        c_b = apply_transform(invert_transform(T_wb), hand.bounds.mean(axis=0)[None])[0]
        assert abs(abs(c_b[0]) - 0.6) < 0.05 and c_b[2] > 0


def test_board_needs_cameras_with_a_common_view_point(tmp_path):
    """Parallel optical axes have no common view point (calibration.world's world origin)."""
    intr = kinect_intrinsics("v2")
    T0 = make_transform(np.eye(3), (0.0, 1.5, 3.0))
    T1 = make_transform(np.eye(3), (1.0, 1.5, 3.0))
    cameras = {"cam0": DepthCamera(intr, T0, "v2"), "cam1": DepthCamera(intr, T1, "v2")}
    session = Session.create(tmp_path / "s", {c: intr for c in cameras})
    with pytest.raises(InputError, match="parallel"):
        simulate_board_recording(session, cameras, np.random.default_rng(0), n_poses=3)
