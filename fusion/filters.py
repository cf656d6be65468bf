"""One API for the orientation filters, and the published error metric for comparing them.

`estimate_orientations` runs a filter over every IMU of a trial and returns q_earth_imu in the
project's conventions (x,y,z,w; earth frame ENU).  Filters:
- "madgwick": ours (fusion/madgwick.py), the paper's filter;
- "vqf": Laidig & Seel's VQF (package ``vqf``, ``VQF.updateBatch``; C++ loop; inputs must be
  C-contiguous float64; output w,x,y,z in ENU);
- "fusion": x-io Technologies' Fusion AHRS (package ``imufusion``; a Python loop over samples;
  gyroscope in °/s and accelerometer in g; w,x,y,z float32).  In imufusion 1.3.3 the
  ``AhrsSettings(convention=...)`` constructor keyword is silently ignored (measured: NWU
  either way), so settings are assigned as attributes, and ENU is requested explicitly.
Each adapter converts units and quaternion order once, here.

`orientation_rmse_deg` is BROAD's metric (Laidig et al., *Data* 6(7):72, 2021,
``example_code/broad_utils.py``): the error quaternion q_est ⊗ q_ref⁻¹ in the earth frame is
split into heading (rotation about the vertical) and inclination; RMSE over the given samples,
ignoring NaN references.  Both orientations must be in the same earth frame (ENU here), so the
only constant heading offset — NWU vs ENU — is removed by the conversion in the adapters.
"""

from __future__ import annotations

import numpy as np

from fusion.madgwick import madgwick_orientations
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw, wxyz_to_xyzw

FILTERS = ("madgwick", "vqf", "fusion")
# β = 0.12 rad/s is the gain with the lowest mean error over all 39 BROAD trials (the
# authors' "TAGP", published_results/results_madgwick_average_rmse.json).
DEFAULT_BETA = 0.12
G_MPS2 = 9.80665  # standard gravity, to give imufusion accelerations in g


def estimate_orientations(
    acc_mps2: np.ndarray,
    gyr_radps: np.ndarray,
    mag_uT: np.ndarray | None,
    rate_hz: float,
    *,
    filter: str = "madgwick",
    beta: float = DEFAULT_BETA,
    zeta: float = 0.0,
    q0: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    reference_field: str = "paper",
) -> np.ndarray:
    """Orientation of every IMU over a trial.

    acc_mps2 : (N, I, 3) m/s², gyr_radps : (N, I, 3) rad/s, mag_uT : (N, I, 3) µT or None
        (6-axis mode, heading unobserved); each in its sensor frame imu<k>.
    rate_hz : sampling rate of the rows (Hz).
    filter : "madgwick" | "vqf" | "fusion".
    beta, zeta, reference_field : Madgwick gain (rad/s), gyro-bias gain, reference field
        (see fusion/madgwick.py); q0 : (I, 4) x,y,z,w initial q_enu_imu (Madgwick only).
    valid : (N, I) bool; invalid rows are skipped (the filter state is held) and give NaN.
    Returns q_earth_imu (N, I, 4) float64 x,y,z,w, earth = ENU.
    """
    if filter not in FILTERS:
        raise InputError(f"filter must be one of {FILTERS}, got {filter!r}")
    if filter == "madgwick":
        return madgwick_orientations(acc_mps2, gyr_radps, mag_uT, rate_hz, beta=beta, zeta=zeta, q0=q0,
                                     valid=valid, reference_field=reference_field)
    if q0 is not None:
        raise InputError(f"q0 is supported by the Madgwick filter only, not {filter!r}")
    acc, gyr, mag, valid = _checked(acc_mps2, gyr_radps, mag_uT, rate_hz, valid)
    run = _run_vqf if filter == "vqf" else _run_imufusion
    out = np.full(acc.shape[:2] + (4,), np.nan)
    for i in range(acc.shape[1]):
        rows = np.flatnonzero(valid[:, i])
        if rows.size:
            out[rows, i] = run(acc[rows, i], gyr[rows, i], None if mag is None else mag[rows, i], rate_hz)
    return out


