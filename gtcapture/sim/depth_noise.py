"""Kinect depth-sensor noise models, and the plane-residual measurement that checks them.

Pure functions over arrays: no rendering, no I/O.

The simulator (gtcapture.sim.kinect) ray-casts a clean depth image and hands each pixel's
depth z (metres, along the optical axis), incidence angle θ (between the surface normal and
the viewing ray) and, at depth edges, the depth behind the edge to `apply_depth_noise`.

The sensor's σ models (Nguyen 2012 for v1, Fankhauser 2015 for v2) are a camera property and
live in gtcapture.depth_model; this module turns them into noisy pixels.  It adds:

- Kinect v1 disparity quantisation: the sensor measures an 11-bit disparity; depth follows
  z = 351.3 / (1092.5 − d) m (NYU Depth v2 toolbox, the conversion used for its raw frames),
  so one disparity step is Δz ≈ z² / 351.3 (≈ 3 mm at 1 m, ≈ 7 cm at 5 m, the resolution
  reported by K. Khoshelham, S. Oude Elberink, "Accuracy and Resolution of Kinect Depth Data
  for Indoor Mapping Applications", Sensors 12(2):1437, 2012).
- Flying (mixed) pixels at depth discontinuities are characteristic of time of flight, missing
  data at edges and in projector shadows of structured light: H. Sarbolandi, D. Lefloch,
  A. Kolb, "Kinect Range Sensing: Structured-Light versus Time-of-Flight Kinect", CVIU 139,
  2015.  Their rates below are our choice (the papers describe them, they do not fit a rate).

The published σ_z were measured on the sensors' quantised output, so they already contain the
quantisation: the Gaussian part we add is reduced so that Gaussian + quantisation has exactly
the published variance (`gaussian_sigma_m`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.planes import Plane, segment_plane, weighted_pca_plane
from gtcapture.depth_model import HALF_PI, DepthNoiseModel, as_float, axial_sigma_m
from gtcapture.errors import InputError

# Output unit of the layout's PNGs: rounding to 1 mm adds 1/12 mm² of variance.
OUTPUT_STEP_M = 0.001
# NYU Depth v2 toolbox raw-disparity conversion: z = NYU_DEPTH_NUM_M / (NYU_DISPARITY_OFFSET − d).
NYU_DEPTH_NUM_M = 351.3
NYU_DISPARITY_OFFSET = 1092.5


def v1_disparity_from_depth(z_m: np.ndarray) -> np.ndarray:
    """Continuous Kinect v1 raw disparity for depth z (m) (NYU toolbox conversion, inverted)."""
    return NYU_DISPARITY_OFFSET - NYU_DEPTH_NUM_M / as_float(z_m)


def v1_depth_from_disparity(disparity: np.ndarray) -> np.ndarray:
    """Depth (m) for a Kinect v1 raw disparity value (NYU toolbox conversion)."""
    return NYU_DEPTH_NUM_M / (NYU_DISPARITY_OFFSET - as_float(disparity))


def quantisation_step_m(model: DepthNoiseModel, z_m: np.ndarray) -> np.ndarray:
    """Depth step (m) between adjacent raw values at depth z: one disparity step for v1."""
    z = as_float(z_m)
    if model.disparity_quantised:
        return z ** 2 / NYU_DEPTH_NUM_M
    return np.full_like(z, OUTPUT_STEP_M)


def gaussian_sigma_m(model: DepthNoiseModel, z_m: np.ndarray, theta_rad: np.ndarray, gain=1.0) -> np.ndarray:
    """σ (m) of the Gaussian depth noise to add before quantising, so that Gaussian noise,
    the sensor's quantisation and the 1 mm output rounding together have the published σ_z²
    (times gain², broadcastable: the image-edge and interference gains of gtcapture.sim.sensor_effects)."""
    quant_var = OUTPUT_STEP_M ** 2 / 12.0
    if model.disparity_quantised:
        quant_var = quant_var + quantisation_step_m(model, z_m) ** 2 / 12.0
    return np.sqrt(np.maximum((gain * axial_sigma_m(model, z_m, theta_rad)) ** 2 - quant_var, 0.0))


def dropout_probability(model: DepthNoiseModel, theta_rad: np.ndarray, extra_dropout=None) -> np.ndarray:
    """Probability (shape of theta_rad) that a pixel at an in-range depth reports no reading:
    a smooth ramp at grazing incidence, the model's random dropout rate everywhere and, if
    given, a further probability extra_dropout (broadcastable).  Out of range see `out_of_range`."""
    ramp = np.clip((as_float(theta_rad) - model.grazing_start_rad)
                   / (model.grazing_full_rad - model.grazing_start_rad), 0.0, 1.0)
    grazing = ramp * ramp * (3.0 - 2.0 * ramp)  # smoothstep
    p = 1.0 - (1.0 - grazing) * (1.0 - model.random_dropout)
    return p if extra_dropout is None else 1.0 - (1.0 - p) * (1.0 - extra_dropout)


def out_of_range(model: DepthNoiseModel, z_m: np.ndarray) -> np.ndarray:
    """(shape of z_m) bool: depths the sensor reports nothing at (outside its range, or NaN)."""
    z = as_float(z_m)
    return ~((z >= model.z_min_m) & (z <= model.z_max_m))


# A depth edge: a 4-neighbour farther by more than max(3 cm, 2 % of the depth).  The relative
# part keeps a floor seen at a grazing angle (≈ 1 % depth change per pixel row) from counting.
EDGE_JUMP_MIN_M = 0.03
EDGE_JUMP_REL = 0.02


def depth_edges(z_m: np.ndarray, *, jump_min_m: float = EDGE_JUMP_MIN_M, jump_rel: float = EDGE_JUMP_REL) -> np.ndarray:
    """Depth behind each edge pixel: (H, W) float64, the largest 4-neighbour depth exceeding
    the pixel's by more than max(jump_min_m, jump_rel·z) (inf where the neighbour is empty),
    NaN elsewhere.

    z_m : (H, W) float metres, NaN = nothing hit.
    """
    z = np.where(np.isfinite(z_m), z_m, np.inf)
    far = z.copy()
    np.maximum(far[1:], z[:-1], out=far[1:])
    np.maximum(far[:-1], z[1:], out=far[:-1])
    np.maximum(far[:, 1:], z[:, :-1], out=far[:, 1:])
    np.maximum(far[:, :-1], z[:, 1:], out=far[:, :-1])
    with np.errstate(invalid="ignore"):  # inf − inf where nothing is hit: not an edge anyway
        is_edge = np.isfinite(z) & (far - z > np.maximum(jump_min_m, jump_rel * z))
    return np.where(is_edge, far, np.nan)


@dataclass(frozen=True)
class PixelEffects:
    """Per-pixel inputs of `apply_depth_noise` from gtcapture.sim.sensor_effects, each (H, W)
    or None: sigma_gain (× σ_z), bias_m (added to the depth before noise: multipath, device
    bias, interference stripes), disparity_offset (v1: added to the raw disparity before it is
    quantised), extra_dropout (a further probability of no reading)."""

    sigma_gain: np.ndarray | None = None
    bias_m: np.ndarray | None = None
    disparity_offset: np.ndarray | None = None
    extra_dropout: np.ndarray | None = None


@dataclass(frozen=True)
class NoiseTerms:
    """What a frame's noise takes from its clean geometry alone, flat over the pixels (N,):
    the depth z_m (m, NaN = nothing hit), incidence theta_rad (rad) and σ gain (or None) they
    were computed at; sigma_m — σ (m) of the Gaussian depth noise (`gaussian_sigma_m`, 0 where
    nothing is hit); p_drop — probability of no reading at an in-range depth
    (`dropout_probability`, 1 where nothing is hit).  Computed once for a scene that holds
    still (`noise_terms`), drawn from every frame (`draw_depth_noise`)."""

    z_m: np.ndarray
    theta_rad: np.ndarray
    sigma_gain: np.ndarray | None
    sigma_m: np.ndarray
    p_drop: np.ndarray

    def with_pixels(self, index: np.ndarray, terms: NoiseTerms) -> NoiseTerms:
        """A copy with the pixels at flat indices index (K,) taken from terms (K,)."""
        def put(mine, theirs):
            if mine is None:
                return None
            out = mine.copy()
            out[index] = theirs
            return out

        return NoiseTerms(*(put(getattr(self, f), getattr(terms, f))
                            for f in ("z_m", "theta_rad", "sigma_gain", "sigma_m", "p_drop")))


def noise_terms(model: DepthNoiseModel, z_m: np.ndarray, theta_rad: np.ndarray, *, sigma_gain=None,
                extra_dropout=None) -> NoiseTerms:
    """The NoiseTerms of clean depths z_m (any shape, m along the optical axis, NaN = nothing
    hit) at incidences theta_rad (same shape, rad; NaN = grazing), with the effects' σ gain
    and extra dropout probability (same size or None; `PixelEffects`)."""
    z = as_float(z_m).reshape(-1)
    hit = np.isfinite(z)
    theta = np.where(np.isnan(theta_rad), HALF_PI, theta_rad).reshape(-1).astype(z.dtype, copy=False)
    gain = None if sigma_gain is None else np.asarray(sigma_gain).reshape(-1).astype(z.dtype, copy=False)
    extra = None if extra_dropout is None else np.asarray(extra_dropout).reshape(-1).astype(z.dtype, copy=False)
    sigma = gaussian_sigma_m(model, np.where(hit, z, model.z_min_m), theta, 1.0 if gain is None else gain)
    p_drop = dropout_probability(model, theta, extra)
    return NoiseTerms(z, theta, gain, np.where(hit, sigma, 0.0).astype(z.dtype, copy=False),
                      np.where(hit, p_drop, 1.0).astype(z.dtype, copy=False))


def draw_depth_noise(z_m: np.ndarray, terms: NoiseTerms, model: DepthNoiseModel, rng: np.random.Generator, *,
                     behind_edge_m: np.ndarray | None = None, bias_m: np.ndarray | None = None,
                     disparity_offset: np.ndarray | None = None) -> np.ndarray:
    """Noisy depth (shape and float dtype of z_m) metres; 0 = no reading.

    z_m : depth along the optical axis (m), NaN = nothing hit: the clean depth terms were
        computed at, or a frame's whose motion smeared or shadowed some pixels (NaN reads nothing).
    terms : `noise_terms` of the clean geometry (flat, z_m.size).  σ is the model's at the depth
        a pixel reads before the biases: where z_m or a flying pixel's mix differs from
        terms.z_m it is recomputed there.
    behind_edge_m : from `depth_edges` (NaN off edges); None = no edge effects.
    bias_m, disparity_offset : the effects' depth bias and v1 disparity offset (`PixelEffects`).
    Order: flying pixels at edges, biases, Gaussian axial noise, quantisation (v1 disparity,
    with its offset), dropouts (range, grazing angle, random, edges, extra), rounding to the
    1 mm output step.  Only the pixels that hit something draw noise.
    """
    z_m = as_float(z_m)
    hit = np.flatnonzero(np.isfinite(z_m))
    z = z_m.reshape(-1)[hit]  # a copy
    sigma, p_drop = terms.sigma_m[hit], terms.p_drop[hit]
    edge_drop = np.zeros(0, dtype=np.int64)
    if behind_edge_m is not None:
        behind = as_float(behind_edge_m).reshape(-1)[hit]
        edge = np.flatnonzero(~np.isnan(behind))
        with np.errstate(invalid="ignore"):
            farther = np.isfinite(behind[edge]) & (behind[edge] > z[edge])
        fly = edge[farther & (rng.random(len(edge)) < model.flying_pixel_prob)]
        z[fly] += rng.random(len(fly)) * (behind[fly] - z[fly])
        edge_drop = edge[rng.random(len(edge)) < model.edge_dropout_prob]
    moved = np.flatnonzero(z != terms.z_m[hit])
    if len(moved):
        at = hit[moved]
        sigma[moved] = gaussian_sigma_m(model, z[moved], terms.theta_rad[at],
                                        1.0 if terms.sigma_gain is None else terms.sigma_gain[at])
    if bias_m is not None:
        z += np.asarray(bias_m).reshape(-1)[hit].astype(z.dtype, copy=False)
    z_noisy = z + rng.standard_normal(len(z), dtype=np.float32) * sigma
    if model.disparity_quantised:
        d = v1_disparity_from_depth(np.maximum(z_noisy, 1e-3))
        if disparity_offset is not None:
            d = np.minimum(d + np.asarray(disparity_offset).reshape(-1)[hit].astype(z.dtype, copy=False),
                           NYU_DISPARITY_OFFSET - 1.0)
        z_noisy = v1_depth_from_disparity(np.rint(d))
    drop = rng.random(len(z), dtype=np.float32) < p_drop
    drop |= out_of_range(model, z_noisy)
    drop[edge_drop] = True
    z_noisy = np.round(z_noisy / OUTPUT_STEP_M) * OUTPUT_STEP_M
    z_noisy[drop] = 0.0
    out = np.zeros(z_m.size, dtype=z_m.dtype)
    out[hit] = z_noisy
    return out.reshape(z_m.shape)


def apply_depth_noise(z_m: np.ndarray, theta_rad: np.ndarray, model: DepthNoiseModel,
                      rng: np.random.Generator, *, behind_edge_m: np.ndarray | None = None,
                      effects: PixelEffects = PixelEffects()) -> np.ndarray:
    """Noisy depth (H, W) metres (float32 or float64 as z_m; 0 = no reading) of one frame of
    clean depth z_m (H, W) m (NaN = nothing hit) at incidences theta_rad (H, W) rad, with the
    effects' per-pixel gains, biases and dropouts: `noise_terms` then `draw_depth_noise`."""
    terms = noise_terms(model, z_m, theta_rad, sigma_gain=effects.sigma_gain, extra_dropout=effects.extra_dropout)
    return draw_depth_noise(z_m, terms, model, rng, behind_edge_m=behind_edge_m, bias_m=effects.bias_m,
                            disparity_offset=effects.disparity_offset)


