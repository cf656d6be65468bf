"""The arms' sleeve twist from the elbow (fusion/elbow_twist.py) on synthetic hinged arms."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.elbow_twist import elbow_euler_rad, elbow_twist_corrections, elbow_twist_segments
from gtcapture.body import SEGMENTS
from gtcapture.errors import InputError

RATE_HZ = 100.0
X = np.array([1.0, 0.0, 0.0])
SEG = {name: i for i, name in enumerate(SEGMENTS)}


def _arms(bend_deg: np.ndarray, roll_deg: float, twist_upper_deg: np.ndarray, twist_fore_deg: np.ndarray):
    """True and sensed segment orientations (N, 13, 4): both elbows hinged about an axis rolled by
    roll_deg about the humerus, the upper arms swinging, the sensed arms twisted about their bones."""
    n = len(bend_deg)
    t = np.arange(n) / RATE_HZ
    true = np.tile(Rotation.identity().as_quat(), (n, len(SEGMENTS), 1))
    sensed = true.copy()
    for upper, fore, sign in (("LShoulder", "LForearm", -1.0), ("RShoulder", "RForearm", 1.0)):
        R_u = Rotation.from_euler("zy", np.column_stack([30 * np.sin(0.7 * t), 20 * np.sin(0.4 * t)]), degrees=True)
        roll = Rotation.from_rotvec(np.radians(roll_deg) * X)
        R_f = R_u * roll * Rotation.from_rotvec(np.outer(sign * np.radians(bend_deg), [0.0, 1.0, 0.0])) * roll.inv()
        true[:, SEG[upper]], true[:, SEG[fore]] = R_u.as_quat(), R_f.as_quat()
        sensed[:, SEG[upper]] = (R_u * Rotation.from_rotvec(np.outer(np.radians(twist_upper_deg), X))).as_quat()
        sensed[:, SEG[fore]] = (R_f * Rotation.from_rotvec(np.outer(np.radians(twist_fore_deg), X))).as_quat()
    return true, sensed


def _angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    return np.degrees((Rotation.from_quat(q_a).inv() * Rotation.from_quat(q_b)).magnitude())


def test_the_euler_split_of_either_elbow_returns_its_flexion():
    for sign in (-1.0, 1.0):
        q = Rotation.from_rotvec([[0.0, sign * 1.2, 0.0]]).as_quat()
        a, b, c = elbow_euler_rad(q, sign)[0]
        assert b == pytest.approx(1.2, abs=1e-9)
        assert np.angle(np.exp(1j * a)) == pytest.approx(0.0, abs=1e-9)
        assert np.angle(np.exp(1j * c)) == pytest.approx(0.0, abs=1e-9)


def test_a_growing_sleeve_twist_is_taken_out_and_the_elbows_own_roll_kept():
    n = int(30 * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    bend = 45.0 + 45.0 * np.sin(2 * np.pi * 0.3 * t - np.pi / 2) + 10.0  # 10…100°, straight-ish at times
    # the sleeves' twist grows from zero after the T-pose (the calibration set the mountings there)
    twist_upper, twist_fore = 25.0 * (t / t[-1]) ** 1.5 * (1.0 + 0.15 * np.sin(t)), -20.0 * (t / t[-1]) ** 1.5
    true, sensed = _arms(bend, roll_deg=25.0, twist_upper_deg=twist_upper, twist_fore_deg=twist_fore)
    corrected = elbow_twist_segments(sensed, RATE_HZ)
    for seg in ("LShoulder", "LForearm", "RShoulder", "RForearm"):
        before = _angle_deg(sensed[:, SEG[seg]], true[:, SEG[seg]])
        after = _angle_deg(corrected[:, SEG[seg]], true[:, SEG[seg]])
        assert before[-1] > 19.0
        assert np.mean(after) < 0.3 * np.mean(before) and after[-1] < 4.0, seg
    # the elbow's rolled hinge axis stays: the corrected elbow is still the true one's roll
    for upper, fore in (("LShoulder", "LForearm"), ("RShoulder", "RForearm")):
        rel_true = Rotation.from_quat(true[:, SEG[upper]]).inv() * Rotation.from_quat(true[:, SEG[fore]])
        rel = Rotation.from_quat(corrected[:, SEG[upper]]).inv() * Rotation.from_quat(corrected[:, SEG[fore]])
        assert np.median(np.degrees((rel_true.inv() * rel).magnitude())) < 3.0


def test_a_straight_elbow_is_left_alone():
    n = int(10 * RATE_HZ)
    _, sensed = _arms(np.full(n, 5.0), roll_deg=0.0, twist_upper_deg=np.linspace(0, 20, n),
                      twist_fore_deg=np.zeros(n))
    for a_hat, c_hat in elbow_twist_corrections(sensed, RATE_HZ).values():
        assert not a_hat.any() and not c_hat.any()
    np.testing.assert_allclose(elbow_twist_segments(sensed, RATE_HZ), sensed)


def test_wrong_shapes_are_refused():
    with pytest.raises(InputError, match="q_earth_seg"):
        elbow_twist_corrections(np.zeros((10, 12, 4)), RATE_HZ)
