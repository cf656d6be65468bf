"""The lag-free smoothing pass of the skeleton fit: a zero-phase low-pass over the whole trial.

A second-order Butterworth low-pass run forwards and backwards (scipy.signal.filtfilt: the phase
lags of the two passes cancel, so the smoothed motion does not trail the fit) at a cutoff of
6 Hz, the cutoff Winter recommends for the kinematics of human movement (D. A. Winter,
*Biomechanics and Motor Control of Human Movement*, 4th ed., 2009, ch. 3).  Positions are
filtered as they are; each joint's rotation as its unit quaternion, signs made continuous
frame to frame, renormalised after filtering.  Frames are taken as evenly spaced at the
median rate (Kinect frames are, up to the ≈ 2 ms jitter and rare drops).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, filtfilt
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError


def lowpass(values: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase Butterworth (order 2) low-pass of values (F, …) along axis 0."""
    if not 0.0 < cutoff_hz < rate_hz / 2:
        raise InputError(f"smoothing cutoff must be in (0, {rate_hz / 2:g}) Hz, got {cutoff_hz}")
    b, a = butter(2, cutoff_hz / (rate_hz / 2))
    return filtfilt(b, a, values, axis=0, padlen=min(3 * max(len(a), len(b)), len(values) - 1))


def smooth_rotvec_parameters(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Smooth fit parameters x (F, 3 + 3K) — root position m, then K rotation vectors — over
    frames at rate_hz; returns the same layout."""
    F = len(x)
    pos = lowpass(x[:, :3], rate_hz, cutoff_hz)
    q = Rotation.from_rotvec(x[:, 3:].reshape(-1, 3)).as_quat().reshape(F, -1, 4)
    flip = np.einsum("fkc,fkc->fk", q[1:], q[:-1]) < 0
    sign = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(np.where(flip, -1.0, 1.0), axis=0)])
    q = lowpass(q * sign[..., None], rate_hz, cutoff_hz)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([pos, Rotation.from_quat(q.reshape(-1, 4)).as_rotvec().reshape(F, -1)], axis=1)
