"""The depth sensor's noise model: a camera property shared by the simulator and calibration.

Published models (docs/kinect-sim.md has the whole story):

- Kinect v1 (PrimeSense structured light) axial noise, C. V. Nguyen, S. Izadi, D. Lovell,
  "Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking", 3DIMPVT 2012,
  Eq. (the fitted models of Sec. 4):
      σ_z(z, θ) = 0.0012 + 0.0019 (z − 0.4)²  m                 for θ ≤ 60°
                  + 0.0001 θ² / (√z (π/2 − θ)²)  m               added beyond 60°
  and lateral noise σ_L(θ) = 0.8 + 0.035 θ / (π/2 − θ) px.
- Kinect v2 (time of flight) axial noise, P. Fankhauser, M. Bloesch, D. Rodriguez, R. Kaestner,
  M. Hutter, R. Siegwart, "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling",
  ICAR 2015 (indoor model):
      σ_z(z, θ) = 1.5 − 0.5 z + 0.3 z² + 0.1 z^{3/2} θ² / (π/2 − θ)²  mm,
  i.e. ≈ 1.3 mm at 1 m and ≈ 2.7 mm at 3 m, growing at grazing angles.  Its lateral noise is
  about one pixel and does not grow with distance; we reuse Nguyen's σ_L(θ) form for it.

The simulator (gtcapture.sim.depth_noise) draws noise from these σ; calibration weights points
by them.  Pure functions over arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gtcapture.errors import InputError

# Constants are Python floats: a numpy float64 scalar would promote the renderer's float32 arrays.
HALF_PI = math.pi / 2.0
# Nguyen et al. 2012: the hyperbolic angle term applies beyond 60°.
NGUYEN_ANGLE_TERM_FROM_RAD = math.radians(60.0)


@dataclass(frozen=True)
class DepthNoiseModel:
    """Parameters of one sensor's noise model.

    z_min_m, z_max_m : working range; outside it the sensor reports no reading.
    grazing_start_rad, grazing_full_rad : the dropout probability ramps from 0 to 1 between
        these incidence angles (both sensors return almost nothing beyond ≈ 80°, Nguyen 2012
        Fig. 6 / Fankhauser 2015 Fig. 9).
    random_dropout : probability of a missing pixel anywhere (speckle, low IR return).
    flying_pixel_prob : probability that a pixel on a depth edge reads a mix of the foreground
        and background depths (time of flight) instead of either.
    edge_dropout_prob : probability that an edge pixel reports nothing.
    disparity_quantised : v1's depth comes from a quantised disparity (Khoshelham 2012).
    projector_baseline_m : position of the IR projector on the camera's +x axis (the emitter
        is at the sensor's right end, 7.5 cm from the IR camera, Khoshelham 2012); points the
        projector cannot see are missing, so shadows fall on the left of foreground objects.
        0 disables shadowing (v2: the illuminator sits beside the lens).
    """

    name: str
    z_min_m: float
    z_max_m: float
    grazing_start_rad: float
    grazing_full_rad: float
    random_dropout: float
    flying_pixel_prob: float
    edge_dropout_prob: float
    disparity_quantised: bool
    projector_baseline_m: float


NOISE_MODELS: dict[str, DepthNoiseModel] = {
    # Kinect v1 through OpenNI returns ≈ 0.5–5 m (Khoshelham 2012 measured 0.5–5 m; Microsoft's
    # SDK clamps to 0.8–4 m); beyond 4.5 m a disparity step exceeds 5 cm, so we stop there.
    "v1": DepthNoiseModel("v1", z_min_m=0.5, z_max_m=4.5,
                          grazing_start_rad=math.radians(70.0), grazing_full_rad=math.radians(84.0),
                          random_dropout=0.002, flying_pixel_prob=0.1, edge_dropout_prob=0.3,
                          disparity_quantised=True, projector_baseline_m=0.075),
    # Kinect v2: 0.5–4.5 m (Microsoft Kinect for Windows v2 specification; Fankhauser 2015).
    "v2": DepthNoiseModel("v2", z_min_m=0.5, z_max_m=4.5,
                          grazing_start_rad=math.radians(70.0), grazing_full_rad=math.radians(85.0),
                          random_dropout=0.001, flying_pixel_prob=0.5, edge_dropout_prob=0.1,
                          disparity_quantised=False, projector_baseline_m=0.0),
}


def noise_model(model: str) -> DepthNoiseModel:
    """The DepthNoiseModel of "v1" or "v2"; raises InputError for anything else."""
    if model not in NOISE_MODELS:
        raise InputError(f"unknown Kinect model {model!r}; expected one of {sorted(NOISE_MODELS)}")
    return NOISE_MODELS[model]


def as_float(x) -> np.ndarray:
    """An array in float32 or float64 (kept: the renderer works in float32), else float64."""
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def _angle_ratio(theta_rad: np.ndarray) -> np.ndarray:
    """θ / (π/2 − θ), kept finite at θ → 90° (those pixels drop out anyway)."""
    theta = np.clip(theta_rad, 0.0, HALF_PI - 1e-3)
    return theta / (HALF_PI - theta)


def nguyen_axial_sigma_m(z_m: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Kinect v1 axial σ_z (m) at depth z (m) and incidence θ (rad), Nguyen et al. 2012."""
    z, theta = as_float(z_m), as_float(theta_rad)
    base = 0.0012 + 0.0019 * (z - 0.4) ** 2
    angle = 0.0001 * _angle_ratio(theta) ** 2 / np.sqrt(np.maximum(z, 1e-6))
    return base + np.where(theta > NGUYEN_ANGLE_TERM_FROM_RAD, angle, 0.0)


def fankhauser_axial_sigma_m(z_m: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Kinect v2 axial σ_z (m) at depth z (m) and incidence θ (rad), Fankhauser et al. 2015."""
    z = as_float(z_m)
    sigma_mm = 1.5 - 0.5 * z + 0.3 * z * z + 0.1 * z * np.sqrt(np.maximum(z, 0.0)) * _angle_ratio(as_float(theta_rad)) ** 2
    return sigma_mm * 1e-3


def axial_sigma_m(model: DepthNoiseModel, z_m: np.ndarray, theta_rad: np.ndarray | float = 0.0) -> np.ndarray:
    """The published axial σ_z (m) of the sensor at depth z_m (m, any shape) and incidence
    theta_rad (rad, broadcastable; 0 = frontal): what a plane-fit depth residual shows."""
    if model.name == "v1":
        return nguyen_axial_sigma_m(z_m, theta_rad)
    return fankhauser_axial_sigma_m(z_m, theta_rad)


def lateral_sigma_px(model: DepthNoiseModel, theta_rad: np.ndarray) -> np.ndarray:
    """Lateral σ_L (px) of edge positions, Nguyen et al. 2012 (reused for v2, see module doc)."""
    return 0.8 + 0.035 * _angle_ratio(as_float(theta_rad))
