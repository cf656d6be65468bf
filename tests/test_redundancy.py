"""Multi-IMU segment fusion with online mounting drift (fusion/redundancy.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from synthetic import GARMENT, geodesic_deg

from fusion.kinematics import segment_orientations
from fusion.redundancy import redundant_segment_orientations, weighted_quat_mean
from gtcapture.body import SEGMENTS
from gtcapture.errors import InputError

RATE_HZ = 100.0


def garment_orientations(rng, n, drift_imu=None, drift_deg=0.0):
    """Every segment turning smoothly; every IMU at its nominal mounting, except drift_imu whose
    mounting turns by up to drift_deg about its segment's x over the trial.  Returns
    q_earth_seg (n, 13, 4), q_earth_imu (n, I, 4), q_seg_imu (I, 4) (the T-pose mountings)."""
    t = np.arange(n) / RATE_HZ
    rv = rng.normal(0, 0.6, (len(SEGMENTS), 3))[None] * np.sin(2 * np.pi * 0.3 * t)[:, None, None]
    R_earth_seg = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(n, len(SEGMENTS), 4)
    q_seg_imu = np.array([Rotation.from_matrix(m.R_seg_imu).as_quat() for m in GARMENT.imus])
    q_earth_imu = np.full((n, len(GARMENT.imus), 4), np.nan)  # the gloves' hand IMUs: no segment here
    for i, s in ((i, SEGMENTS.index(m.segment)) for i, m in enumerate(GARMENT.imus) if m.segment in SEGMENTS):
        mount = Rotation.from_quat(q_seg_imu[i])
        if i == drift_imu:
            mount = Rotation.from_rotvec(np.radians(drift_deg) * np.clip(t / t[-1] * 2, 0, 1)[:, None] * [1, 0, 0]) * mount
        q_earth_imu[:, i] = (Rotation.from_quat(R_earth_seg[:, s]) * mount).as_quat()
    return R_earth_seg, q_earth_imu, q_seg_imu


def test_rigid_sensors_give_the_segments_exactly(rng):
    q_seg, q_imu, mounts = garment_orientations(rng, 300)
    est, weights = redundant_segment_orientations(q_imu, mounts, GARMENT, RATE_HZ)
    assert np.nanmax(geodesic_deg(est, q_seg)) < 1e-6
    assert all(np.allclose(w, 1.0) for w in weights.values())


def test_a_drifting_sensor_is_down_weighted(rng):
    drifting = next(m.id for m in GARMENT.imus if m.segment == "LShoulder" and m.role == "segment")
    s = SEGMENTS.index("LShoulder")
    q_seg, q_imu, mounts = garment_orientations(rng, 2000, drift_imu=drifting, drift_deg=30.0)
    est, weights = redundant_segment_orientations(q_imu, mounts, GARMENT, RATE_HZ)
    late = slice(1500, None)  # the sensor is 30° off by then
    err = geodesic_deg(est[late, s], q_seg[late, s])
    paper = segment_orientations(q_imu, mounts, GARMENT)[late, s]  # the paper's: that very sensor
    assert np.nanmean(geodesic_deg(paper, q_seg[late, s])) > 29.0
    assert np.nanmean(err) < 1.5
    k = [m.id for m in GARMENT.imus_on_segment("LShoulder")].index(drifting)
    assert weights["LShoulder"][late, k].max() < 0.05


def test_weighted_mean_ignores_quaternion_sign_and_missing_members(rng):
    q = Rotation.random(3, random_state=1).as_quat()
    base = np.stack([q[0], q[0], q[0]])[None]
    flipped = base * np.array([1, -1, 1])[None, :, None]
    assert np.allclose(np.abs(weighted_quat_mean(flipped, np.ones((1, 3)))), np.abs(q[0]))
    with_nan = base.copy()
    with_nan[0, 1] = np.nan
    assert np.allclose(np.abs(weighted_quat_mean(with_nan, np.ones((1, 3)))), np.abs(q[0]))
    assert np.isnan(weighted_quat_mean(np.full((1, 2, 4), np.nan), np.ones((1, 2)))).all()


def test_bad_shapes_are_named():
    with pytest.raises(InputError, match=r"q_earth_imu must be \(N, 38, 4\)"):
        redundant_segment_orientations(np.zeros((5, 3, 4)), np.zeros((38, 4)), GARMENT, RATE_HZ)
