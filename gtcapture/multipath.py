"""One-bounce multipath of a time-of-flight camera: the depth error a scene's own geometry causes.

Light reaching a pixel's surface point P by way of another surface point Q travels
|Q| + |QP| instead of |P| from the illuminator (at the camera centre); its phasor at each
modulation frequency adds to the direct one, so concave corners (a floor–wall junction, a board
above the floor) read too far.  A Lambertian one-bounce model as in S. Fuchs, "Multipath
interference compensation in time-of-flight camera images", ICPR 2010, and D. Jiménez et al.,
"Modeling and correction of multipath interference in time of flight cameras", Image Vis.
Comput. 32(1), 2014.  The simulator adds this error (`gtcapture.sim.sensor_effects`); the
calibration subtracts it, estimated from the measured depth itself (`calibration.multipath`).
Pure functions over arrays, camera frame, metres.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

SPEED_OF_LIGHT_MPS = 299_792_458.0
# Kinect v2 measures at three modulation frequencies, ≈ 16, 80 and 120 MHz, and unwraps one depth
# from them (libfreenect2's decoder; Järemo Lawin et al., ECCV 2016).
KINECT_V2_MODULATION_HZ = (16e6, 80e6, 120e6)
# White paint in the near infrared (our choice).
DEFAULT_ALBEDO = 0.6


def multipath_bias_m(points_cam: np.ndarray, normals_cam: np.ndarray, senders_cam: np.ndarray,
                     sender_normals_cam: np.ndarray, sender_footprint_px: float, fx: float, *,
                     albedo: float = DEFAULT_ALBEDO,
                     modulation_hz: tuple[float, ...] = KINECT_V2_MODULATION_HZ) -> np.ndarray:
    """Depth error (N,) m of each receiving surface point from one-bounce multipath.

    points_cam, normals_cam : (N, 3) receivers: visible surface points (m, camera frame,
        illuminator at the origin) and unit normals towards the camera.
    senders_cam, sender_normals_cam : (M, 3) the same for the senders, each standing for a
        cell of sender_footprint_px × sender_footprint_px pixels; fx : focal length, px.
    albedo : Lambertian reflectance of every surface at the illuminator's wavelength.
    modulation_hz : the modulation frequencies; their depth errors are combined with weights
        ∝ f² (the least-squares weights of phase measurements whose depth σ goes as 1/f).
    For every receiver P and sender Q: Q's irradiance from the illuminator, re-emitted
    (Lambertian, albedo ρ) towards P; relative to P's direct irradiance the indirect return has
    amplitude a = ρ/π · A_Q cos θ_Q cos θ_P / |QP|² · (cos θ_Qe/|Q|²) / (cos θ_Pe/|P|²) and a
    round trip longer by Δ = |Q| + |QP| − |P|.  The phasor 1 + Σ a e^{i 2π f Δ / c} turns by
    φ; the radial distance reads φ c / (4π f) too far; returned along the optical axis.  |QP|
    is kept ≥ the sender cell's size (a cell is no point source) and a receiver's view factors
    are capped at 1 in sum.  Visibility between P and Q is not tested.
    """
    P = np.asarray(points_cam, dtype=np.float32)
    n = np.asarray(normals_cam, dtype=np.float32)
    Q = np.asarray(senders_cam, dtype=np.float32)
    nq = np.asarray(sender_normals_cam, dtype=np.float32)
    dist = np.sqrt((P * P).sum(axis=1))
    dist_q = np.sqrt((Q * Q).sum(axis=1))
    cos_e = np.clip(-(n * P).sum(axis=1) / dist, 0.05, 1.0)  # illuminator → receiver
    # A sender cell's area is (footprint · z / f)² / cos θ_Qe; its irradiance cos θ_Qe / |Q|².
    cell_m = sender_footprint_px * Q[:, 2] / fx
    d = Q[None, :, :] - P[:, None, :]  # d[i, j] = Q_j − P_i
    r = np.maximum(np.sqrt((d * d).sum(axis=2)), cell_m[None, :])
    cos_p = np.clip((d * n[:, None, :]).sum(axis=2) / r, 0.0, None)  # at the receiver, towards the sender
    cos_q = np.clip(-(d * nq[None, :, :]).sum(axis=2) / r, 0.0, None)  # at the sender, towards the receiver
    # View factors F = A_Q cos θ_Q cos θ_P / (π r²) of the sender cells seen from each receiver;
    # they cannot add up to more than the whole hemisphere (1): cells crowding a concave
    # junction would otherwise count the same solid angle several times.
    view = cos_p * cos_q / (math.pi * r ** 2) * (cell_m ** 2)[None, :]
    view /= np.maximum(view.sum(axis=1, keepdims=True), 1.0)
    # Amplitude relative to the direct return: ρ F (E_Q / E_P), E = cos θ_e / |·|².
    a = view * (1.0 / dist_q ** 2)[None, :] * (albedo * dist ** 2 / cos_e)[:, None]
    extra = dist_q[None, :] + r - dist[:, None]
    radial = np.zeros(len(P), dtype=np.float64)
    weights = np.asarray(modulation_hz) ** 2 / np.sum(np.asarray(modulation_hz) ** 2)
    for f_hz, weight in zip(modulation_hz, weights):
        k = np.float32(2.0 * math.pi * f_hz / SPEED_OF_LIGHT_MPS)
        phi = np.arctan2((a * np.sin(k * extra)).sum(axis=1), 1.0 + (a * np.cos(k * extra)).sum(axis=1))
        radial += weight * phi / (2.0 * k)
    return radial * (P[:, 2] / dist)


def _grid_points(z_m: np.ndarray, normals_cam: np.ndarray, dirs_cam: np.ndarray, step: int):
    """Valid mask (h, w) of every step-th pixel and its points (K, 3) and normals (K, 3) towards the camera."""
    zs = z_m[step // 2::step, step // 2::step]
    normals = normals_cam[step // 2::step, step // 2::step]
    valid = np.isfinite(zs) & np.all(np.isfinite(normals), axis=2)
    P = dirs_cam[step // 2::step, step // 2::step][valid] * zs[valid, None]
    n = normals[valid].astype(np.float64)
    return valid, P, np.where(((n * P).sum(axis=1) > 0)[:, None], -n, n)


def multipath_bias_image(z_m: np.ndarray, normals_cam: np.ndarray, dirs_cam: np.ndarray, fx: float, *,
                         grid_px: int = 24, albedo: float = DEFAULT_ALBEDO,
                         modulation_hz: tuple[float, ...] = KINECT_V2_MODULATION_HZ) -> np.ndarray:
    """Multipath depth error (H, W) float32 m of a depth image, 0 where there is no depth.

    z_m : (H, W) depth (NaN = none); normals_cam : (H, W, 3) surface normals, camera frame
    (either sign; NaN = unknown, such a pixel neither sends nor receives); dirs_cam : (H, W, 3)
    pixel rays with z = 1.  Received on every `grid_px`-th pixel, sent from a grid twice as
    fine (a small object near a surface must not stand for a whole coarse cell), and
    interpolated bilinearly (indirect light varies slowly over the image)."""
    h, w = z_m.shape
    g = grid_px
    valid, P, n = _grid_points(z_m, normals_cam, dirs_cam, g)
    _, Q, nq = _grid_points(z_m, normals_cam, dirs_cam, max(g // 2, 1))
    bias = np.zeros(valid.shape, dtype=np.float64)
    if len(P) and len(Q):
        bias[valid] = multipath_bias_m(P, n, Q, nq, max(g // 2, 1), fx, albedo=albedo, modulation_hz=modulation_hz)
    # Cell centres of the coarse grid sit at g//2 + g·i: cv2.resize's pixel-centre mapping
    # of a (h/g)-row image onto h rows matches that for g dividing h; close enough otherwise.
    full = cv2.resize(bias.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return np.where(np.isfinite(z_m), full, 0.0).astype(np.float32)