# RANSAC's band (± ransac_threshold_m) would truncate the noise of a far v1 plane (σ ≈ 26 mm at
# 4 m), so it only finds the plane: the inliers are then re-chosen from a band WIDEN_BAND times
# wider by clipping at 3.5 σ about a least-squares refit, iterated.  (A median-absolute-
# deviation scale would collapse to 0 on the few discrete levels of v1's quantised depth on a
# frontal plane.)  Clipping a Gaussian at 3.5 σ lowers its std by 0.3 %.
_WIDEN_BAND = 5.0
_CLIP_SIGMAS = 3.5
_CLIP_ITERATIONS = 10


@dataclass(frozen=True)
class PlaneNoise:
    """Depth noise measured on a planar patch.

    sigma_m : σ of the depth residual z − z_plane along each pixel's ray, outliers clipped at 3.5 σ.
    plane_cam : the least-squares plane of the inliers in the camera frame (calibration.planes:
        normal away from the camera, offset = the camera's distance to it, m).
    z_m, theta_rad : (K,) depth and incidence angle of each inlier.
    n_points, inlier_fraction : size of the patch and the inliers' share.
    """

    sigma_m: float
    plane_cam: Plane
    z_m: np.ndarray
    theta_rad: np.ndarray
    n_points: int
    inlier_fraction: float


