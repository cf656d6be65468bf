"""Time alignment of the two systems (Kinect ground truth and garment estimate).

Both arrive on the trial (host) clock, but the garment's latency (fabric lag, network delay,
filter response — the paper's "sensor movement latency", Sec. IV-A) leaves a residual lag.  We
estimate it from the joint-angle *speed* profiles, which constant calibration offsets do not
affect, by normalised cross-correlation refined to sub-sample precision with a parabola, and
then resample the estimate onto the ground truth's frame times by slerp.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from gtcapture.errors import InputError


def estimate_lag_s(t_ref_s: np.ndarray, x_ref: np.ndarray, t_est_s: np.ndarray, x_est: np.ndarray, *,
                   max_lag_s: float = 1.0, rate_hz: float = 100.0) -> tuple[float, float]:
    """Lag of `x_est` behind `x_ref`, s (positive: the estimate happens later), and the peak correlation.

    Both signals are interpolated on a common uniform grid over their overlap (NaNs are
    interpolated over).  The lag is searched in ±max_lag_s.
    """
    t0, t1 = max(t_ref_s[0], t_est_s[0]), min(t_ref_s[-1], t_est_s[-1])
    if t1 - t0 < 4 * max_lag_s:
        raise InputError(f"the two systems overlap for {max(t1 - t0, 0):.2f} s; need ≥ {4 * max_lag_s:.1f} s to align")
    grid = np.arange(t0, t1, 1.0 / rate_hz)

    def interp(t, x):
        ok = np.isfinite(x)
        if ok.sum() < 2:
            raise InputError("a system has fewer than 2 valid samples in the overlap; nothing to align")
        return np.interp(grid, t[ok], x[ok])

    a, b = interp(t_ref_s, x_ref), interp(t_est_s, x_est)
    max_shift = int(round(max_lag_s * rate_hz))
    # Slide the reference's central part over the estimate so every shift compares the same
    # number of samples (zero-padded full correlation biases the peak towards zero lag).
    core = a[max_shift: len(a) - max_shift]
    core = (core - core.mean()) / (np.linalg.norm(core - core.mean()) or 1.0)
    windows = np.lib.stride_tricks.sliding_window_view(b, len(core))
    windows = windows - windows.mean(axis=1, keepdims=True)
    norms = np.linalg.norm(windows, axis=1)
    corr = windows @ core / np.where(norms > 0, norms, 1.0)
    i = int(np.argmax(corr))
    shift = float(i - max_shift)
    if 0 < i < len(corr) - 1:  # parabolic refinement around the peak
        c_m, c_0, c_p = corr[i - 1], corr[i], corr[i + 1]
        denom = c_m - 2 * c_0 + c_p
        if denom < 0:
            shift += 0.5 * (c_m - c_p) / denom
    return shift / rate_hz, float(corr[i])


def resample_rotations(t_src_s: np.ndarray, q_src_xyzw: np.ndarray, t_dst_s: np.ndarray,
                       valid_src: np.ndarray | None = None) -> np.ndarray:
    """Slerp (N, K, 4) rotations from t_src_s onto t_dst_s (M,); NaN outside the source span
    and wherever a bracketing source sample is invalid (valid_src (N,) or (N, K) bool) or NaN."""
    t_src_s = np.asarray(t_src_s, dtype=np.float64)
    t_dst_s = np.asarray(t_dst_s, dtype=np.float64)
    q_src_xyzw = np.asarray(q_src_xyzw, dtype=np.float64)
    if q_src_xyzw.ndim != 3 or q_src_xyzw.shape[0] != len(t_src_s) or q_src_xyzw.shape[2] != 4:
        raise InputError(f"q_src_xyzw must be (N={len(t_src_s)}, K, 4), got {q_src_xyzw.shape}")
    n, k, _ = q_src_xyzw.shape
    out = np.full((len(t_dst_s), k, 4), np.nan)
    if n < 2:
        return out
    inside = (t_dst_s >= t_src_s[0]) & (t_dst_s <= t_src_s[-1])
    finite = np.all(np.isfinite(q_src_xyzw), axis=-1)
    if valid_src is None:
        valid_src = finite
    else:
        valid_src = (np.repeat(valid_src[:, None], k, axis=1) if valid_src.ndim == 1 else valid_src) & finite
    q_src_xyzw = np.where(finite[..., None], q_src_xyzw, [0.0, 0.0, 0.0, 1.0])
    right = np.clip(np.searchsorted(t_src_s, t_dst_s[inside]), 1, n - 1)
    for j in range(k):
        slerp = Slerp(t_src_s, Rotation.from_quat(q_src_xyzw[:, j]))
        q = slerp(t_dst_s[inside]).as_quat()
        ok = valid_src[right, j] & valid_src[right - 1, j]
        q[~ok] = np.nan
        out[inside, j] = q
    return out
