"""The arms' sleeve twist read off the elbow: a hinge has no turn about the humerus.

A sleeve twists about its bone (fabric play and creep; paper Sec. IV-A), and a sensor on it
reports the segment turned by that twist — the largest part of the garment's error on the
upper limbs, and one the IMUs of a sleeve share, so their mutual agreement (fusion/redundancy.py)
cannot see it.  The elbow can: it bends about one axis only (humero-ulnar hinge), so the
measured relative rotation of upper arm and forearm, split as proper Euler angles about the
upper arm's bone (x), the hinge (y) and the forearm's bone (x),

    R_upperᵀ R_forearm = Rx(a) · Ry(b) · Rx(c)      (left elbow: Ry(−b), the hinge is −y),

carries in `a` a turn about the humerus that no hinge makes — the two sensors' twists
(plus a constant roll of the subject's hinge axis about the humerus) — and in `c` the forearm's
turn about its own bone (its sensor's twist, the pronation, the same constant roll).  Where the
elbow is bent (b ≥ min_bend_deg: at a straight elbow a and c merge) both are estimated; their
change since the first bent instant after the T-pose, when the sensors' twists are still near
zero (the T-pose calibration has just set the mountings), is taken out of the segments:

    R_upper ← R_upper · Rx(â),  R_forearm ← R_forearm · Rx(−ĉ).

The estimates are weighted circular means (weight sin² b where bent, 0 elsewhere) smoothed
forwards and backwards with time constant tau_s (offline, no lag), held where the elbow stays
straight, and limited to ±max_correction_deg.

Assumptions and failure: the twist grows from near zero after the T-pose (a constant roll of
the subject's elbow axis about the humerus, and its pronation at the first bend, are kept, not
removed); a change of pronation while the elbow is bent is taken for sensor twist and removed
(the paper did not track pronation; the simulator's procedural motions hold it); an elbow that
never bends beyond min_bend_deg gets no correction.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from gtcapture.body import SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

MIN_BEND_DEG = 35.0
TAU_S = 1.0
MAX_CORRECTION_DEG = 45.0
# (upper arm, forearm, sign of the hinge axis along the upper arm's y: the left elbow bends about −y)
ARMS = (("LShoulder", "LForearm", -1.0), ("RShoulder", "RForearm", 1.0))
_SEG = {name: i for i, name in enumerate(SEGMENTS)}


def elbow_euler_rad(q_upper_fore_xyzw: np.ndarray, hinge_sign: float) -> np.ndarray:
    """(N, 3) rad angles (a, b, c) with R = Rx(a) Ry(hinge_sign · b) Rx(c), b in [0, π], of the
    elbow rotations q_upper_fore_xyzw (N, 4) x,y,z,w (forearm in the upper arm's frame)."""
    e = Rotation.from_quat(q_upper_fore_xyzw).as_euler("XYX")
    if hinge_sign < 0:  # Ry(−b) = Rx(π) Ry(b) Rx(−π)
        e[:, 0] -= np.pi
        e[:, 2] += np.pi
    return e


def _smoothed_angle(angle_rad: np.ndarray, weight: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Circular mean of angle_rad (N,) under weight (N,) through a first-order low-pass (gain k
    per sample) run forwards then backwards; returns (angle (N,) rad, smoothed weight (N,))."""
    b, a = [k], [1.0, k - 1.0]
    z = lfilter(b, a, lfilter(b, a, weight * np.exp(1j * angle_rad))[::-1])[::-1]
    w = lfilter(b, a, lfilter(b, a, weight)[::-1])[::-1]
    return np.angle(z), w


def elbow_twist_corrections(q_earth_seg: np.ndarray, rate_hz: float, *, min_bend_deg: float = MIN_BEND_DEG,
                            tau_s: float = TAU_S, max_correction_deg: float = MAX_CORRECTION_DEG) -> dict:
    """Per arm (upper-arm segment name): the twist corrections (â, ĉ) (N,), (N,) rad of the module
    docstring, from q_earth_seg (N, 13, 4) x,y,z,w in SEGMENTS order sampled at rate_hz."""
    q = np.asarray(q_earth_seg, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (len(SEGMENTS), 4):
        raise InputError(f"q_earth_seg must be (N, {len(SEGMENTS)}, 4), got {q.shape}")
    k = min(1.0, 1.0 / (tau_s * rate_hz))
    limit = np.radians(max_correction_deg)
    out = {}
    for upper, fore, sign in ARMS:
        qu, qf = q[:, _SEG[upper]], q[:, _SEG[fore]]
        ok = np.isfinite(qu).all(axis=1) & np.isfinite(qf).all(axis=1)
        corrections = np.zeros((2, len(q)))
        if ok.any():
            e = np.zeros((len(q), 3))
            e[ok] = elbow_euler_rad(quat_multiply_xyzw(quat_conjugate_xyzw(qu[ok]), qf[ok]), sign)
            bent = ok & (e[:, 1] >= np.radians(min_bend_deg))
            if bent.any():
                weight = np.where(bent, np.sin(e[:, 1]) ** 2, 0.0)
                first = int(np.argmax(bent))
                for row, angle in enumerate((e[:, 0], e[:, 2])):
                    smooth, w = _smoothed_angle(np.where(ok, angle, 0.0), weight, k)
                    change = np.angle(np.exp(1j * (smooth - smooth[first])))
                    # held where the weight's tails have died out (a straight elbow for ≳ 700 tau_s)
                    last = np.maximum.accumulate(np.where(w > 0.0, np.arange(len(q)), -1))
                    corrections[row] = np.clip(np.where(last >= 0, change[np.maximum(last, 0)], 0.0), -limit, limit)
        out[upper] = (corrections[0], corrections[1])
    return out


def elbow_twist_segments(q_earth_seg: np.ndarray, rate_hz: float, **kwargs) -> np.ndarray:
    """q_earth_seg (N, 13, 4) x,y,z,w with each arm's upper arm turned by Rx(â) and forearm by
    Rx(−ĉ) about their bones (`elbow_twist_corrections`; kwargs go there)."""
    q = np.array(q_earth_seg, dtype=np.float64)
    for (upper, fore, _), (a_hat, c_hat) in zip(ARMS, elbow_twist_corrections(q, rate_hz, **kwargs).values()):
        for seg, turn in ((upper, a_hat), (fore, -c_hat)):
            q_turn = np.zeros((len(q), 4))
            q_turn[:, 0], q_turn[:, 3] = np.sin(turn / 2.0), np.cos(turn / 2.0)  # about the bone, x
            q[:, _SEG[seg]] = quat_multiply_xyzw(q[:, _SEG[seg]], q_turn)  # NaN rows stay NaN
    return q
