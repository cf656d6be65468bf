import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.alignment import estimate_lag_s, resample_rotations
from eval.metrics import (
    angle_norm_profile_deg,
    error_correlation,
    error_vs_speed,
    joint_errors,
    mean_joint_speed_dps,
    summary_by_joint,
)


def smooth_rotations(t, k, seed=0):
    """(N, K, 4) joint rotations from sums of sinusoids on the rotation vector."""
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(0.2, 1.2, (k, 3, 3))
    amps = rng.uniform(0.1, 0.6, (k, 3, 3))
    rotvec = np.einsum("kab,nkab->nka", amps, np.sin(2 * np.pi * freqs[None] * t[:, None, None, None]))
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat().reshape(len(t), k, 4)


def test_known_error_rotation():
    gt = Rotation.random(40, random_state=3)
    delta = Rotation.from_rotvec(np.array([0.0, 0.0, np.radians(12.0)]))
    est = gt * delta
    e = joint_errors(gt.as_quat()[:, None], est.as_quat()[:, None])
    np.testing.assert_allclose(e["geodesic_deg"], 12.0, atol=1e-9)
    np.testing.assert_allclose(e["euler_norm_deg"], 12.0, atol=1e-9)  # a pure Z rotation: Euler ZXY = (12, 0, 0)
    q_neg = -est.as_quat()[:, None]  # q ≡ −q
    np.testing.assert_allclose(joint_errors(gt.as_quat()[:, None], q_neg)["geodesic_deg"], 12.0, atol=1e-9)


def test_nan_is_missing_not_zero():
    q = Rotation.random(10, random_state=1).as_quat()[:, None]
    est = q.copy()
    est[3] = np.nan
    e = joint_errors(q, est)["geodesic_deg"]
    assert np.isnan(e[3, 0]) and np.nansum(e) == pytest.approx(0.0, abs=1e-6)
    s = summary_by_joint(e)
    assert s["n"][0] == 9


@pytest.mark.parametrize("lag_s", [-0.23, 0.0, 0.137])
def test_lag_recovered(lag_s):
    t_gt = np.arange(0, 30, 1 / 30)
    t_imu = np.arange(0, 30, 1 / 100)
    q_gt = smooth_rotations(t_gt, 4)
    q_imu = smooth_rotations(t_imu - lag_s, 4)  # the estimate happens lag_s later
    s_gt = mean_joint_speed_dps(t_gt, q_gt)
    s_imu = mean_joint_speed_dps(t_imu, q_imu)
    lag, peak = estimate_lag_s(t_gt, s_gt, t_imu, s_imu, max_lag_s=0.5)
    assert lag == pytest.approx(lag_s, abs=0.005)
    assert peak > 0.9


def test_resample_rotations_matches_truth_and_marks_gaps():
    t_src = np.arange(0, 5, 1 / 200)
    t_dst = np.arange(-0.1, 5.1, 1 / 30)
    q_src = smooth_rotations(t_src, 2)
    valid = np.ones(len(t_src), bool)
    valid[400:420] = False
    out = resample_rotations(t_src, q_src, t_dst, valid)
    truth = smooth_rotations(t_dst, 2)
    inside = (t_dst >= 0) & (t_dst <= t_src[-1]) & ~((t_dst > t_src[399]) & (t_dst < t_src[420]))
    err = joint_errors(truth[inside], out[inside])["geodesic_deg"]
    assert np.nanmax(err) < 0.05
    assert np.all(np.isnan(out[t_dst < 0]))
    assert np.all(np.isnan(out[(t_dst > t_src[400]) & (t_dst < t_src[419])]))


def test_speed_bins_and_correlation(rng):
    t = np.arange(0, 10, 0.01)
    speed = np.column_stack([np.full(len(t), 30.0), np.full(len(t), 100.0)])
    err = np.column_stack([np.full(len(t), 5.0), np.full(len(t), 20.0)])
    table = error_vs_speed(err, speed)
    assert table["mean"][0] == 5.0 and table["mean"][1] == 20.0 and table["n"][2] == 0
    base = rng.normal(size=len(t))
    corr = error_correlation(np.column_stack([base, base * 2 + 0.01 * rng.normal(size=len(t)), rng.normal(size=len(t))]))
    assert corr[0, 1] > 0.99 and abs(corr[0, 2]) < 0.1


def test_angle_norm_profile():
    q = Rotation.from_rotvec(np.array([[[0.0, 0.0, np.radians(30)], [np.radians(10), 0.0, 0.0]]])).as_quat()
    np.testing.assert_allclose(angle_norm_profile_deg(q), [20.0])


def test_dead_joint_does_not_blank_the_correlation(rng):
    base = rng.normal(size=500)
    err = np.column_stack([base, 2 * base, np.full(500, np.nan)])
    corr = error_correlation(err)
    assert corr[0, 1] == pytest.approx(1.0)
    assert np.isnan(corr[0, 2]) and np.isnan(corr[2, 2])


def test_too_short_or_empty_inputs_are_input_errors():
    from gtcapture.errors import InputError
    with pytest.raises(InputError, match="2 samples"):
        mean_joint_speed_dps(np.zeros(1), np.zeros((1, 2, 4)))
    t = np.arange(0, 10, 0.01)
    with pytest.raises(InputError, match="fewer than 2 valid"):
        estimate_lag_s(t, np.sin(t), t, np.full(len(t), np.nan))
