"""Heading through the joint (fusion/heading.py): the rigid-body kinematics, the heading estimate,
the re-calibrated chain on synthetic truth, and a simulated trial with a magnetic disturbance."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.estimators import estimate_joint_angles
from fusion.garment import load_garment
from fusion.heading import field_disturbed, joint_centre_acceleration, joint_heading_segments, relative_heading_rad
from gtcapture.body import JOINT_NAMES, PAPER_JOINTS, SEGMENTS, BodyDimensions, tpose_positions
from gtcapture.errors import InputError
from gtcapture.frames import R_EARTH_BODY_TPOSE


def test_joint_centre_of_a_rotating_body_at_rest():
    # a body turning about a fixed joint: the sensor at r from it feels ω̇ × r + ω × (ω × r) only
    rate = 760.0
    t = np.arange(0.0, 3.0, 1.0 / rate)
    w = np.stack([np.sin(2 * t), 0.5 * np.cos(3 * t), 0.3 + 0 * t], axis=1)
    w_dot = np.stack([2 * np.cos(2 * t), -1.5 * np.sin(3 * t), 0 * t], axis=1)
    r_sensor = np.array([0.05, -0.2, 0.03])  # sensor minus joint, sensor frame
    a = np.cross(w_dot, r_sensor) + np.cross(w, np.cross(w, r_sensor))
    centre = joint_centre_acceleration(a, w, -r_sensor, rate)
    assert np.abs(centre[1:-1]).max() < 1e-4
    assert np.abs(joint_centre_acceleration(a, w, np.zeros(3), rate) - a).max() == 0.0


def test_relative_heading_recovers_a_turned_frame_and_falls_back_to_zero():
    rng = np.random.default_rng(3)
    rate, n = 50.0, 600
    u_parent = np.column_stack([rng.normal(0, 2.0, (n, 2)), np.full(n, 9.81)])
    delta_true = np.radians(25.0)
    u_child = Rotation.from_euler("z", -delta_true).apply(u_parent) + rng.normal(0, 0.3, (n, 3))
    delta = relative_heading_rad(u_parent, u_child, rate)
    assert np.degrees(np.abs(delta[50:-50] - delta_true)).max() < 2.0
    # standing still: no horizontal acceleration, the prior keeps the magnetometers' heading
    still = np.tile([0.0, 0.0, 9.81], (n, 1))
    assert np.abs(relative_heading_rad(still, still, rate)).max() == 0.0


def test_chain_undoes_a_heading_error_of_one_sensor_earth_frame():
    # truth: random segment motions starting in the T-pose; the left forearm's sensor sees an
    # earth frame turned by ε about the vertical (a disturbed field), from the T-pose on
    n = 40
    S_tpose = Rotation.from_euler("z", 0.4) * Rotation.from_matrix(R_EARTH_BODY_TPOSE)
    S = Rotation.random(n * len(SEGMENTS), random_state=2).as_quat().reshape(n, len(SEGMENTS), 4)
    S[0] = S_tpose.as_quat()
    eps = np.radians(-35.0)
    c = SEGMENTS.index("LForearm")
    M = Rotation.random(random_state=4)  # the sensor's mounting
    measured = Rotation.from_euler("z", eps) * Rotation.from_quat(S[:, c]) * M
    M_cal = S_tpose.inv() * measured[0]  # the T-pose calibration absorbs the turned frame
    paper = S.copy()
    paper[:, c] = (measured * M_cal.inv()).as_quat()
    delta = np.zeros((n, len(PAPER_JOINTS)))
    delta[:, [j.child for j in PAPER_JOINTS].index("LForearm")] = -eps  # R_z(δ) u_child = u_parent
    out = joint_heading_segments(paper, delta)
    err = (Rotation.from_quat(out[:, c]).inv() * Rotation.from_quat(S[:, c])).magnitude()
    assert np.degrees(err).max() < 1e-6
    before = (Rotation.from_quat(paper[:, c]).inv() * Rotation.from_quat(S[:, c])).magnitude()
    assert np.degrees(before[1:]).mean() > 10.0  # the error the paper's chain carries
    others = [k for k in range(len(SEGMENTS)) if k != c]
    assert np.array_equal(out[:, others], paper[:, others])
    with pytest.raises(InputError, match="delta_rad"):
        joint_heading_segments(paper, delta[:, :3])


@pytest.mark.slow
def test_magnetic_disturbance_does_not_enter_the_joint_angles():
    """A steel object beside the left elbow (a dipole of 8 A·m², simulator): the paper's left arm
    follows the disturbed magnetometers, "heading" stays near the undisturbed error."""
    from gtcapture.cli.fuse import orientations_and_calibration
    from gtcapture.sim.garment import MagneticDipole, simulate_garment
    from gtcapture.sim.programs import procedural_motion

    garment = load_garment()
    motion = procedural_motion("walking", seconds=10.0, rng=np.random.default_rng(5))
    elbow = tpose_positions(BodyDimensions())[JOINT_NAMES.index("LForearm")]
    dipole = MagneticDipole(tuple(elbow + [0.0, -0.3, 0.25]), (0.0, 0.0, 8.0))
    left_arm = {}
    for name, d in (("clean", None), ("disturbed", dipole)):
        truth = simulate_garment(motion, garment, np.random.default_rng(7), dipole=d)
        s = truth.samples
        q, calib, _ = orientations_and_calibration(s, garment, source=name)
        k = np.round(truth.t_s * garment.rates_hz["gyr"]).astype(int)
        k = k[(truth.t_s > 3.0) & (k < len(s.t_s))]  # after the T-pose
        for method in ("paper", "heading"):
            q_pc = estimate_joint_angles(method, s.t_s, s.gyr_radps, q, calib.q_seg_imu, garment, acc_mps2=s.acc_mps2,
                                         mag_uT=s.mag_uT)
            e = Rotation.from_quat(truth.q_parent_child[(truth.t_s > 3.0)][:len(k), 2:4].reshape(-1, 4)).inv() \
                * Rotation.from_quat(q_pc[k, 2:4].reshape(-1, 4))
            left_arm[(name, method)] = float(np.degrees(e.magnitude()).mean())
    # measured: paper 19.1° clean, 36.1° disturbed; heading 18.7° and 17.6°
    assert left_arm[("disturbed", "paper")] > left_arm[("clean", "paper")] + 10.0  # the disturbance is felt
    assert left_arm[("disturbed", "heading")] < left_arm[("disturbed", "paper")] - 10.0
    assert left_arm[("disturbed", "heading")] < left_arm[("clean", "paper")] + 2.0
    assert left_arm[("clean", "heading")] < left_arm[("clean", "paper")] + 2.0


def test_field_disturbance_is_found_from_the_magnitude_and_held():
    rate = 50.0
    rng = np.random.default_rng(0)
    field = np.array([5.0, 19.0, -48.6])  # |B| ≈ 52.4 µT
    m = np.tile(field, (500, 4, 1)) + rng.normal(0, 0.5, (500, 4, 3))
    m[100:150, 2] += [0.0, 0.0, -6.0]  # steel near sensor 2 for 1 s, along the field (+6 µT)
    m[300, 3] = np.nan  # a lost reading
    off = field_disturbed(m, rate, hold_s=2.0)
    assert not off[:, :2].any()
    assert off[100:249, 2].all() and not off[249:, 2].any() and not off[:100, 2].any()  # + 2 s held
    assert off[300:400, 3].all() and not off[400:, 3].any() and not off[:300, 3].any()
