"""Procedural and BVH motion on the body model (gtcapture.sim.motion)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world, tpose_positions
from gtcapture.errors import InputError
from gtcapture.sim.motion import TPOSE_HOLD_S, SplineMotion, aim_rotvec, hinged_elbow, min_jerk
from gtcapture.sim.programs import MOTION_TYPES, procedural_motion

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DIMS = BodyDimensions(1.72)


def _angles_deg(R):
    return np.degrees(Rotation.from_matrix(R.reshape(-1, 3, 3)).magnitude()).reshape(R.shape[:-2])


@pytest.mark.parametrize("kind", MOTION_TYPES)
def test_each_motion_starts_with_a_held_tpose_then_moves(kind):
    m = procedural_motion(kind, dims=DIMS, rng=np.random.default_rng(3), tpose_error_deg=0.0)
    t = np.linspace(0.0, TPOSE_HOLD_S, 30)
    root, R = m.pose(t)
    assert np.allclose(R, np.eye(3), atol=1e-12)  # a perfect T-pose, facing +z (north)
    assert np.allclose(root, root[0])
    assert np.allclose(root[0, [0, 2]], 0.0) and np.isclose(root[0, 1], tpose_positions(DIMS)[0, 1])
    t_all = np.arange(0.0, m.duration_s, 0.05)
    _, R_all = m.pose(t_all)
    assert _angles_deg(R_all).max() > 40.0  # it does move
    assert m.meta["repetitions"] == 3


@pytest.mark.parametrize("kind", MOTION_TYPES)
def test_motion_is_smooth_at_200_hz(kind):
    m = procedural_motion(kind, dims=DIMS, rng=np.random.default_rng(0))
    t = np.arange(0.0, m.duration_s, 1 / 200)
    root, R = m.pose(t)
    p, _ = body_pose_world(DIMS, root, R)
    step_deg = _angles_deg(np.swapaxes(R[:-1], -1, -2) @ R[1:])
    assert step_deg.max() < 1000.0 / 200  # < 1000 °/s anywhere
    assert np.linalg.norm(np.diff(p, axis=0), axis=-1).max() < 10.0 / 200  # < 10 m/s


def test_speed_factor_scales_the_moving_part():
    slow = procedural_motion("upper-arms", dims=DIMS, repetitions=2, speed=0.5)
    fast = procedural_motion("upper-arms", dims=DIMS, repetitions=2, speed=2.0)
    moving_slow = slow.duration_s - TPOSE_HOLD_S
    moving_fast = fast.duration_s - TPOSE_HOLD_S
    assert moving_slow / moving_fast == pytest.approx(4.0, rel=0.15)


def test_seconds_sets_the_length_and_repetitions_fit():
    m = procedural_motion("lower-arms", dims=DIMS, seconds=75.0)
    assert m.duration_s == pytest.approx(75.0)
    assert 2 <= m.meta["repetitions"] <= 8
    short = procedural_motion("boxing", dims=DIMS, seconds=5.0)
    assert short.duration_s == pytest.approx(5.0)


def test_deterministic_for_a_seed_and_different_across_seeds():
    a = procedural_motion("boxing", dims=DIMS, rng=np.random.default_rng(7))
    b = procedural_motion("boxing", dims=DIMS, rng=np.random.default_rng(7))
    c = procedural_motion("boxing", dims=DIMS, rng=np.random.default_rng(8))
    t = np.linspace(0, a.duration_s, 50)
    assert np.array_equal(a.pose(t)[1], b.pose(t)[1])
    assert not np.allclose(a.pose(t)[1], c.pose(t)[1])


def test_walking_moves_forward_and_keeps_feet_on_the_floor():
    m = procedural_motion("walking", dims=DIMS, repetitions=1, start_world_m=(0.0, -1.0))
    t = np.arange(0.0, m.duration_s, 1 / 100)
    root, R = m.pose(t)
    p, _ = body_pose_world(DIMS, root, R)
    assert root[:, 2].max() - root[:, 2].min() > 1.5  # walks more than 1.5 m
    feet = [JOINT_NAMES.index(n) for n in ("LFoot", "LToe", "RFoot", "RToe")]
    lowest = p[:, feet, 1].min(axis=1)
    assert lowest.min() > -0.005 and np.abs(lowest - lowest[0]).max() < 0.005


def test_aim_rotvec_points_the_bone():
    for d in ([0, 0, 1.0], [0.3, -0.8, 0.5], [-1.0, 0.0, 0.0 + 1e-3]):
        rv = aim_rotvec(d)
        v = Rotation.from_rotvec(rv).apply([1.0, 0, 0])
        assert np.allclose(v, np.array(d) / np.linalg.norm(d), atol=1e-9)


def test_a_hinged_elbow_points_the_forearm_where_the_ball_joint_did():
    rng = np.random.default_rng(3)
    for _ in range(50):
        upper, fore = rng.normal(0.0, 1.0, 3), aim_rotvec(rng.normal(0.0, 1.0, 3) + [0.6, 0.0, 0.0])
        upper_h, fore_h = hinged_elbow(upper, fore)
        x = np.array([1.0, 0.0, 0.0])
        want = (Rotation.from_rotvec(upper) * Rotation.from_rotvec(fore)).apply(x)
        got = (Rotation.from_rotvec(upper_h) * Rotation.from_rotvec(fore_h)).apply(x)
        bent_deg = np.degrees(np.arccos(Rotation.from_rotvec(fore).apply(x)[0]))
        if 20.0 <= bent_deg <= 150.0:
            assert np.allclose(got, want, atol=1e-9)
        else:  # nearly straight: the humerus is not turned; over-bent: the flexion stops at 150°
            assert np.degrees(np.arccos(np.clip(got @ want, -1, 1))) <= max(20.0, bent_deg - 150.0) + 1e-6
        # flexion only, about the upper arm's −y; the humerus turned about its own axis
        assert fore_h[0] == 0.0 and fore_h[2] == 0.0 and -np.radians(150.0) <= fore_h[1] <= 0.0
        assert np.allclose(Rotation.from_rotvec(upper_h).apply(x), Rotation.from_rotvec(upper).apply(x), atol=1e-9)


@pytest.mark.parametrize("kind", ["lower-arms", "boxing", "arm-swing", "walking", "upper-arms"])
def test_every_procedural_elbow_is_a_hinge(kind):
    m = procedural_motion(kind, dims=DIMS, rng=np.random.default_rng(2), tpose_error_deg=0.0)
    _, R = m.pose(np.linspace(0.0, m.duration_s, 400))
    for side, sign in (("L", -1.0), ("R", 1.0)):
        rv = Rotation.from_matrix(R[:, JOINT_NAMES.index(f"{side}Forearm")]).as_rotvec()
        assert np.abs(rv[:, [0, 2]]).max() < 1e-9  # about ±y of the upper arm only
        flexion_deg = np.degrees(sign * rv[:, 1])
        assert flexion_deg.min() > -1e-6 and flexion_deg.max() <= 150.0 + 1e-6


def test_min_jerk_profile():
    s = min_jerk(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    assert np.allclose(s, [0.0, 0.0, 0.5, 1.0, 1.0])


def test_body_fk_matches_the_bvh_forward_kinematics():
    from gtcapture.bvh import forward_kinematics
    from gtcapture.retarget import body_bvh

    m = procedural_motion("boxing", dims=DIMS, rng=np.random.default_rng(1))
    t = np.linspace(3.0, m.duration_s, 40)
    root, R_local = m.pose(t)
    p, R = body_pose_world(DIMS, root, R_local)
    p_bvh, R_bvh = forward_kinematics(body_bvh(DIMS, root, R_local, 0.1))
    assert np.allclose(p, p_bvh, atol=1e-9)
    assert np.allclose(R, R_bvh, atol=1e-9)


def test_spline_motion_passes_through_its_frames():
    m = procedural_motion("arm-swing", dims=DIMS)
    t = np.arange(0.0, 10.0, 1 / 30)
    root, R = m.pose(t)
    s = SplineMotion("x", DIMS, t, root, R)
    root2, R2 = s.pose(t)
    assert np.allclose(root2, root, atol=1e-9) and np.allclose(R2, R, atol=1e-9)
    mid = t[:-1] + 1 / 60
    assert _angles_deg(np.swapaxes(s.pose(mid)[1], -1, -2) @ m.pose(mid)[1]).max() < 1.0


def test_bad_inputs_raise():
    with pytest.raises(InputError, match="unknown motion"):
        procedural_motion("dancing")
    with pytest.raises(InputError, match="speed"):
        procedural_motion("boxing", speed=10.0)
    with pytest.raises(InputError, match="seconds"):
        procedural_motion("boxing", seconds=2.0)


def test_bvh_motion_from_a_real_file():
    path = DATA / "bvh" / "cmu" / "131_01.bvh"
    if not path.is_file():
        pytest.skip(f"shared data absent: {path}")
    from gtcapture.sim.motion import BVH_LEAD_IN_S, TPOSE_HOLD_S, bvh_motion

    raw = bvh_motion(path, dims=DIMS, seconds=4.0, calibration_pose=False)
    assert raw.duration_s == pytest.approx(4.0, abs=0.02)
    root, R = raw.pose(np.linspace(0.0, raw.duration_s, 200))
    assert root.shape == (200, 3) and R.shape == (200, len(JOINT_NAMES), 3, 3)
    assert np.all(np.isfinite(root)) and 0.5 < root[:, 1].mean() < 1.3
    fast = bvh_motion(path, dims=DIMS, seconds=2.0, speed=2.0, calibration_pose=False)
    assert np.allclose(fast.pose(np.array([1.0]))[1], raw.pose(np.array([2.0]))[1], atol=1e-6)

    m = bvh_motion(path, dims=DIMS)  # the studio's start: a held T-pose facing north, then the file
    _, R_hold = m.pose(np.linspace(0.1, TPOSE_HOLD_S - 0.1, 20))
    np.testing.assert_allclose(R_hold, np.broadcast_to(np.eye(3), R_hold.shape), atol=1e-6)
    start = TPOSE_HOLD_S + BVH_LEAD_IN_S + 0.05
    _, R_start = m.pose(np.array([start]))
    forward = R_start[0, 0] @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arctan2(forward[0], forward[2])) == pytest.approx(0.0, abs=3.0)
    # after the lead-in, the file's joints move as in the file (non-root joints are heading-free)
    _, R_file = raw.pose(np.array([0.05]))
    np.testing.assert_allclose(R_start[0, 1:], R_file[0, 1:], atol=2e-3)


def test_a_clip_recorded_far_from_the_origin_is_performed_in_the_capture_volume(tmp_path):
    from gtcapture.bvh import write_bvh
    from gtcapture.retarget import body_bvh
    from gtcapture.sim.motion import bvh_motion

    n = 60  # 2 s at 30 Hz: a walk from 4.4 m to 2.9 m behind the file's origin
    root_m = np.stack([np.full(n, 0.3), np.full(n, 0.92), np.linspace(-4.4, -2.9, n)], axis=1)
    R = np.broadcast_to(np.eye(3), (n, len(JOINT_NAMES), 3, 3)).copy()
    path = write_bvh(tmp_path / "far.bvh", body_bvh(DIMS, root_m, R, 1 / 30))
    m = bvh_motion(path, dims=DIMS)
    root, _ = m.pose(np.linspace(0.0, m.duration_s, 400))
    middle = 0.5 * (root.min(axis=0) + root.max(axis=0))
    assert abs(middle[0]) < 0.005 and abs(middle[2]) < 0.005  # the path is centred on the world origin
    assert np.ptp(root[:, 2]) == pytest.approx(1.5, abs=0.01)  # and walked as in the file
    kept = bvh_motion(path, dims=DIMS, calibration_pose=False)  # the file as it is
    assert kept.pose(np.array([0.0]))[0][0, 2] == pytest.approx(-4.4, abs=0.01)
