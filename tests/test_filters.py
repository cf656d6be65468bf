"""The common filter API: every adapter in ENU x,y,z,w on synthetic truth, gaps, the metric."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.filters import FILTERS, estimate_orientations, orientation_rmse_deg
from gtcapture.errors import InputError
from tests.synthetic import geodesic_deg, smooth_rotations, synthetic_imu_readings

RATE_HZ = 200.0


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 20.0, 1 / RATE_HZ)
    rots, gyr = smooth_rotations(t, rng, 2, amplitude_rad=0.8)
    acc, gyr, mag = synthetic_imu_readings(rots, gyr)
    truth = np.stack([R.as_quat() for R in rots], axis=1)
    return dict(t=t, acc=acc, gyr=gyr, mag=mag, truth=truth)


@pytest.mark.parametrize("filter", FILTERS)
def test_every_filter_tracks_truth_in_enu(data, filter):
    q = estimate_orientations(data["acc"], data["gyr"], data["mag"], RATE_HZ, filter=filter)
    assert q.shape == data["truth"].shape and q.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    settled = data["t"] > 5.0  # imufusion ramps its gain over a 3 s start-up
    err = geodesic_deg(q[settled], data["truth"][settled])
    assert np.mean(err) < 2.0, (filter, np.mean(err))


@pytest.mark.parametrize("filter", FILTERS)
def test_imu_only_mode_gets_the_inclination(data, filter):
    q = estimate_orientations(data["acc"], data["gyr"], None, RATE_HZ, filter=filter)
    settled = data["t"] > 5.0
    up_est = Rotation.from_quat(q[settled].reshape(-1, 4)).inv().apply([0, 0, 1])
    up_true = Rotation.from_quat(data["truth"][settled].reshape(-1, 4)).inv().apply([0, 0, 1])
    tilt = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1, 1)))
    assert np.mean(tilt) < 2.0, (filter, np.mean(tilt))


@pytest.mark.parametrize("filter", FILTERS)
def test_invalid_rows_are_nan_and_skipped(data, filter):
    valid = np.ones(data["acc"].shape[:2], bool)
    valid[1000:1100, 0] = False
    acc = data["acc"].copy()
    acc[1000:1100, 0] = 1e6  # not data: must not be used
    q = estimate_orientations(acc, data["gyr"], data["mag"], RATE_HZ, filter=filter, valid=valid)
    assert np.isnan(q[1000:1100, 0]).all() and np.isfinite(q[:, 1]).all() and np.isfinite(q[1100:, 0]).all()


def test_rejections():
    z = np.zeros((5, 1, 3))
    with pytest.raises(InputError, match="filter must be"):
        estimate_orientations(z, z, z, 100.0, filter="kalman")
    with pytest.raises(InputError, match="q0"):
        estimate_orientations(z, z, z, 100.0, filter="vqf", q0=np.array([[0, 0, 0, 1.0]]))
    with pytest.raises(InputError, match="valid"):
        estimate_orientations(z, z, z, 100.0, filter="fusion", valid=np.ones((4, 1), bool))


def test_metric_separates_heading_and_inclination():
    ref = Rotation.random(50, random_state=1)
    heading = Rotation.from_euler("z", 10, degrees=True) * ref  # 10° about the earth vertical
    e = orientation_rmse_deg(heading.as_quat(), ref.as_quat())
    assert e["heading_rmse_deg"] == pytest.approx(10.0) and e["total_rmse_deg"] == pytest.approx(10.0)
    assert e["inclination_rmse_deg"] == pytest.approx(0.0, abs=1e-5)
    tilt = Rotation.from_euler("x", 5, degrees=True) * ref
    e = orientation_rmse_deg(tilt.as_quat(), ref.as_quat())
    assert e["inclination_rmse_deg"] == pytest.approx(5.0) and e["heading_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    # NaN references are skipped; the mask selects samples
    q_ref = ref.as_quat()
    q_ref[:10] = np.nan
    mask = np.arange(50) < 30
    e = orientation_rmse_deg(heading.as_quat(), q_ref, mask)
    assert e["total_rmse_deg"] == pytest.approx(10.0)