def _checked(acc, gyr, mag, rate_hz, valid):
    acc = np.asarray(acc, dtype=np.float64)
    gyr = np.asarray(gyr, dtype=np.float64)
    if acc.ndim != 3 or acc.shape[2] != 3 or gyr.shape != acc.shape:
        raise InputError(f"acc_mps2 and gyr_radps must both be (N, I, 3), got {acc.shape} and {gyr.shape}")
    if mag is not None:
        mag = np.asarray(mag, dtype=np.float64)
        if mag.shape != acc.shape:
            raise InputError(f"mag_uT must match acc_mps2 {acc.shape}, got {mag.shape}")
    if not rate_hz > 0:
        raise InputError(f"rate_hz must be > 0, got {rate_hz}")
    finite = np.isfinite(acc).all(-1) & np.isfinite(gyr).all(-1)
    if mag is not None:
        finite &= np.isfinite(mag).all(-1)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != acc.shape[:2]:
            raise InputError(f"valid must be (N, I) = {acc.shape[:2]}, got {valid.shape}")
        finite &= valid
    return acc, gyr, mag, finite


def _run_vqf(acc, gyr, mag, rate_hz):
    """One IMU through VQF: (n, 3) arrays → q_enu_imu (n, 4) x,y,z,w."""
    from vqf import VQF

    f = VQF(1.0 / rate_hz)
    if mag is None:
        res = f.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc))
        return wxyz_to_xyzw(res["quat6D"])
    res = f.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), np.ascontiguousarray(mag))
    return wxyz_to_xyzw(res["quat9D"])


def _run_imufusion(acc, gyr, mag, rate_hz):
    """One IMU through x-io Fusion (defaults except rate and ENU): → q_enu_imu (n, 4) x,y,z,w."""
    import imufusion

    settings = imufusion.AhrsSettings()
    settings.sample_rate = float(rate_hz)
    settings.convention = imufusion.CONVENTION_ENU
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    gyr_dps = np.rad2deg(gyr)
    acc_g = acc / G_MPS2
    out = np.empty((len(acc), 4))
    if mag is None:
        for t in range(len(acc)):
            ahrs.update_no_magnetometer(gyr_dps[t], acc_g[t])
            out[t] = ahrs.get_quaternion()
    else:
        for t in range(len(acc)):
            ahrs.update(gyr_dps[t], acc_g[t], mag[t])
            out[t] = ahrs.get_quaternion()
    out /= np.linalg.norm(out, axis=1, keepdims=True)  # float32 output, renormalised in float64
    return wxyz_to_xyzw(out)


def orientation_rmse_deg(q_est_xyzw: np.ndarray, q_ref_xyzw: np.ndarray, mask: np.ndarray | None = None
                         ) -> dict[str, float]:
    """BROAD's total / heading / inclination RMSE (degrees) of q_est against q_ref.

    q_est_xyzw, q_ref_xyzw : (N, 4) x,y,z,w q_earth_imu, same earth frame (z up); NaN rows in either are
        ignored.  mask : (N,) bool, the samples to score (BROAD's ``movement``), default all.
    Returns {"total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg"}.
    """
    q_est = np.asarray(q_est_xyzw, dtype=np.float64)
    q_ref = np.asarray(q_ref_xyzw, dtype=np.float64)
    if q_est.shape != q_ref.shape or q_est.ndim != 2 or q_est.shape[1] != 4:
        raise InputError(f"q_est and q_ref must both be (N, 4), got {q_est.shape} and {q_ref.shape}")
    if mask is None:
        mask = np.ones(len(q_est), bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (len(q_est),):
        raise InputError(f"mask must be (N,) = ({len(q_est)},), got {mask.shape}")
    a = q_est / np.linalg.norm(q_est, axis=1, keepdims=True)
    b = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
    # error quaternion in the earth frame: e = a ⊗ b*
    e = quat_multiply_xyzw(a, quat_conjugate_xyzw(b))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    ez, ew = e[:, 2], e[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        total = 2.0 * np.arccos(np.clip(np.abs(ew), 0.0, 1.0))
        heading = 2.0 * np.arctan(np.abs(ez / ew))
        inclination = 2.0 * np.arccos(np.clip(np.sqrt(ew**2 + ez**2), 0.0, 1.0))

    def rmse(err):
        return float(np.rad2deg(np.sqrt(np.nanmean(err[mask] ** 2))))

    return dict(total_rmse_deg=rmse(total), heading_rmse_deg=rmse(heading), inclination_rmse_deg=rmse(inclination))
