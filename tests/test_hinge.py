"""Hinge-axis identification (Seel et al. 2014) and online re-alignment, on synthetic gyroscopes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from synthetic import smooth_rotations

from fusion.hinge import (
    axis_correction,
    constrain_joint,
    identify_hinge_axes,
    rigid_residual_radps,
    swing_twist_xyzw,
    track_hinge_axes,
)
from gtcapture.errors import InputError

RATE_HZ = 100.0
J_SEG = np.array([0.0, 1.0, 0.0])  # the elbow's axis in both segment frames at the T-pose


def hinge_gyros(rng, seconds=12.0, flex_amp_rad=0.8, R_seg_imu2_of_t=None):
    """Parent moving freely, child = parent · exp(θ(t) J_SEG); sensors with random mountings.
    Returns t_s, g1, g2 (sensor frames), R_seg_imu1, R_seg_imu2 (3, 3)."""
    t = np.arange(0, seconds, 1 / RATE_HZ)
    _, w_parent = smooth_rotations(t, rng, 1, amplitude_rad=1.0)
    w_parent = w_parent[:, 0]  # parent angular velocity in its segment frame
    f = 2 * np.pi * 0.4
    theta, theta_dot = flex_amp_rad * np.sin(f * t), flex_amp_rad * f * np.cos(f * t)
    w_child = Rotation.from_rotvec(theta[:, None] * J_SEG).inv().apply(w_parent) + theta_dot[:, None] * J_SEG
    R1, R2 = Rotation.random(2, random_state=rng.integers(1 << 31)).as_matrix()
    g1 = w_parent @ R1  # R_seg_imuᵀ ω_seg, row-wise
    if R_seg_imu2_of_t is None:
        g2 = w_child @ R2
    else:
        g2 = np.einsum("nji,nj->ni", R_seg_imu2_of_t(t, R2), w_child)
    return t, g1, g2, R1, R2


def parallel_deg(a, b):
    return np.degrees(np.arccos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), 0, 1)))


def test_identifies_both_axes_from_gyroscopes(rng):
    t, g1, g2, R1, R2 = hinge_gyros(rng)
    g1 = g1 + rng.normal(0, 0.01, g1.shape)
    g2 = g2 + rng.normal(0, 0.01, g2.shape)
    j1, j2, rms = identify_hinge_axes(g1, g2, j0=(np.array([1.0, 0.3, 0.2]), np.array([0.2, 1.0, 0.3])))
    assert parallel_deg(j1, R1.T @ J_SEG) < 1.0
    assert parallel_deg(j2, R2.T @ J_SEG) < 1.0
    assert rms < 0.05


def test_rigid_pair_has_no_flexion_and_a_hinge_has_its_rate(rng):
    t, g1, g2, R1, R2 = hinge_gyros(rng, flex_amp_rad=0.0)
    assert rigid_residual_radps(g1, g2) < 1e-9
    t, g1, g2, _, _ = hinge_gyros(rng, flex_amp_rad=0.8)
    rate_rms = 0.8 * 2 * np.pi * 0.4 / np.sqrt(2)
    assert rigid_residual_radps(g1, g2) > 0.5 * rate_rms


def test_tracks_a_twisting_sensor_and_realigns_its_mounting(rng):
    twist_deg = 20.0

    def twisted(t, R2):  # the forearm sensor turns about the bone (x) by 20° at t = 6 s
        angle = np.radians(twist_deg) * np.clip((t - 6.0) / 0.2, 0, 1)
        return np.einsum("nij,jk->nik", Rotation.from_rotvec(angle[:, None] * [1.0, 0, 0]).as_matrix(), R2)

    t, g1, g2, R1, R2 = hinge_gyros(rng, seconds=14.0, R_seg_imu2_of_t=twisted)
    track = track_hinge_axes(t, g1, g2)
    assert track.observed1.all() and track.observed2.all()
    before, after = track.t_s < 6.0, track.t_s > 6.2 + 4.0  # windows wholly before / after the twist
    C = axis_correction(R2, track.j2, J_SEG)  # the T-pose (untwisted) mounting corrected
    R_true_after = twisted(np.array([14.0]), R2)[0]
    for w in np.flatnonzero(after):
        assert np.degrees(Rotation.from_matrix((C[w] @ R2) @ R_true_after.T).magnitude()) < 1.5
    for w in np.flatnonzero(before):
        assert np.degrees(Rotation.from_matrix(C[w]).magnitude()) < 1.0


def test_a_straight_still_elbow_leaves_the_axis_unobserved(rng):
    t, g1, g2, _, _ = hinge_gyros(rng, flex_amp_rad=0.0)
    track = track_hinge_axes(t, g1, g2)
    assert not track.observed1.any() and not track.observed2.any()
    assert np.isnan(track.j1).all()
    assert np.allclose(axis_correction(np.eye(3), track.j1, J_SEG), np.eye(3))


def test_correction_ignores_an_implausible_axis():
    j = Rotation.from_rotvec([np.radians(50), 0, 0]).apply(J_SEG)[None]
    assert np.allclose(axis_correction(np.eye(3), j, J_SEG), np.eye(3))
    j = Rotation.from_rotvec([np.radians(10), 0, 0]).apply(J_SEG)[None]
    assert np.degrees(Rotation.from_matrix(axis_correction(np.eye(3), j, J_SEG)[0]).magnitude()) == pytest.approx(10)


def test_bad_input_is_named():
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        identify_hinge_axes(np.zeros((10, 2)), np.zeros((10, 2)))
    with pytest.raises(InputError, match="≥ 4 valid"):
        identify_hinge_axes(np.full((10, 3), np.nan), np.zeros((10, 3)))


def test_swing_twist_decomposition(rng):
    q = Rotation.random(50, random_state=4).as_quat()
    axis = np.array([1.0, 0.0, 0.0])
    swing, twist = swing_twist_xyzw(q, axis)
    assert np.allclose(np.abs((Rotation.from_quat(swing) * Rotation.from_quat(twist)).as_quat()),
                       np.abs(q))
    assert np.allclose(np.cross(Rotation.from_quat(twist).as_rotvec(), axis), 0.0, atol=1e-12)
    assert np.allclose(Rotation.from_quat(swing).as_rotvec() @ axis, 0.0, atol=1e-12)


def test_hinge_limit_splits_the_off_axis_part_between_the_segments(rng):
    parent = Rotation.random(20, random_state=5)
    knee = Rotation.from_rotvec(rng.uniform(0, 1.2, (20, 1)) * [1.0, 0.0, 0.0])  # about the hinge
    off_axis = Rotation.from_rotvec(np.full((20, 1), np.radians(24.0)) * [0.0, 0.0, 1.0])
    child = parent * knee * off_axis  # the sensors disagree by 24° off the hinge axis
    p2, c2 = constrain_joint(parent.as_quat(), child.as_quat(), np.array([1.0, 0, 0]))
    joint = Rotation.from_quat(p2).inv() * Rotation.from_quat(c2)
    assert np.allclose(np.degrees((joint.inv() * knee).magnitude()), 0.0, atol=1e-6)
    assert np.allclose(np.degrees((parent.inv() * Rotation.from_quat(p2)).magnitude()), 12.0)
    assert np.allclose(np.degrees((child.inv() * Rotation.from_quat(c2)).magnitude()), 12.0)
    # a joint that is already a hinge is left alone
    p3, c3 = constrain_joint(parent.as_quat(), (parent * knee).as_quat(), np.array([1.0, 0, 0]))
    assert np.allclose(np.abs(np.sum(c3 * (parent * knee).as_quat(), axis=1)), 1.0)
    assert np.allclose(np.abs(np.sum(p3 * parent.as_quat(), axis=1)), 1.0)
