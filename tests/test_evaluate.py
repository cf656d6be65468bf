import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.evaluate import GroundTruth, compare, estimate_skeleton
from gtcapture.body import JOINT_NAMES, PAPER_JOINTS, BodyDimensions
from gtcapture.retarget import body_bvh

TRACKED = [JOINT_NAMES.index(j.child) for j in PAPER_JOINTS]


def local_motion(t):
    """(F, J, 3, 3) local rotations: smooth motion on the tracked joints, rest elsewhere."""
    F, J = len(t), len(JOINT_NAMES)
    rv = np.zeros((F, J, 3))
    for n, j in enumerate(TRACKED):
        rv[:, j] = 0.6 * np.sin(2 * np.pi * (0.3 + 0.05 * n) * t[:, None] + np.array([0.0, 1.0, 2.0]) + n)
    rv[:, 0, 1] = 0.3 * t  # the root turns slowly
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(F, J, 3, 3)


def make_gt(seconds=20.0, rate=30.0):
    t = np.arange(0, seconds, 1 / rate)
    root = np.column_stack([0.2 * np.sin(t), np.full(len(t), 0.93), 0.1 * t])
    bvh = body_bvh(BodyDimensions(1.75), root, local_motion(t), 1 / rate)
    return GroundTruth.from_bvh(bvh, t0_s=1000.0)


def test_ground_truth_joint_angles_are_the_local_rotations():
    gt = make_gt(5.0)
    t = np.arange(gt.bvh.n_frames) / 30.0
    R = local_motion(t)[:, TRACKED]  # intermediate joints are identity, so joint angle = local rotation
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(len(t), 12, 4)
    d = Rotation.from_quat(q.reshape(-1, 4)).inv() * Rotation.from_quat(gt.q_joints.reshape(-1, 4))
    assert np.degrees(d.magnitude()).max() < 1e-4  # BVH stores 6 decimals of degrees


@pytest.mark.parametrize("lag_s", [0.0, 0.12])
def test_compare_recovers_lag_and_error(lag_s):
    gt = make_gt()
    t_est = np.arange(gt.t_s[0], gt.t_s[-1], 1 / 100)
    R = local_motion(t_est - gt.t_s[0] - lag_s)[:, TRACKED]
    offset = Rotation.from_euler("x", 9.0, degrees=True)
    q_est = (Rotation.from_matrix(R.reshape(-1, 3, 3)) * offset).as_quat().reshape(len(t_est), 12, 4)
    err = compare(gt, t_est, q_est, motion="test")
    assert err.lag_s == pytest.approx(lag_s, abs=0.01)
    assert np.nanmedian(err.geodesic_deg) == pytest.approx(9.0, abs=0.3)


def test_estimate_skeleton_reproduces_ground_truth_when_exact():
    gt = make_gt(4.0)
    pos = estimate_skeleton(gt, gt.q_joints)
    np.testing.assert_allclose(pos, gt.positions_m, atol=1e-5)
    q = gt.q_joints.copy()
    q[7] = np.nan
    assert np.all(np.isnan(estimate_skeleton(gt, q)[7]))