def measure_plane_noise(points_cam: np.ndarray, *, ransac_threshold_m: float = 0.03, iterations: int = 1000,
                        seed: int = 0) -> PlaneNoise:
    """Fit a plane to a cropped patch and measure the spread of the depth residual.

    points_cam : (N, 3) float64 camera-frame points (m) of one planar patch — crop first: on a
    whole frame RANSAC finds the biggest plane, not the one meant (API-NOTES).
    open3d's RANSAC finds the plane; the inliers are then re-chosen in a wider band by iterated
    3.5 σ clipping about a least-squares refit (see _WIDEN_BAND).
    """
    points_cam = np.asarray(points_cam, dtype=np.float64)
    if points_cam.ndim != 2 or points_cam.shape[1] != 3 or len(points_cam) < 100:
        raise InputError(f"need (N ≥ 100, 3) points of a planar patch, got {points_cam.shape}")
    _, ransac_inliers = segment_plane(points_cam, ransac_threshold_m, iterations=iterations, seed=seed)
    plane = weighted_pca_plane(points_cam[ransac_inliers])
    rays = points_cam / points_cam[:, 2:3]  # z = 1: a point's depth residual is −distance / (n·ray)
    keep = np.abs(plane.distance_m(points_cam)) < _WIDEN_BAND * ransac_threshold_m
    for _ in range(_CLIP_ITERATIONS):
        plane = weighted_pca_plane(points_cam[keep])
        residual = -plane.distance_m(points_cam) / (rays @ plane.normal)
        centre, sigma = np.median(residual[keep]), np.std(residual[keep])
        new = np.abs(residual - centre) <= _CLIP_SIGMAS * sigma
        if np.array_equal(new, keep):
            break
        keep = new
    p = points_cam[keep]
    theta = np.arccos(np.minimum(np.abs(rays[keep] @ plane.normal) / np.linalg.norm(rays[keep], axis=1), 1.0))
    return PlaneNoise(float(np.std(residual[keep])), plane, p[:, 2], theta, len(points_cam),
                      float(keep.mean()))


