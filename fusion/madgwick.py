"""Madgwick's gradient-descent orientation filter (MARG and IMU-only), as published.

S. O. H. Madgwick, "An efficient orientation filter for inertial and inertial/magnetic sensor
arrays", report, Univ. of Bristol, 2010; Madgwick, Harrison, Vaidyanathan, ICORR 2011 (the
filter of Xiao & Zarar, Sec. II-B).  Equation numbers below are the 2010 report's.

Each step, with q = ^S_E q̂ the orientation of the sensor relative to the earth frame:
- gyroscope rate of change q̇_ω = ½ q ⊗ (0, ω − ω_b)                          (eq. 11, 49)
- magnetic distortion compensation: h = q ⊗ m̂ ⊗ q*, reference field
  b = (√(h_x² + h_y²), 0, h_z) — the full length of m̂ (eqs. 45–46).  The widely copied
  ``MadgwickAHRS.c`` sets "2b_x" to √(h_x² + h_y²), a reference field of half that length;
  it is not the published algorithm.  BROAD's published Madgwick results (Laidig et al. 2021,
  `example_code/madgwick_mahony_c_code`) were computed with that port, so
  ``reference_field="madgwick_ahrs_c"`` reproduces them (≤ 2.3e-4° per trial, measured); the
  paper's field, the default, gives RMSEs 0.2–1.6° different on the same trials.
- objective f = (q* ⊗ ĝ ⊗ q − â ; q* ⊗ b ⊗ q − m̂) with ĝ = (0, 0, 1) (eqs. 25, 29),
  gradient ∇f = Jᵀ f (eqs. 26, 30, 34), step direction q̂̇_ε = ∇f / ‖∇f‖ (eq. 44)
- gyroscope bias drift: ω_ε = 2 q* ⊗ q̂̇_ε, ω_b += ζ ω_ε Δt (eqs. 47–48)
- q ← normalise(q + (q̇_ω − β q̂̇_ε) Δt) (eqs. 42–43).
Without a magnetometer (or with an all-zero reading) only the gravity part of f is used
(the IMU mode for magnetically disturbed studios); with an all-zero accelerometer reading the
step is gyroscope-only, as in Madgwick's own implementation.

The filter's earth frame is Madgwick's north-west-up (x = magnetic north, z = up).  The public
function speaks the project's conventions (ENU earth frame, x,y,z,w quaternions) and converts
once at its edge; the kernels work in Madgwick's own terms (NWU, w,x,y,z).

Two implementations of the same update: `madgwick_reference` is a plain per-sample loop over
one sensor written in the report's vector/Jacobian form, for reading and for testing;
`_madgwick_kernel` (numba) runs all sensors of a trial in one call: per sample it gathers the
sensors into (I,) arrays and `_madgwick_step` applies the expanded equations to all of them
without branches, so the update is vectorised across sensors (≈ 29 M IMU-samples/s on one
core here, 45× imufusion; bench/bench_filters.py).  Numba because no library offers a batched
Madgwick: ahrs' is a Python loop at ≈ 14k samples/s.  Output conversion to ENU x,y,z,w happens
inside the kernel; `enu_from_nwu_wxyz` converts the reference's output the same way.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError
from gtcapture.frames import R_ENU_NWU, quat_multiply_xyzw, wxyz_to_xyzw, xyzw_to_wxyz

_ROT_ENU_NWU = Rotation.from_matrix(R_ENU_NWU)


# ---------------------------------------------------------------------------------------------
# Initial orientation
# ---------------------------------------------------------------------------------------------

def initial_orientation_nwu(acc: np.ndarray, mag: np.ndarray | None) -> np.ndarray:
    """Orientation q_nwu_imu (…, 4) w,x,y,z from one accelerometer and magnetometer reading.

    acc : (…, 3) specific force in the sensor frame (points up at rest, any unit).
    mag : (…, 3) magnetic field in the sensor frame, or None (heading then taken as zero:
        the sensor's x axis projected on the horizontal plane points north).
    The earth axes in sensor coordinates are up = â, west = up × m̂, north = west × up; they
    are the rows of R_nwu_imu.
    """
    acc = np.asarray(acc, dtype=np.float64)
    up = acc / np.linalg.norm(acc, axis=-1, keepdims=True)
    if mag is None:
        # heading zero: north is the sensor x axis made horizontal
        ref = np.broadcast_to(np.array([1.0, 0.0, 0.0]), up.shape)
        north = ref - np.sum(ref * up, axis=-1, keepdims=True) * up
        # a sensor x axis pointing straight up has no horizontal part: fall back to y
        degenerate = np.linalg.norm(north, axis=-1, keepdims=True) < 1e-6
        ref_y = np.broadcast_to(np.array([0.0, 1.0, 0.0]), up.shape)
        north = np.where(degenerate, ref_y - np.sum(ref_y * up, axis=-1, keepdims=True) * up, north)
        north = north / np.linalg.norm(north, axis=-1, keepdims=True)
        west = np.cross(up, north)
    else:
        west = np.cross(up, np.asarray(mag, dtype=np.float64))
        west = west / np.linalg.norm(west, axis=-1, keepdims=True)
        north = np.cross(west, up)
    R_nwu_imu = np.stack([north, west, up], axis=-2)
    return xyzw_to_wxyz(Rotation.from_matrix(R_nwu_imu).as_quat())


# ---------------------------------------------------------------------------------------------
# Reference implementation: one sensor, one sample at a time, in the report's notation
# ---------------------------------------------------------------------------------------------

def _qmul_wxyz(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of w,x,y,z quaternions (eq. 5): gtcapture.frames' product, in the report's order."""
    return xyzw_to_wxyz(quat_multiply_xyzw(wxyz_to_xyzw(a), wxyz_to_xyzw(b)))


def _qconj_wxyz(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _objective_and_jacobian(q: np.ndarray, d: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f(q, d, s) = q* ⊗ d ⊗ q − s (eq. 25 general form) and its Jacobian (eqs. 26, 30)
    for an earth-frame direction d = (d_x, 0, d_z) (the only form the filter uses)."""
    q1, q2, q3, q4 = q
    dx, _, dz = d
    f = _qmul_wxyz(_qmul_wxyz(_qconj_wxyz(q), np.concatenate([[0.0], d])), q)[1:] - s
    J = np.array([
        [-2 * dz * q3, 2 * dz * q4, -4 * dx * q3 - 2 * dz * q1, -4 * dx * q4 + 2 * dz * q2],
        [-2 * dx * q4 + 2 * dz * q2, 2 * dx * q3 + 2 * dz * q1, 2 * dx * q2 + 2 * dz * q4, -2 * dx * q1 + 2 * dz * q3],
        [2 * dx * q3, 2 * dx * q4 - 4 * dz * q2, 2 * dx * q1 - 4 * dz * q3, 2 * dx * q2],
    ])
    return f, J


# Length of the reference field b relative to the measured one: the paper's (eq. 46), or
# MadgwickAHRS.c's "_2bx = sqrt(hx² + hy²)", "_2bz = hz" (half of it).
REFERENCE_FIELDS = {"paper": 1.0, "madgwick_ahrs_c": 0.5}


def _field_scale(reference_field: str) -> float:
    try:
        return REFERENCE_FIELDS[reference_field]
    except KeyError:
        raise InputError(f"reference_field must be one of {list(REFERENCE_FIELDS)}, got {reference_field!r}") from None


def madgwick_reference(
    acc: np.ndarray,
    gyr_radps: np.ndarray,
    mag: np.ndarray | None,
    rate_hz: float,
    *,
    beta: float,
    zeta: float = 0.0,
    q0_wxyz: np.ndarray | None = None,
    reference_field: str = "paper",
) -> np.ndarray:
    """Madgwick filter for ONE sensor, sample by sample (readable reference).

    acc : (N, 3) accelerometer, any unit (normalised); gyr_radps : (N, 3) rad/s;
    mag : (N, 3) magnetometer, any unit, or None for the IMU-only mode; all in the sensor frame.
    rate_hz : sampling rate; beta : gain (rad/s); zeta : gyroscope-bias gain (rad/s²).
    q0_wxyz : (4,) initial q_nwu_imu, default `initial_orientation_nwu` of the first sample.
    reference_field : "paper" (eq. 46) or "madgwick_ahrs_c" (half length, see module doc).
    Returns q_nwu_imu (N, 4) w,x,y,z after each sample.
    """
    dt = 1.0 / rate_hz
    scale = _field_scale(reference_field)
    g_earth = np.array([0.0, 0.0, 1.0])
    q = initial_orientation_nwu(acc[0], None if mag is None else mag[0]) if q0_wxyz is None else np.array(q0_wxyz, float)
    omega_bias = np.zeros(3)
    out = np.empty((len(acc), 4))
    for t in range(len(acc)):
        a, w = acc[t], gyr_radps[t]
        m = None if mag is None or not np.any(mag[t]) else mag[t]
        step = np.zeros(4)
        if np.any(a):
            a = a / np.linalg.norm(a)
            f, J = _objective_and_jacobian(q, g_earth, a)
            if m is not None:
                m = m / np.linalg.norm(m)
                h = _qmul_wxyz(_qmul_wxyz(q, np.concatenate([[0.0], m])), _qconj_wxyz(q))[1:]  # eq. 45
                b = scale * np.array([np.hypot(h[0], h[1]), 0.0, h[2]])  # eq. 46
                f_b, J_b = _objective_and_jacobian(q, b, m)
                f, J = np.concatenate([f, f_b]), np.vstack([J, J_b])  # eqs. 33–34
            grad = J.T @ f
            norm = np.linalg.norm(grad)
            if norm > 0.0:
                step = grad / norm  # eq. 44
            omega_err = 2.0 * _qmul_wxyz(_qconj_wxyz(q), step)[1:]  # eq. 47
            omega_bias = omega_bias + zeta * omega_err * dt  # eq. 48
        q_dot_omega = 0.5 * _qmul_wxyz(q, np.concatenate([[0.0], w - omega_bias]))  # eqs. 11, 49
        q = q + (q_dot_omega - beta * step) * dt  # eqs. 42–43
        q = q / np.linalg.norm(q)
        out[t] = q
    return out


# ---------------------------------------------------------------------------------------------
# Fast kernel: every sensor of a trial at once
# ---------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True, error_model="numpy")
def _madgwick_step(n_imus, v, ax, ay, az, mx, my, mz, hmag, gx, gy, gz, q1, q2, q3, q4, b0, b1, b2,
                   dt, beta, zeta, field_scale):  # pragma: no cover - compiled
    """One update of every sensor, state and inputs as (I,) arrays (structure of arrays).

    The loop body has no branches — "is there an accelerometer / magnetometer reading",
    "is this sample valid" are 0/1 factors, and the normalisations are guarded by adding the
    complement of the flag — so LLVM vectorises it across sensors; with every flag 1 the
    arithmetic is exactly that of the report's expanded equations (25–34, 42–49).
    v : 1.0 where the sample is valid (else the state is kept); hmag : 1.0 to use magnetometers.
    """
    for i in range(n_imus):
        na = ax[i] * ax[i] + ay[i] * ay[i] + az[i] * az[i]
        ha = 1.0 if na > 0.0 else 0.0
        r = 1.0 / np.sqrt(na + (1.0 - ha))
        axn, ayn, azn = ax[i] * r, ay[i] * r, az[i] * r
        nm = mx[i] * mx[i] + my[i] * my[i] + mz[i] * mz[i]
        hm = hmag * (1.0 if nm > 0.0 else 0.0)
        r = 1.0 / np.sqrt(nm + (1.0 - hm))
        mxn, myn, mzn = mx[i] * r, my[i] * r, mz[i] * r
        a1, a2, a3, a4 = q1[i], q2[i], q3[i], q4[i]
        # gravity part: f_g (eq. 25) and J_gᵀ f_g (eq. 26)
        fg1 = 2.0 * (a2 * a4 - a1 * a3) - axn
        fg2 = 2.0 * (a1 * a2 + a3 * a4) - ayn
        fg3 = 2.0 * (0.5 - a2 * a2 - a3 * a3) - azn
        s1 = -2.0 * a3 * fg1 + 2.0 * a2 * fg2
        s2 = 2.0 * a4 * fg1 + 2.0 * a1 * fg2 - 4.0 * a2 * fg3
        s3 = -2.0 * a1 * fg1 + 2.0 * a4 * fg2 - 4.0 * a3 * fg3
        s4 = 2.0 * a2 * fg1 + 2.0 * a3 * fg2
        # h = q ⊗ m ⊗ q* (eq. 45), b = (|h_xy|, 0, h_z) scaled (eq. 46); f_b, J_bᵀ f_b (eqs. 29–30)
        hx = (1.0 - 2.0 * (a3 * a3 + a4 * a4)) * mxn + 2.0 * (a2 * a3 - a1 * a4) * myn + 2.0 * (a2 * a4 + a1 * a3) * mzn
        hy = 2.0 * (a2 * a3 + a1 * a4) * mxn + (1.0 - 2.0 * (a2 * a2 + a4 * a4)) * myn + 2.0 * (a3 * a4 - a1 * a2) * mzn
        hz = 2.0 * (a2 * a4 - a1 * a3) * mxn + 2.0 * (a3 * a4 + a1 * a2) * myn + (1.0 - 2.0 * (a2 * a2 + a3 * a3)) * mzn
        bx = field_scale * np.sqrt(hx * hx + hy * hy)
        bz = field_scale * hz
        fb1 = 2.0 * bx * (0.5 - a3 * a3 - a4 * a4) + 2.0 * bz * (a2 * a4 - a1 * a3) - mxn
        fb2 = 2.0 * bx * (a2 * a3 - a1 * a4) + 2.0 * bz * (a1 * a2 + a3 * a4) - myn
        fb3 = 2.0 * bx * (a1 * a3 + a2 * a4) + 2.0 * bz * (0.5 - a2 * a2 - a3 * a3) - mzn
        s1 += hm * (-2.0 * bz * a3 * fb1 + (-2.0 * bx * a4 + 2.0 * bz * a2) * fb2 + 2.0 * bx * a3 * fb3)
        s2 += hm * (2.0 * bz * a4 * fb1 + (2.0 * bx * a3 + 2.0 * bz * a1) * fb2 + (2.0 * bx * a4 - 4.0 * bz * a2) * fb3)
        s3 += hm * ((-4.0 * bx * a3 - 2.0 * bz * a1) * fb1 + (2.0 * bx * a2 + 2.0 * bz * a4) * fb2 + (2.0 * bx * a1 - 4.0 * bz * a3) * fb3)
        s4 += hm * ((-4.0 * bx * a4 + 2.0 * bz * a2) * fb1 + (-2.0 * bx * a1 + 2.0 * bz * a3) * fb2 + 2.0 * bx * a2 * fb3)
        ns = s1 * s1 + s2 * s2 + s3 * s3 + s4 * s4
        r = ha / np.sqrt(ns + (1.0 if ns == 0.0 else 0.0))
        s1 *= r
        s2 *= r
        s3 *= r
        s4 *= r
        # gyroscope bias drift (eqs. 47–48)
        b0[i] += zeta * dt * 2.0 * (a1 * s2 - a2 * s1 - a3 * s4 + a4 * s3) * v[i]
        b1[i] += zeta * dt * 2.0 * (a1 * s3 + a2 * s4 - a3 * s1 - a4 * s2) * v[i]
        b2[i] += zeta * dt * 2.0 * (a1 * s4 - a2 * s3 + a3 * s2 - a4 * s1) * v[i]
        wx, wy, wz = gx[i] - b0[i], gy[i] - b1[i], gz[i] - b2[i]
        # q̇ = ½ q ⊗ (0, ω − ω_b) − β q̂̇_ε (eqs. 11, 43, 49); Euler step (eq. 42)
        n1 = a1 + (0.5 * (-a2 * wx - a3 * wy - a4 * wz) - beta * s1) * dt
        n2 = a2 + (0.5 * (a1 * wx + a3 * wz - a4 * wy) - beta * s2) * dt
        n3 = a3 + (0.5 * (a1 * wy - a2 * wz + a4 * wx) - beta * s3) * dt
        n4 = a4 + (0.5 * (a1 * wz + a2 * wy - a3 * wx) - beta * s4) * dt
        r = 1.0 / np.sqrt(n1 * n1 + n2 * n2 + n3 * n3 + n4 * n4)
        keep = 1.0 - v[i]
        q1[i] = keep * a1 + v[i] * n1 * r
        q2[i] = keep * a2 + v[i] * n2 * r
        q3[i] = keep * a3 + v[i] * n3 * r
        q4[i] = keep * a4 + v[i] * n4 * r


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _madgwick_kernel(acc, gyr, mag, valid, use_mag, q_init, dt, beta, zeta, field_scale, out):  # pragma: no cover - compiled
    """acc, gyr: (N, I, 3) float64; mag: (N, I, 3), read only if use_mag; valid: (N, I) bool;
    q_init: (I, 4) w,x,y,z NWU (NaN row = initialise from the first valid sample).
    Writes out (N, I, 4) = q_enu_imu x,y,z,w (the output conversion done here, once per
    sample, because scipy's on 2 M quaternions costs 20× the filter); NaN where a sample is not
    valid or not finite.  Per sample: gather the sensors' readings into (I,) arrays, initialise
    sensors seen for the first time, `_madgwick_step` all of them, scatter the result."""
    c45 = np.sqrt(0.5)  # q_enu_nwu = (cos 45°, 0, 0, sin 45°): +90° about z
    n_samples, n_imus = acc.shape[0], acc.shape[1]
    q1, q2, q3, q4 = q_init[:, 0].copy(), q_init[:, 1].copy(), q_init[:, 2].copy(), q_init[:, 3].copy()
    b0, b1, b2 = np.zeros(n_imus), np.zeros(n_imus), np.zeros(n_imus)  # gyroscope bias ω_b
    ax, ay, az = np.empty(n_imus), np.empty(n_imus), np.empty(n_imus)
    mx, my, mz = np.zeros(n_imus), np.zeros(n_imus), np.zeros(n_imus)
    gx, gy, gz = np.empty(n_imus), np.empty(n_imus), np.empty(n_imus)
    v = np.empty(n_imus)
    started = np.isfinite(q1)
    qtmp = np.empty(4)
    hmag = 1.0 if use_mag else 0.0
    for t in range(n_samples):
        for i in range(n_imus):
            ax[i], ay[i], az[i] = acc[t, i, 0], acc[t, i, 1], acc[t, i, 2]
            gx[i], gy[i], gz[i] = gyr[t, i, 0], gyr[t, i, 1], gyr[t, i, 2]
            if use_mag:
                mx[i], my[i], mz[i] = mag[t, i, 0], mag[t, i, 1], mag[t, i, 2]
            ok = valid[t, i] and np.isfinite(ax[i] + ay[i] + az[i] + gx[i] + gy[i] + gz[i] + mx[i] + my[i] + mz[i])
            if ok and not started[i]:
                if ax[i] != 0.0 or ay[i] != 0.0 or az[i] != 0.0:
                    hm = use_mag and (mx[i] != 0.0 or my[i] != 0.0 or mz[i] != 0.0)
                    _init_from_acc_mag(ax[i], ay[i], az[i], mx[i], my[i], mz[i], hm, qtmp)
                    q1[i], q2[i], q3[i], q4[i] = qtmp[0], qtmp[1], qtmp[2], qtmp[3]
                    started[i] = True
                else:
                    ok = False
            v[i] = 1.0 if ok else 0.0
            if not ok:  # neutral inputs keep the arithmetic finite; v = 0 discards the result
                ax[i] = ay[i] = az[i] = gx[i] = gy[i] = gz[i] = mx[i] = my[i] = mz[i] = 0.0
        _madgwick_step(n_imus, v, ax, ay, az, mx, my, mz, hmag, gx, gy, gz, q1, q2, q3, q4, b0, b1, b2,
                       dt, beta, zeta, field_scale)
        for i in range(n_imus):
            if v[i] > 0.0:
                out[t, i, 0] = c45 * (q2[i] - q3[i])
                out[t, i, 1] = c45 * (q3[i] + q2[i])
                out[t, i, 2] = c45 * (q4[i] + q1[i])
                out[t, i, 3] = c45 * (q1[i] - q4[i])
            else:
                out[t, i, 0] = out[t, i, 1] = out[t, i, 2] = out[t, i, 3] = np.nan


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _init_from_acc_mag(ax, ay, az, mx, my, mz, have_mag, q):  # pragma: no cover - compiled
    """Write q_nwu_imu (w,x,y,z) into q from one reading; same construction as
    `initial_orientation_nwu` (rows of R_nwu_imu: north, west, up in sensor coordinates)."""
    r = 1.0 / np.sqrt(ax * ax + ay * ay + az * az)
    ux, uy, uz = ax * r, ay * r, az * r
    if have_mag:
        wx, wy, wz = uy * mz - uz * my, uz * mx - ux * mz, ux * my - uy * mx
    else:
        nx, ny, nz = 1.0 - ux * ux, -ux * uy, -ux * uz
        if np.sqrt(nx * nx + ny * ny + nz * nz) < 1e-6:
            nx, ny, nz = -uy * ux, 1.0 - uy * uy, -uy * uz
        wx, wy, wz = uy * nz - uz * ny, uz * nx - ux * nz, ux * ny - uy * nx
    r = 1.0 / np.sqrt(wx * wx + wy * wy + wz * wz)
    wx, wy, wz = wx * r, wy * r, wz * r
    nx, ny, nz = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    # matrix rows north, west, up → quaternion (Shepperd's method, largest pivot)
    m00, m01, m02 = nx, ny, nz
    m10, m11, m12 = wx, wy, wz
    m20, m21, m22 = ux, uy, uz
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q[0], q[1], q[2], q[3] = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * np.sqrt(1.0 + m00 - m11 - m22)
        q[0], q[1], q[2], q[3] = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * np.sqrt(1.0 + m11 - m00 - m22)
        q[0], q[1], q[2], q[3] = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m22 - m00 - m11)
        q[0], q[1], q[2], q[3] = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    if q[0] < 0.0:
        for k in range(4):
            q[k] = -q[k]


# ---------------------------------------------------------------------------------------------
# Public API in the project's conventions
# ---------------------------------------------------------------------------------------------

def enu_from_nwu_wxyz(q_nwu_imu_wxyz: np.ndarray) -> np.ndarray:
    """q_nwu_imu (…, 4) w,x,y,z → q_enu_imu (…, 4) x,y,z,w (NaN rows stay NaN)."""
    q = np.asarray(q_nwu_imu_wxyz, dtype=np.float64)
    shape = q.shape
    flat = wxyz_to_xyzw(q.reshape(-1, 4))
    out = np.full_like(flat, np.nan)
    ok = np.all(np.isfinite(flat), axis=1)
    out[ok] = (_ROT_ENU_NWU * Rotation.from_quat(flat[ok])).as_quat()
    return out.reshape(shape)


def nwu_wxyz_from_enu(q_enu_imu_xyzw: np.ndarray) -> np.ndarray:
    """q_enu_imu (…, 4) x,y,z,w → q_nwu_imu (…, 4) w,x,y,z."""
    q = np.asarray(q_enu_imu_xyzw, dtype=np.float64)
    return xyzw_to_wxyz((_ROT_ENU_NWU.inv() * Rotation.from_quat(q.reshape(-1, 4))).as_quat()).reshape(q.shape)


def madgwick_orientations(
    acc_mps2: np.ndarray,
    gyr_radps: np.ndarray,
    mag_uT: np.ndarray | None,
    rate_hz: float,
    *,
    beta: float,
    zeta: float = 0.0,
    q0: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    reference_field: str = "paper",
) -> np.ndarray:
    """Run the Madgwick filter on every sensor of a trial at once.

    acc_mps2 : (N, I, 3) m/s², gyr_radps : (N, I, 3) rad/s, mag_uT : (N, I, 3) µT or None
        (IMU-only mode); all in each sensor's frame imu<k>.
    rate_hz : sampling rate (Hz); beta : gain (rad/s; Madgwick suggests √(3/4)·gyro error);
    zeta : gyroscope-bias drift gain (rad/s², 0 = off).
    q0 : (I, 4) x,y,z,w initial q_enu_imu, default from each sensor's first valid sample.
    valid : (N, I) bool; invalid samples are skipped (state held) and give NaN.
    reference_field : "paper" (eq. 46, default) or "madgwick_ahrs_c" (the half-length field of
        the C port, only to reproduce results computed with it, e.g. BROAD's).
    Returns q_enu_imu (N, I, 4) x,y,z,w, earth frame ENU; NaN before a sensor's first valid sample.
    """
    acc = np.ascontiguousarray(acc_mps2, dtype=np.float64)
    gyr = np.ascontiguousarray(gyr_radps, dtype=np.float64)
    if acc.ndim != 3 or acc.shape[2] != 3:
        raise InputError(f"acc_mps2 must be (N, I, 3), got {acc.shape}")
    if gyr.shape != acc.shape:
        raise InputError(f"gyr_radps must match acc_mps2 {acc.shape}, got {gyr.shape}")
    use_mag = mag_uT is not None
    if use_mag:
        mag = np.ascontiguousarray(mag_uT, dtype=np.float64)
        if mag.shape != acc.shape:
            raise InputError(f"mag_uT must match acc_mps2 {acc.shape}, got {mag.shape}")
    else:
        mag = np.zeros((1, 1, 3))  # never read
    if not rate_hz > 0:
        raise InputError(f"rate_hz must be > 0, got {rate_hz}")
    if not beta >= 0 or not zeta >= 0:
        raise InputError(f"beta and zeta must be >= 0, got beta={beta}, zeta={zeta}")
    n, n_imus, _ = acc.shape
    if valid is None:
        valid = np.ones((n, n_imus), dtype=bool)
    else:
        valid = np.ascontiguousarray(valid, dtype=bool)
        if valid.shape != (n, n_imus):
            raise InputError(f"valid must be (N, I) = {(n, n_imus)}, got {valid.shape}")
    if q0 is None:
        q_init = np.full((n_imus, 4), np.nan)
    else:
        q0 = np.asarray(q0, dtype=np.float64)
        if q0.shape != (n_imus, 4):
            raise InputError(f"q0 must be (I, 4) = {(n_imus, 4)} x,y,z,w, got {q0.shape}")
        q_init = nwu_wxyz_from_enu(q0)
    out = np.empty((n, n_imus, 4))
    _madgwick_kernel(acc, gyr, mag, valid, use_mag, q_init,
                     1.0 / float(rate_hz), float(beta), float(zeta), _field_scale(reference_field), out)
    return out
