"""Synthetic inputs and small checks shared by several test modules (not a test module itself)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import emulator
from fusion.garment import load_garment
from fusion.samples import GarmentSamples
from fusion.tpose import TposeWindow

G_MPS2 = 9.81
# Earth field in ENU, µT: horizontal 19 µT north, 45 µT down (Berlin, NOAA WMM order of magnitude)
B_EARTH_ENU_UT = np.array([0.0, 19.0, -45.0])
GARMENT = load_garment()


def geodesic_deg(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle between rotations (…, 4) x,y,z,w; NaN where either is NaN."""
    a, b = np.asarray(q_a).reshape(-1, 4), np.asarray(q_b).reshape(-1, 4)
    ok = np.all(np.isfinite(a), 1) & np.all(np.isfinite(b), 1)
    out = np.full(len(a), np.nan)
    out[ok] = np.degrees((Rotation.from_quat(a[ok]).inv() * Rotation.from_quat(b[ok])).magnitude())
    return out.reshape(np.shape(q_a)[:-1])


def window_on(window: TposeWindow, t_s: np.ndarray) -> TposeWindow:
    """The same time interval as sample indices of another time grid."""
    a, b = np.searchsorted(t_s, [window.t_start_s, window.t_stop_s])
    return TposeWindow(int(a), int(b), float(t_s[a]), float(t_s[b - 1]))


def true_q_earth_imu(truth) -> np.ndarray:
    q = truth.q_world_imu.reshape(-1, 4)
    return (Rotation.from_matrix(truth.R_earth_world) * Rotation.from_quat(q)).as_quat().reshape(truth.q_world_imu.shape)


def smooth_rotations(t_s: np.ndarray, rng: np.random.Generator, n: int, amplitude_rad: float = 1.2):
    """n smooth analytic trajectories R_earth_imu(t) = R0 · Π_k exp(θ_k(t) â_k), θ_k = A sin(ω t + φ),
    with their exact body-frame angular velocity.  Returns (R (T, n) Rotation array as list, gyr (T, n, 3))."""
    rots, gyrs = [], []
    for _ in range(n):
        r0 = Rotation.random(random_state=rng.integers(1 << 31))
        axes = np.eye(3)[rng.permutation(3)]
        amp = amplitude_rad * rng.uniform(0.3, 1.0, 3)
        freq = 2 * np.pi * rng.uniform(0.1, 0.6, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        theta = amp * np.sin(freq * t_s[:, None] + phase)
        theta_dot = amp * freq * np.cos(freq * t_s[:, None] + phase)
        factors = [Rotation.from_rotvec(theta[:, k:k + 1] * axes[k]) for k in range(3)]
        R = r0 * factors[0] * factors[1] * factors[2]
        # ω_body = Σ_k (Π_{j>k} R_j)ᵀ θ̇_k â_k
        w = theta_dot[:, 2:3] * axes[2]
        w = w + (factors[2].inv()).apply(theta_dot[:, 1:2] * axes[1])
        w = w + (factors[1] * factors[2]).inv().apply(theta_dot[:, 0:1] * axes[0])
        rots.append(R)
        gyrs.append(w)
    return rots, np.stack(gyrs, axis=1)


def synthetic_imu_readings(rots: list[Rotation], gyr: np.ndarray):
    """Noise-free acc (specific force, no linear acceleration) and mag for q_earth_imu = rots (ENU)."""
    acc = np.stack([R.inv().apply([0.0, 0.0, G_MPS2]) for R in rots], axis=1)
    mag = np.stack([R.inv().apply(B_EARTH_ENU_UT) for R in rots], axis=1)
    return acc, gyr.copy(), mag


def synthetic_samples(seconds=2.0, **kw) -> GarmentSamples:
    """fusion.emulator.sine_pattern of the paper's garment (every sample checkable after the wire)."""
    return emulator.sine_pattern(GARMENT, seconds, **kw)