def temporal_sigma_by_radius(depth_m: np.ndarray, model_sigma_m: np.ndarray, rho: np.ndarray,
                             bins: tuple[tuple[float, float], ...]) -> list[float]:
    """Frame-to-frame σ over the model's σ, per bin of image radius: the median over the bin's
    pixels of std(depth over frames) / model_sigma_m, pixels valid in every frame only.

    depth_m : (F, H, W) frames of a static scene, metres, 0 = no reading (F ≥ 3).
    model_sigma_m : (H, W) the noise model's σ_z at each pixel's depth and angle (m).
    rho : (H, W) normalised image radius (gtcapture.sim.sensor_effects.normalised_radius).
    bins : ((ρ_from, ρ_to), ...).  Returns one ratio per bin (NaN for an empty bin).
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim != 3 or len(depth_m) < 3:
        raise InputError(f"need (F ≥ 3, H, W) frames, got {depth_m.shape}")
    valid = np.all(depth_m > 0, axis=0) & (model_sigma_m > 0)
    ratio = np.where(valid, depth_m.std(axis=0, ddof=1) / np.where(valid, model_sigma_m, 1.0), np.nan)
    out = []
    for lo, hi in bins:
        sel = valid & (rho >= lo) & (rho < hi)
        out.append(float(np.median(ratio[sel])) if sel.any() else float("nan"))
    return out


def flying_pixel_rate(depth_m: np.ndarray, fx: float, *, jump_m: float = 0.1, off_m: float = 0.03) -> dict:
    """Flying (mixed) pixels per metre of depth edge in one frame.

    depth_m : (H, W) metres, 0 = no reading; fx : focal length (px).
    An edge site is a step along a row or a column: pixels p0 and p3 three apart differ by more
    than jump_m while each side is locally flat (|p0 − p−1| and |p3 − p4| below off_m; a floor
    seen at a grazing angle ramps and is no step).  The two pixels between are flying when
    their depth lies more than off_m inside both ends, missing when they read nothing.
    Edge length: one pixel footprint z_near / fx per site (a step is found by one window).
    Returns {"edge_m", "flying", "per_edge_m", "missing_per_edge_m"}.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    edge_m = flying = missing = 0.0
    for img in (z, z.T):
        before, p0, m1, m2, p3, after = (img[:, k:img.shape[1] - 5 + k] for k in range(6))
        valid = (before > 0) & (p0 > 0) & (p3 > 0) & (after > 0)
        with np.errstate(invalid="ignore"):
            site = valid & (np.abs(p0 - p3) > jump_m) & (np.abs(p0 - before) < off_m) & (np.abs(p3 - after) < off_m)
        near, far = np.minimum(p0, p3), np.maximum(p0, p3)
        edge_m += float((near[site] / fx).sum())
        for mid in (m1, m2):
            flying += float((site & (mid > near + off_m) & (mid < far - off_m)).sum())
            missing += float((site & (mid == 0)).sum())
    return {"edge_m": edge_m, "flying": flying, "per_edge_m": flying / edge_m if edge_m else float("nan"),
            "missing_per_edge_m": missing / edge_m if edge_m else float("nan")}
