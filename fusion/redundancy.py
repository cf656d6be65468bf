"""All IMUs of a segment fused, with every sensor's mounting drift estimated online.

The garment carries 2–4 IMUs per limb segment (fusion/garment.json).  Each gives an estimate
of its segment's orientation through its T-pose mounting, e_k(t) = R_earth_imu_k(t) R_seg_imu_kᵀ.
When the fabric moves, a sensor's estimate departs from its mates'.  Per segment and sample:

1. consensus c(t): the chordal L1 mean of the e_k (`fusion.kinematics.chordal_l1_mean`);
2. each sensor's misalignment against it, δ_k(t) = log(c(t)ᵀ e_k(t)) (rad, segment frame), and
   its mounting drift d_k(t), a causal first-order low-pass of δ_k with time constant tau_s —
   the slow part of the disagreement, i.e. what the sensor's mounting has moved by (computed
   at DRIFT_RATE_HZ, each sample using the last drift computed at or before it);
3. the segment's orientation: the weighted quaternion mean of the e_k with Cauchy weights
   w_k = 1 / (1 + (‖d_k‖ / scale_rad)²) — a sensor that has drifted from its mates counts less.

Assumptions and failure: the drift is measured against the sensor's mates, so a slide that
moves all sensors of a segment together (one sleeve twisting as a whole) is invisible; with two
sensors on a segment and one drifting, both disagree equally with their median (the median of
two is their midpoint), and the weights cannot tell which one moved.  The IR proximity sensors
of the garment look at neighbouring body parts (arm to torso, thigh to thigh, foot to floor),
not at the fabric's own lift-off, so they are not used here.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from fusion.kinematics import chordal_l1_mean, segment_imus
from gtcapture.body import SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

DRIFT_TAU_S = 2.0
DRIFT_SCALE_DEG = 5.0
DRIFT_RATE_HZ = 50.0  # the drift is slow (tau_s): consensus and drift are computed at this rate


def sensor_drift_rad(e_xyzw: np.ndarray, consensus_xyzw: np.ndarray, rate_hz: float, *,
                     tau_s: float = DRIFT_TAU_S) -> np.ndarray:
    """Online mounting drift of K sensors against their consensus.

    e_xyzw : (N, K, 4) x,y,z,w per-sensor segment orientations (NaN where missing);
    consensus_xyzw : (N, 4).  Returns d (N, K, 3) rad, rotation vectors in the segment frame:
    the causal low-pass (time constant tau_s, s) of log(cᵀ e_k); a missing sample holds the
    filter's input at zero misalignment.
    """
    rel = quat_multiply_xyzw(quat_conjugate_xyzw(consensus_xyzw)[:, None], e_xyzw)
    ok = np.all(np.isfinite(rel), axis=-1)
    delta = np.zeros(rel.shape[:-1] + (3,))
    delta[ok] = Rotation.from_quat(rel[ok]).as_rotvec()
    alpha = 1.0 - np.exp(-1.0 / (tau_s * rate_hz))
    return lfilter([alpha], [1.0, alpha - 1.0], delta, axis=0)


def weighted_quat_mean(q_xyzw: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean of K rotations for each of N sets: normalise(Σ w_k s_k q_k), the signs s_k
    aligned with the first valid member.  q_xyzw (N, K, 4), w (N, K) ≥ 0; NaN members are
    skipped (all NaN → NaN).  Returns (N, 4) x,y,z,w."""
    ok = np.all(np.isfinite(q_xyzw), axis=-1)
    qz = np.where(ok[..., None], q_xyzw, 0.0)
    ref = qz[np.arange(len(qz)), np.argmax(ok, axis=1)]
    sign = np.where((qz * ref[:, None]).sum(axis=-1) < 0.0, -1.0, 1.0)
    m = ((w * ok * sign)[..., None] * qz).sum(axis=1)
    norm = np.linalg.norm(m, axis=-1, keepdims=True)
    out = m / np.where(norm > 0, norm, 1.0)
    out[~ok.any(axis=1) | (norm[:, 0] == 0)] = np.nan
    return out


def redundant_segment_orientations(q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment,
                                   rate_hz: float, *, tau_s: float = DRIFT_TAU_S,
                                   scale_deg: float = DRIFT_SCALE_DEG) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Orientation of every segment from all its IMUs, drifted sensors down-weighted.

    q_earth_imu : (N, I, 4) x,y,z,w filter output; q_seg_imu : (I, 4) T-pose mountings;
    rate_hz : sample rate of q_earth_imu.  Returns q_earth_seg (N, 13, 4) x,y,z,w in SEGMENTS
    order and, per segment with ≥ 2 IMUs, the weights (N, K) of its IMUs (garment order).
    """
    q_earth_imu = np.asarray(q_earth_imu, dtype=np.float64)
    n_imus = len(garment.imus)
    if q_earth_imu.ndim != 3 or q_earth_imu.shape[1:] != (n_imus, 4):
        raise InputError(f"q_earth_imu must be (N, {n_imus}, 4), got {q_earth_imu.shape}")
    if np.shape(q_seg_imu) != (n_imus, 4):
        raise InputError(f"q_seg_imu must be ({n_imus}, 4), got {np.shape(q_seg_imu)}")
    if not (rate_hz > 0 and tau_s > 0 and scale_deg > 0):
        raise InputError(f"rate_hz, tau_s and scale_deg must be > 0, got {rate_hz}, {tau_s}, {scale_deg}")
    q_imu_seg = quat_conjugate_xyzw(np.asarray(q_seg_imu, dtype=np.float64))
    out = np.empty((len(q_earth_imu), len(SEGMENTS), 4))
    weights = {}
    stride = max(1, int(round(rate_hz / DRIFT_RATE_HZ)))
    for s, (seg, ids) in enumerate(segment_imus(garment, "robust").items()):
        e = quat_multiply_xyzw(q_earth_imu[:, ids], q_imu_seg[ids])  # (N, K, 4)
        if len(ids) == 1:
            out[:, s] = e[:, 0]
            continue
        drift = sensor_drift_rad(e[::stride], chordal_l1_mean(e[::stride]), rate_hz / stride, tau_s=tau_s)
        w = 1.0 / (1.0 + (np.linalg.norm(drift, axis=-1) / np.radians(scale_deg)) ** 2)
        w = w[np.arange(len(e)) // stride]
        out[:, s] = weighted_quat_mean(e, w)
        weights[seg] = w
    return out, weights
