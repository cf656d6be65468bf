"""Madgwick filter: fast kernel vs readable reference, vs the ahrs package, and synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.madgwick import (
    enu_from_nwu_wxyz,
    initial_orientation_nwu,
    madgwick_orientations,
    madgwick_reference,
    nwu_wxyz_from_enu,
)
from gtcapture.errors import InputError
from gtcapture.frames import canonical_quaternion
from tests.synthetic import B_EARTH_ENU_UT, G_MPS2, geodesic_deg, smooth_rotations, synthetic_imu_readings


@pytest.fixture(scope="module")
def trajectory():
    rng = np.random.default_rng(5)
    rate = 200.0
    t = np.arange(0, 12.0, 1 / rate)
    rots, gyr = smooth_rotations(t, rng, 3)
    acc, gyr, mag = synthetic_imu_readings(rots, gyr)
    noise = np.random.default_rng(6)
    return dict(rate=rate, t=t, rots=rots, acc=acc + noise.normal(0, 0.05, acc.shape),
                gyr=gyr + noise.normal(0, 0.01, gyr.shape), mag=mag + noise.normal(0, 0.3, mag.shape))


@pytest.mark.parametrize("reference_field", ["paper", "madgwick_ahrs_c"])
@pytest.mark.parametrize("with_mag", [True, False])
def test_kernel_matches_reference(trajectory, reference_field, with_mag):
    d = trajectory
    n = 1500
    acc, gyr = d["acc"][:n].copy(), d["gyr"][:n] + 0.02  # a gyro bias so ζ has something to do
    acc[300:310] = 0.0  # no accelerometer reading: gyroscope-only steps
    mag = d["mag"][:n].copy() if with_mag else None
    if with_mag:
        mag[100:150] = 0.0  # no magnetometer reading: IMU-mode steps
    # Start 10° off the truth: at an exact start f ≈ 0 and the normalised gradient (eq. 44) is
    # the direction of rounding noise, which two correct implementations round differently.
    q0 = (Rotation.from_quat([R[0].as_quat() for R in d["rots"]]) * Rotation.from_rotvec([0.17, 0.0, 0.05])).as_quat()
    fast = madgwick_orientations(acc, gyr, mag, d["rate"], beta=0.1, zeta=0.02, q0=q0, reference_field=reference_field)
    for i in range(acc.shape[1]):
        ref = madgwick_reference(acc[:, i], gyr[:, i], None if mag is None else mag[:, i], d["rate"],
                                 beta=0.1, zeta=0.02, q0_wxyz=nwu_wxyz_from_enu(q0[i]), reference_field=reference_field)
        np.testing.assert_allclose(canonical_quaternion(enu_from_nwu_wxyz(ref)), canonical_quaternion(fast[:, i]), atol=1e-10)


def test_reference_matches_ahrs_package(trajectory):
    """Cross-check one update at a time against ahrs' Madgwick (the paper's form, ζ = 0)."""
    ahrs_filters = pytest.importorskip("ahrs.filters")
    d = trajectory
    acc, gyr, mag = d["acc"][:400, 0], d["gyr"][:400, 0], d["mag"][:400, 0]
    f = ahrs_filters.Madgwick(frequency=d["rate"], gain=0.1)
    q = nwu_wxyz_from_enu((d["rots"][0][0] * Rotation.from_rotvec([0.0, 0.2, 0.1])).as_quat())
    ours = madgwick_reference(acc, gyr, mag, d["rate"], beta=0.1, q0_wxyz=q)
    for t in range(len(acc)):
        q = np.array(f.updateMARG(q, gyr[t], acc[t], mag[t]), dtype=float)
        np.testing.assert_allclose(q, ours[t], atol=1e-10)


def test_initial_orientation_recovers_pose():
    rng = np.random.default_rng(1)
    R = Rotation.random(50, random_state=2)
    acc = R.inv().apply([0, 0, G_MPS2]) + rng.normal(0, 1e-9, (50, 3))
    mag = R.inv().apply(B_EARTH_ENU_UT)
    q_enu = enu_from_nwu_wxyz(initial_orientation_nwu(acc, mag))
    assert geodesic_deg(q_enu, R.as_quat()).max() < 1e-6
    # without a magnetometer the inclination is still right
    q_tilt = Rotation.from_quat(enu_from_nwu_wxyz(initial_orientation_nwu(acc, None)))
    up_err = np.degrees(np.arccos(np.clip(np.sum(q_tilt.inv().apply([0, 0, 1]) * R.inv().apply([0, 0, 1]), 1), -1, 1)))
    assert up_err.max() < 1e-4  # arccos near 1 resolves ~1e-6°


def test_tracks_synthetic_truth(trajectory):
    d = trajectory
    q = madgwick_orientations(d["acc"], d["gyr"], d["mag"], d["rate"], beta=0.1)
    truth = np.stack([R.as_quat() for R in d["rots"]], axis=1)
    err = geodesic_deg(q[d["t"] > 2.0], truth[d["t"] > 2.0])
    assert np.mean(err) < 2.0, np.mean(err)


def test_converges_from_wrong_start_and_zeta_removes_gyro_bias():
    rate, n = 100.0, 6000
    R = Rotation.from_euler("xyz", [20, -10, 70], degrees=True)
    acc = np.broadcast_to(R.inv().apply([0, 0, G_MPS2]), (n, 1, 3))
    mag = np.broadcast_to(R.inv().apply(B_EARTH_ENU_UT), (n, 1, 3))
    gyr = np.broadcast_to(np.array([0.0, 0.0, 0.05]), (n, 1, 3))  # 2.9 °/s bias about z
    q0 = Rotation.from_euler("z", 100, degrees=True).as_quat()[None]
    plain = madgwick_orientations(acc, gyr, mag, rate, beta=0.05, q0=q0)
    with_bias = madgwick_orientations(acc, gyr, mag, rate, beta=0.05, zeta=0.05, q0=q0)
    err_plain = geodesic_deg(plain[-1], R.as_quat()[None])[0]
    err_bias = geodesic_deg(with_bias[-1], R.as_quat()[None])[0]
    assert geodesic_deg(plain[0], R.as_quat()[None])[0] > 20.0  # started wrong
    assert err_bias < 0.2 < err_plain, (err_plain, err_bias)


def test_invalid_samples_hold_state(trajectory):
    d = trajectory
    acc, gyr, mag = d["acc"][:600], d["gyr"][:600], d["mag"][:600]
    valid = np.ones(acc.shape[:2], bool)
    valid[200:260, 1] = False
    q = madgwick_orientations(acc, gyr, mag, d["rate"], beta=0.1, valid=valid)
    assert np.isnan(q[200:260, 1]).all() and np.isfinite(q[:, [0, 2]]).all()
    keep = np.flatnonzero(valid[:, 1])
    q_skip = madgwick_orientations(acc[keep, 1:2], gyr[keep, 1:2], mag[keep, 1:2], d["rate"], beta=0.1)
    np.testing.assert_allclose(q[keep, 1], q_skip[:, 0], atol=1e-12)


def test_conversions_round_trip():
    q = Rotation.random(20, random_state=3).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(enu_from_nwu_wxyz(nwu_wxyz_from_enu(q)) * q, -1)), 1.0, atol=1e-12)


def test_bad_input_is_rejected():
    acc = np.zeros((10, 2, 3))
    with pytest.raises(InputError, match="gyr_radps"):
        madgwick_orientations(acc, np.zeros((10, 3, 3)), None, 100.0, beta=0.1)
    with pytest.raises(InputError, match="rate_hz"):
        madgwick_orientations(acc, acc, None, 0.0, beta=0.1)
    with pytest.raises(InputError, match="reference_field"):
        madgwick_orientations(acc, acc, acc, 100.0, beta=0.1, reference_field="half")
    with pytest.raises(InputError, match="q0"):
        madgwick_orientations(acc, acc, acc, 100.0, beta=0.1, q0=np.zeros((3, 4)))
