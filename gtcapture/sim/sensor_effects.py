"""The Kinect effects beyond per-pixel noise that make a two-Kinect studio hard (docs/kinect-sim.md).

Pure functions over arrays; `gtcapture.sim.kinect.DepthCamera` applies them.  Each effect has a
switch in `SensorEffects`; `default_effects(model)` turns on those that belong to the sensor
(multipath excepted, for now: even with the calibration's compensation, calibration.multipath,
it leaves the calibration outside its QA):

- **edge noise** (v2): the IR illumination falls off towards the image edges, so the axial σ
  grows there: σ = g(ρ) σ_z with g(ρ) = 1 + a ρ^p over the normalised image radius ρ (1 at the
  middle of each edge, √2 in the corners; `normalised_radius`).  a, p are fitted
  (`fit_edge_noise_gain`) to the ratios measured on a real Kinect v2 recording of a flat board
  and wall at 2–3 m (project issue 10): frame-to-frame σ over the centre model of Fankhauser et
  al. 2015 is 2.3× for ρ in [0.8, 1.0] and 4.8× in the corners (ρ ≥ 1.25).
- **multipath** (v2, time of flight): light reaching a pixel's surface point P by way of another
  surface point Q travels |Q| + |QP| instead of |P| from the illuminator; its phasor at the
  modulation frequency adds to the direct one, so concave corners read too far
  (`gtcapture.multipath`; one-bounce Lambertian model as in Fuchs, "Multipath interference
  compensation in time-of-flight camera images", ICPR 2010, and Jiménez et al., "Modeling and
  correction of multipath interference in time of flight cameras", Image Vis. Comput. 32, 2014).
- **interference** (v2): where another Kinect v2's illuminator also lights the surface (same
  modulation frequencies, unsynchronised), its light is background to this camera: the range
  noise of a time-of-flight pixel goes as √(total light) / own modulated light (R. Lange,
  P. Seitz, "Solid-state time-of-flight range camera", IEEE J. Quantum Electron. 37(3), 2001),
  so σ grows by √(1 + r), r the other illuminator's irradiance over this one's at the surface;
  the depth also gets stripes drifting from frame to frame and holes, growing with r
  (`interference_effects`; Sarbolandi, Lefloch, Kolb, CVIU 139, 2015, describe the effect;
  the stripe and hole magnitudes are our choice).
- **device errors** (v2): the lens distortion left after the factory intrinsics
  (`DeviceErrors.residual_distortion`, the rays the device really casts) and a depth bias of a
  few mm that depends on distance (`depth_bias_m`); drawn per device by `DeviceErrors.random`.
- **motion artefacts** (v2): the phase images of one depth frame are taken one after the
  other, so a pixel that a moving edge crosses during the capture mixes the two depths or reads
  nothing (`motion_smear`).
- **corner distortion** (v1): the structured-light depth has a radial disparity error growing
  towards the corners (Smisek, Jancosek, Pajdla, "3D with Kinect", ICCV Workshops 2011;
  Herrera, Kannala, Heikkilä, "Joint depth and color camera calibration with distortion
  correction", PAMI 34(10), 2012) — `corner_disparity_offset`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from gtcapture import multipath as one_bounce
from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import InputError
from gtcapture.multipath import DEFAULT_ALBEDO, KINECT_V2_MODULATION_HZ

# Edge-noise ratios measured on real Kinect v2 frames (issue 10): σ / σ_centre-model.
EDGE_NOISE_RING = (0.8, 1.0, 2.3)  # ρ from, ρ to, ratio
EDGE_NOISE_CORNER = (1.25, 4.8)  # ρ from, ratio


@dataclass(frozen=True)
class SensorEffects:
    """Switches and parameters of the effects (docs/kinect-sim.md cites each one's source).

    edge_noise, edge_gain_a, edge_gain_p : σ gain 1 + a ρ^p towards the image edges.
    multipath, multipath_albedo, multipath_grid_px, modulation_hz : one-bounce multipath,
        surfaces of this Lambertian albedo at the illuminator's wavelength, evaluated on a grid
        of every grid_px-th pixel and interpolated; the error combines those at the modulation
        frequencies (Kinect v2 measures at three, ≈ 16, 80 and 120 MHz, and unwraps one depth
        from them: libfreenect2's decoder; Järemo Lawin et al., ECCV 2016) weighted by f², the
        least-squares weights of phase measurements whose depth σ goes as 1/f (our choice).
    interference, interference_stripe_m, interference_period_px, interference_hole_prob : where
        another camera lights the surface with r times this one's irradiance: σ × √(1 + r),
        stripes of amplitude min(r, 1) × stripe_m and this period (image rows) with a random
        phase per frame, holes with probability min(r, 1) × hole_prob.
    device_errors, distortion_residual_px, depth_bias_m, depth_bias_per_m : spread of the
        per-device errors `DeviceErrors.random` draws (residual lens distortion, in px at the
        corners; depth bias at 2 m and its slope per metre, 1 σ).
    motion_artefacts, capture_span_s, motion_mix_prob, motion_drop_prob : a pixel crossed by a
        moving edge within capture_span_s reads a mix of the two depths / nothing.
    corner_distortion, corner_disparity_units : v1's disparity error at the corners (ρ = √2),
        growing as ρ², in raw disparity units (farther).
    """

    edge_noise: bool = False
    edge_gain_a: float = 0.0
    edge_gain_p: float = 2.0
    multipath: bool = False
    multipath_albedo: float = DEFAULT_ALBEDO
    multipath_grid_px: int = 24
    modulation_hz: tuple[float, ...] = KINECT_V2_MODULATION_HZ
    interference: bool = False
    interference_stripe_m: float = 0.002
    interference_period_px: float = 24.0
    interference_hole_prob: float = 0.02
    device_errors: bool = False
    distortion_residual_px: float = 0.5
    depth_bias_m: float = 0.002
    depth_bias_per_m: float = 0.001
    motion_artefacts: bool = False
    capture_span_s: float = 0.010
    motion_mix_prob: float = 0.5
    motion_drop_prob: float = 0.3
    corner_distortion: bool = False
    corner_disparity_units: float = 2.0

    def without(self, *names: str) -> "SensorEffects":
        """A copy with the named effects switched off, e.g. effects.without("multipath")."""
        return self._switched(names, False)

    def with_on(self, *names: str) -> "SensorEffects":
        """A copy with the named effects switched on, e.g. effects.with_on("multipath")."""
        return self._switched(names, True)

    def _switched(self, names: tuple[str, ...], on: bool) -> "SensorEffects":
        unknown = [n for n in names if n not in EFFECT_NAMES]
        if unknown:
            raise InputError(f"unknown effects {unknown}; expected some of {list(EFFECT_NAMES)}")
        return replace(self, **{n: on for n in names})

    @property
    def enabled(self) -> tuple[str, ...]:
        return tuple(n for n in EFFECT_NAMES if getattr(self, n))


EFFECT_NAMES = ("edge_noise", "multipath", "interference", "device_errors", "motion_artefacts", "corner_distortion")


def normalised_radius(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W) float32 image radius of every pixel about the principal point, normalised by the
    half width and half height: 1 at the middle of each edge, ≈ √2 in the corners."""
    u = (np.arange(intrinsics.width) - intrinsics.cx) / (intrinsics.width / 2.0)
    v = (np.arange(intrinsics.height) - intrinsics.cy) / (intrinsics.height / 2.0)
    return np.hypot(u[None, :], v[:, None]).astype(np.float32)


def edge_noise_gain(rho: np.ndarray, effects: SensorEffects) -> np.ndarray:
    """σ gain (same shape as rho) 1 + a ρ^p of the image radius ρ (`normalised_radius`)."""
    return 1.0 + effects.edge_gain_a * np.asarray(rho) ** effects.edge_gain_p


def _ring_means(rho: np.ndarray, a: float, p: float) -> tuple[float, float]:
    ring = (rho >= EDGE_NOISE_RING[0]) & (rho < EDGE_NOISE_RING[1])
    corner = rho >= EDGE_NOISE_CORNER[0]
    g = 1.0 + a * rho ** p
    return float(g[ring].mean()), float(g[corner].mean())


@functools.lru_cache(maxsize=8)
def fit_edge_noise_gain(intrinsics: CameraIntrinsics) -> tuple[float, float]:
    """(a, p) of the gain 1 + a ρ^p whose means over the image's pixels in the ring
    ρ ∈ [0.8, 1.0) and in the corners ρ ≥ 1.25 are the measured 2.3 and 4.8."""
    from scipy.optimize import least_squares

    rho = normalised_radius(intrinsics).astype(np.float64).ravel()

    def residual(x):
        ring, corner = _ring_means(rho, x[0], x[1])
        return [ring - EDGE_NOISE_RING[2], corner - EDGE_NOISE_CORNER[1]]

    sol = least_squares(residual, [1.5, 2.5], bounds=([0.0, 0.5], [20.0, 10.0]))
    return float(sol.x[0]), float(sol.x[1])


def default_effects(model: str, intrinsics: CameraIntrinsics) -> SensorEffects:
    """The effects that belong to a Kinect "v2" (time of flight) or "v1" (structured light),
    except multipath (switch it on with `replace(effects, multipath=True)`); the edge-noise
    gain is fitted for the camera's image (`fit_edge_noise_gain`)."""
    if model == "v1":
        return SensorEffects(corner_distortion=True)
    if model != "v2":
        raise InputError(f"unknown Kinect model {model!r}; expected 'v1' or 'v2'")
    a, p = fit_edge_noise_gain(intrinsics)
    # Multipath is modelled but not on by default: uncompensated it costs the calibration 0.74°
    # and 20 mm, compensated 0.11° and 2.2 mm with one pose's cameras 0.17° apart, beyond the
    # QA's 0.1° (docs/kinect-sim.md).
    return SensorEffects(edge_noise=True, edge_gain_a=a, edge_gain_p=p, interference=True, device_errors=True,
                         motion_artefacts=True)


@dataclass(frozen=True)
class DeviceErrors:
    """One device's own errors.

    residual_distortion : (k1, k2, p1, p2, k3) OpenCV model of what the factory intrinsics
        leave: the device really casts the rays of the nominal intrinsics with this distortion.
    depth_bias_m, depth_bias_per_m : depth reads z + b0 + b1 (z − 2 m).
    """

    residual_distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_bias_m: float = 0.0
    depth_bias_per_m: float = 0.0

    @classmethod
    def random(cls, effects: SensorEffects, intrinsics: CameraIntrinsics, rng: np.random.Generator) -> "DeviceErrors":
        """A device drawn from the spread in `effects` (none when effects.device_errors is off):
        k1 such that a corner pixel moves by N(0, distortion_residual_px), bias N(0, σ)."""
        if not effects.device_errors:
            return cls()
        r_corner2 = ((intrinsics.width / 2.0) / intrinsics.fx) ** 2 + ((intrinsics.height / 2.0) / intrinsics.fy) ** 2
        shift_px = rng.normal(0.0, effects.distortion_residual_px)
        # A radial term k1 r² moves a corner pixel by k1 r³ f (r: normalised radius at the corner).
        k1 = shift_px / (intrinsics.fx * r_corner2 ** 1.5)
        return cls((float(k1), 0.0, 0.0, 0.0, 0.0), float(rng.normal(0.0, effects.depth_bias_m)),
                   float(rng.normal(0.0, effects.depth_bias_per_m)))

    def to_dict(self) -> dict:
        return {"residual_distortion": list(self.residual_distortion), "depth_bias_m": self.depth_bias_m,
                "depth_bias_per_m": self.depth_bias_per_m}


def depth_bias_m(z_m: np.ndarray, device: DeviceErrors) -> np.ndarray:
    """The device's depth bias (m, shape of z_m) at depth z_m (m)."""
    return device.depth_bias_m + device.depth_bias_per_m * (z_m - 2.0)


def multipath_bias_image(z_m: np.ndarray, normals_cam: np.ndarray, dirs_cam: np.ndarray, effects: SensorEffects,
                         fx: float) -> np.ndarray:
    """The multipath depth error (H, W) float32 m of a clean depth image with the effects'
    parameters (`gtcapture.multipath.multipath_bias_image`, which the calibration's
    compensation shares)."""
    return one_bounce.multipath_bias_image(z_m, normals_cam, dirs_cam, fx, grid_px=effects.multipath_grid_px,
                                           albedo=effects.multipath_albedo, modulation_hz=effects.modulation_hz)


def interference_effects(ratio: np.ndarray, effects: SensorEffects, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The other illuminators' irradiance over this camera's own at each pixel's surface point
    (ratio (H, W) ≥ 0, 0 where no other camera lights it) → the σ gain √(1 + r) (H, W), the
    stripe depth error (H, W) m (rows, random phase per frame) and the hole probability (H, W)."""
    h, _ = ratio.shape
    phase = rng.uniform(0.0, 2.0 * math.pi)
    stripes = effects.interference_stripe_m * np.sin(2.0 * math.pi * np.arange(h) / effects.interference_period_px
                                                     + phase)
    r = np.asarray(ratio, dtype=np.float32)
    strength = np.minimum(r, 1.0)
    gain = np.sqrt(1.0 + r).astype(np.float32)
    stripe_m = (strength * stripes[:, None]).astype(np.float32)
    holes = (strength * effects.interference_hole_prob).astype(np.float32)
    return gain, stripe_m, holes


def illumination_ratio(p_world: np.ndarray, normals_world: np.ndarray, own_world: np.ndarray,
                       other_world: np.ndarray) -> np.ndarray:
    """(N,) irradiance from an illuminator at other_world (3,) over that from one at own_world
    (3,) at surface points p_world (N, 3) with normals (N, 3) (either sign): cos θ / d² each."""
    def irradiance(source):
        d = source - p_world
        dist2 = np.maximum((d * d).sum(axis=1), 1e-6)
        return np.abs((normals_world * d).sum(axis=1)) / dist2 ** 1.5

    return irradiance(other_world) / np.maximum(irradiance(own_world), 1e-9)


def motion_smear(z_m: np.ndarray, z_before_m: np.ndarray, effects: SensorEffects, rng: np.random.Generator,
                 *, jump_m: float = 0.03) -> np.ndarray:
    """Depth (H, W) where a moving edge crossed a pixel during the capture: z_m is the clean
    depth at the frame's instant, z_before_m capture_span_s earlier (NaN = no hit).  A pixel
    whose depth changed by more than jump_m reads, with motion_mix_prob, a uniform mix of the
    two, and with motion_drop_prob nothing (NaN)."""
    out = z_m.copy()
    with np.errstate(invalid="ignore"):
        crossed = np.flatnonzero((np.abs(z_m - z_before_m) > jump_m).ravel()
                                 | (np.isfinite(z_m) != np.isfinite(z_before_m)).ravel())
    if not len(crossed):
        return out
    flat, before = out.reshape(-1), z_before_m.reshape(-1)
    u = rng.random(len(crossed))
    both = np.isfinite(flat[crossed]) & np.isfinite(before[crossed])
    mix = crossed[(u < effects.motion_mix_prob) & both]
    flat[mix] += rng.random(len(mix)).astype(flat.dtype) * (before[mix] - flat[mix])
    drop = crossed[(u >= effects.motion_mix_prob) & (u < effects.motion_mix_prob + effects.motion_drop_prob)]
    flat[drop] = np.nan
    return out


def corner_disparity_offset(rho: np.ndarray, effects: SensorEffects) -> np.ndarray:
    """v1's raw-disparity error (shape of rho): D ρ²/2, D at the corners (ρ = √2); the raw
    value grows with depth (z = 351.3 / (1092.5 − d)), so the corners read farther."""
    return effects.corner_disparity_units * 0.5 * np.asarray(rho) ** 2
