"""Sensor-to-segment calibration from the initial T-pose (Xiao & Zarar, Sec. III-C).

Before moving, the subject holds a T-pose facing north; all joint angles are zero there, so
every segment frame is the body's T-pose frame: R_earth_seg(T) = R_EARTH_BODY_TPOSE (x = left,
y = up, z = forward; forward = north).  Each sensor's mounting follows from its filtered
orientation over the held window:

    R_seg_imu = R_earth_seg(T)ᵀ R_earth_imu(T).

"North" is the filter's north, i.e. magnetic north for a MARG filter.  A studio whose
pre-marked north is true north differs by the declination (15° in Redmond), which would
rotate every calibrated mounting about the vertical and bias the joint angles (a heading
error C at calibration turns R_parent_child into C R C ᵀ).  ``facing="estimate"`` measures the
subject's facing instead, from the garment's nominal mountings (fusion/garment.json): each
sensor gives a forward direction R_earth_imu(T) R_seg_imu,nominalᵀ z_body, and their robust
circular mean is the heading.

The T-pose window is found from the data: the first interval of at least `min_duration_s` in
which nearly all IMUs are still (moving standard deviation of the gyroscope and accelerometer
below thresholds; standard deviations, not magnitudes, so a constant gyroscope bias does not
matter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from gtcapture.errors import InputError
from gtcapture.frames import R_EARTH_BODY_TPOSE, quat_multiply_xyzw

# Stillness thresholds for a held pose.  A standing person's sway during a T-pose moves limbs
# by ≲ 2–3 °/s; the LSM9DS0 gyro noise at 760 Hz is ≈ 0.6 °/s RMS and its accelerometer noise
# ≈ 0.03 m/s² RMS (datasheet / gtcapture.sim.garment).  0.1 rad/s (5.7 °/s) and 0.4 m/s² leave
# margin over both and are far below any deliberate movement.
STILL_GYR_STD_RADPS = 0.1
STILL_ACC_STD_MPS2 = 0.4
STILL_WINDOW_S = 0.25
STILL_IMU_FRACTION = 0.9
MIN_TPOSE_S = 1.0


@dataclass(frozen=True)
class TposeCalibration:
    """Result of `calibrate_segments`: q_seg_imu (I, 4) x,y,z,w mountings; the facing heading
    used (rad, counter-clockwise from north, ENU); the T-pose window."""

    q_seg_imu: np.ndarray
    facing_heading_rad: float
    window: "TposeWindow"


@dataclass(frozen=True)
class TposeWindow:
    """Samples [start, stop) of the held T-pose; t_start_s, t_stop_s on the samples' clock."""

    start: int
    stop: int
    t_start_s: float
    t_stop_s: float


def stillness(gyr_radps: np.ndarray, acc_mps2: np.ndarray, rate_hz: float, *, valid: np.ndarray | None = None,
              window_s: float = STILL_WINDOW_S) -> np.ndarray:
    """Fraction (N,) of IMUs that are still at each sample.

    gyr_radps, acc_mps2 : (N, I, 3).  An IMU is still where the moving (window_s) standard
    deviation of its gyroscope is < STILL_GYR_STD_RADPS and of its accelerometer is
    < STILL_ACC_STD_MPS2 (norms over the three axes); invalid samples count as not still.
    """
    size = max(3, int(round(window_s * rate_hz)))

    def moving_std(x):
        mean = uniform_filter1d(x, size, axis=0, mode="nearest")
        mean_sq = uniform_filter1d(x * x, size, axis=0, mode="nearest")
        return np.sqrt(np.clip(mean_sq - mean * mean, 0.0, None).sum(axis=-1))

    gyr = np.nan_to_num(np.asarray(gyr_radps, dtype=np.float64), nan=1e3)
    acc = np.nan_to_num(np.asarray(acc_mps2, dtype=np.float64), nan=1e3)
    still = (moving_std(gyr) < STILL_GYR_STD_RADPS) & (moving_std(acc) < STILL_ACC_STD_MPS2)
    if valid is not None:
        still &= np.asarray(valid, dtype=bool)
    return still.mean(axis=1)


