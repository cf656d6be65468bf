"""Error metrics of joint-angle estimates against ground truth, as the paper analyses them.

- per joint (Fig. 7, Table III): the error rotation E = R_gtᵀ R_est of each joint, reported as
  the norm of its Euler angles (the paper's measure; order stated, ZXY as the body-model BVH)
  and as the geodesic angle |E|;
- over time (Fig. 8): the mean over joints of each system's joint-angle norm;
- against speed (Fig. 9): error binned by the ground truth's joint angular speed, deg/s;
- correlations (Fig. 10): Pearson correlation between the joints' error time series.
All functions are pure over arrays; NaN marks missing samples and is ignored.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError

EULER_ORDER = "ZXY"  # intrinsic, as the body model's BVH channels
# Fig. 9 bins in deg/s; the paper's first bin is 0–72 dps.
SPEED_BINS_DPS = (0.0, 72.0, 144.0, 216.0, 288.0, 360.0, np.inf)


def _rotations(q_xyzw: np.ndarray) -> tuple[Rotation, np.ndarray]:
    flat = q_xyzw.reshape(-1, 4)
    ok = np.all(np.isfinite(flat), axis=1)
    safe = np.where(ok[:, None], flat, [0.0, 0.0, 0.0, 1.0])
    return Rotation.from_quat(safe), ok


def joint_errors(q_gt_xyzw: np.ndarray, q_est_xyzw: np.ndarray, euler_order: str = EULER_ORDER) -> dict[str, np.ndarray]:
    """Per-sample, per-joint errors of (N, K, 4) estimates against (N, K, 4) ground truth.

    Returns {"geodesic_deg": (N, K), "euler_norm_deg": (N, K), "euler_deg": (N, K, 3)} with NaN
    where either input is NaN.
    """
    shape = q_gt_xyzw.shape[:-1]
    r_gt, ok_gt = _rotations(q_gt_xyzw)
    r_est, ok_est = _rotations(q_est_xyzw)
    err = r_gt.inv() * r_est
    ok = (ok_gt & ok_est).reshape(shape)
    geodesic = np.where(ok, np.degrees(err.magnitude()).reshape(shape), np.nan)
    euler = err.as_euler(euler_order, degrees=True).reshape(shape + (3,))
    euler[~ok] = np.nan
    return {"geodesic_deg": geodesic, "euler_norm_deg": np.linalg.norm(euler, axis=-1), "euler_deg": euler}


def summary_by_joint(err_deg: np.ndarray) -> dict[str, np.ndarray]:
    """(N, K) errors → mean, std, median, p95, rms (K,) each, and n (K,) valid samples."""
    return {
        "mean": np.nanmean(err_deg, axis=0),
        "std": np.nanstd(err_deg, axis=0),
        "median": np.nanmedian(err_deg, axis=0),
        "p95": np.nanpercentile(err_deg, 95, axis=0),
        "rms": np.sqrt(np.nanmean(err_deg**2, axis=0)),
        "n": np.sum(np.isfinite(err_deg), axis=0),
    }


def angle_norm_profile_deg(q_xyzw: np.ndarray) -> np.ndarray:
    """(N, K, 4) joint rotations → (N,) mean joint-angle magnitude over joints, degrees (Fig. 8)."""
    r, ok = _rotations(q_xyzw)
    mag = np.where(ok, np.degrees(r.magnitude()), 0.0).reshape(q_xyzw.shape[:-1])
    count = ok.reshape(q_xyzw.shape[:-1]).sum(axis=1)
    return np.where(count > 0, mag.sum(axis=1) / np.maximum(count, 1), np.nan)


def joint_speed_dps(t_s: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """(N, K) angular speed of each joint rotation, deg/s (central differences on the rotation
    group); NaN next to missing samples."""
    n, k, _ = q_xyzw.shape
    if n < 2:
        raise InputError(f"need at least 2 samples for a speed, got {n}")
    r0, ok0 = _rotations(q_xyzw[:-1])
    r1, ok1 = _rotations(q_xyzw[1:])
    step = np.where(ok0 & ok1, np.degrees((r0.inv() * r1).magnitude()), np.nan).reshape(n - 1, k)
    rate = step / np.diff(t_s)[:, None]
    out = np.empty((n, k))
    out[0], out[-1] = rate[0], rate[-1]
    out[1:-1] = 0.5 * (rate[1:] + rate[:-1])
    return out


def mean_joint_speed_dps(t_s: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """(N,) mean over joints of joint_speed_dps, ignoring NaN (NaN where no joint is valid)."""
    speed = joint_speed_dps(t_s, q_xyzw)
    ok = np.isfinite(speed)
    count = ok.sum(axis=1)
    return np.where(count > 0, np.where(ok, speed, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan)


def error_vs_speed(err_deg: np.ndarray, speed_dps: np.ndarray, bins_dps=SPEED_BINS_DPS) -> dict[str, np.ndarray]:
    """Error statistics per speed bin over all joints: lo, hi (B,), mean, std (B,), n (B,)."""
    e, s = err_deg.reshape(-1), speed_dps.reshape(-1)
    ok = np.isfinite(e) & np.isfinite(s)
    e, s = e[ok], s[ok]
    lo, hi = np.array(bins_dps[:-1]), np.array(bins_dps[1:])
    which = np.digitize(s, bins_dps[1:-1])
    mean = np.array([e[which == b].mean() if np.any(which == b) else np.nan for b in range(len(lo))])
    std = np.array([e[which == b].std() if np.any(which == b) else np.nan for b in range(len(lo))])
    return {"lo": lo, "hi": hi, "mean": mean, "std": std, "n": np.bincount(which, minlength=len(lo))}


def error_correlation(err_deg: np.ndarray) -> np.ndarray:
    """(N, K) error time series → (K, K) Pearson correlation, each pair over the samples where both
    are valid (a joint that is never valid gets NaN, not the whole matrix)."""
    k = err_deg.shape[1]
    out = np.full((k, k), np.nan)
    ok = np.isfinite(err_deg)
    for a in range(k):
        for b in range(a, k):
            both = ok[:, a] & ok[:, b]
            x, y = err_deg[both, a], err_deg[both, b]
            if both.sum() > 2 and x.std() > 0 and y.std() > 0:
                out[a, b] = out[b, a] = np.corrcoef(x, y)[0, 1]
    return out