def detect_tpose_window(t_s: np.ndarray, gyr_radps: np.ndarray, acc_mps2: np.ndarray, *,
                        valid: np.ndarray | None = None, min_duration_s: float = MIN_TPOSE_S,
                        imu_fraction: float = STILL_IMU_FRACTION, source: str | None = None) -> TposeWindow:
    """The initial held T-pose: the first run of samples, at least min_duration_s long, where at
    least imu_fraction of the IMUs are still (see `stillness`).

    t_s : (N,) s, uniform; gyr_radps, acc_mps2 : (N, I, 3); valid : (N, I) bool.
    Returns the whole still run, minus STILL_WINDOW_S/2 at each end (the moving window smears
    motion into its neighbourhood).  Raises InputError when there is none (naming `source`).
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    gyr = np.asarray(gyr_radps)
    if gyr.ndim != 3 or gyr.shape[0] != len(t_s) or np.shape(acc_mps2) != gyr.shape:
        raise InputError(f"gyr_radps and acc_mps2 must be (N={len(t_s)}, I, 3), got {gyr.shape} and "
                         f"{np.shape(acc_mps2)}", source=source)
    if len(t_s) < 2:
        raise InputError("too few samples to find a T-pose", source=source)
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    still = stillness(gyr, acc_mps2, rate_hz, valid=valid) >= imu_fraction
    # runs of consecutive still samples
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    margin = int(round(STILL_WINDOW_S / 2 * rate_hz))
    for a, b in zip(starts, stops):
        a2, b2 = (a + margin if a > 0 else a), (b - margin if b < len(t_s) else b)
        if b2 - a2 >= 2 and t_s[b2 - 1] - t_s[a2] >= min_duration_s:
            return TposeWindow(int(a2), int(b2), float(t_s[a2]), float(t_s[b2 - 1]))
    longest = max((t_s[b - 1] - t_s[a] for a, b in zip(starts, stops)), default=0.0)
    raise InputError(
        f"no T-pose found: no interval of ≥ {min_duration_s:.2f} s in which ≥ {imu_fraction:.0%} of the IMUs are "
        f"still (gyro std < {STILL_GYR_STD_RADPS} rad/s, acc std < {STILL_ACC_STD_MPS2} m/s² over "
        f"{STILL_WINDOW_S} s); the longest such interval lasts {longest:.2f} s. The trial must start with the "
        f"subject holding the calibration T-pose", source=source)


def facing_heading_rad(q_earth_imu_tpose: np.ndarray, garment: Garment, *, outlier_deg: float = 30.0) -> float:
    """The subject's facing at the T-pose, as a heading (rad, counter-clockwise from north about
    up, ENU), estimated from the nominal mountings of the garment.

    q_earth_imu_tpose : (I, 4) x,y,z,w, each IMU's orientation over the T-pose.  Each sensor
    votes with the horizontal direction of the body's forward axis; the circular mean is taken
    twice, the second time without votes more than outlier_deg from the first.
    """
    R_seg_imu_nominal = np.array([m.R_seg_imu for m in garment.imus])
    forward_body = np.array([0.0, 0.0, 1.0])
    # forward_earth = R_earth_imu R_seg_imuᵀ forward_seg; the segment is body-aligned at the T-pose
    have = np.all(np.isfinite(q_earth_imu_tpose), axis=1)  # sensors without data do not vote
    forward = np.full((len(have), 3), np.nan)
    forward[have] = Rotation.from_quat(q_earth_imu_tpose[have]).apply(
        np.einsum("kji,j->ki", R_seg_imu_nominal[have], forward_body))
    heading = np.arctan2(-forward[:, 0], forward[:, 1])  # Rz(ψ) (0, 1, 0) = (−sin ψ, cos ψ, 0)
    ok = np.isfinite(heading) & (np.hypot(forward[:, 0], forward[:, 1]) > 0.3)
    if not ok.any():
        raise InputError("cannot estimate the facing: no sensor has a usable horizontal forward direction")
    mean = np.angle(np.exp(1j * heading[ok]).mean())
    inlier = ok & (np.abs(np.angle(np.exp(1j * (heading - mean)))) < np.radians(outlier_deg))
    if inlier.any():
        mean = np.angle(np.exp(1j * heading[inlier]).mean())
    return float(mean)


def calibrate_segments(q_earth_imu: np.ndarray, window: TposeWindow, *, facing: str | float = "north",
                       garment: Garment | None = None) -> TposeCalibration:
    """Mounting of every IMU on its segment from the T-pose window.

    q_earth_imu : (N, I, 4) x,y,z,w filter output (NaN where invalid).
    window : the held T-pose (`detect_tpose_window`).
    facing : "north" (the paper: the subject faces the filter's north), "estimate" (measured
        with `facing_heading_rad`, needs `garment`), or a heading in rad (counter-clockwise from
        north, ENU).
    Returns a TposeCalibration whose q_seg_imu (I, 4) x,y,z,w is R_seg_imu =
    (R_z(ψ) R_EARTH_BODY_TPOSE)ᵀ mean R_earth_imu over the window (scipy's chordal quaternion mean);
    NaN rows for sensors with no valid sample in the window (InputError if that is all of them).
    """
    q = np.asarray(q_earth_imu, dtype=np.float64)
    if q.ndim != 3 or q.shape[2] != 4:
        raise InputError(f"q_earth_imu must be (N, I, 4), got {q.shape}")
    if not 0 <= window.start < window.stop <= len(q):
        raise InputError(f"T-pose window [{window.start}, {window.stop}) is outside the {len(q)} samples")
    held = q[window.start:window.stop]
    mean = np.empty((q.shape[1], 4))
    for i in range(q.shape[1]):
        rows = held[:, i][np.all(np.isfinite(held[:, i]), axis=1)]
        # a sensor without data in the window (dead, or lost packets) stays uncalibrated: NaN
        mean[i] = Rotation.from_quat(rows).mean().as_quat() if len(rows) else np.nan
    if not np.isfinite(mean).all(axis=1).any():
        raise InputError(f"no IMU has a valid orientation in the T-pose window "
                         f"{window.t_start_s:.2f}–{window.t_stop_s:.2f} s")
    if isinstance(facing, str):
        if facing == "north":
            psi = 0.0
        elif facing == "estimate":
            if garment is None:
                raise InputError('facing="estimate" needs the garment layout')
            if len(garment.imus) != q.shape[1]:
                raise InputError(f"garment has {len(garment.imus)} IMUs, orientations have {q.shape[1]}")
            psi = facing_heading_rad(mean, garment)
        else:
            raise InputError(f'facing must be "north", "estimate" or a heading in rad, got {facing!r}')
    else:
        psi = float(facing)
    R_earth_seg_tpose = Rotation.from_euler("z", psi) * Rotation.from_matrix(R_EARTH_BODY_TPOSE)
    return TposeCalibration(quat_multiply_xyzw(R_earth_seg_tpose.inv().as_quat(), mean), psi, window)
