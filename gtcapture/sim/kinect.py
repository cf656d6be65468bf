"""Virtual Kinects: intrinsics, placement, free-running clocks, ray-cast depth with sensor noise.

- `kinect_intrinsics("v2" | "v1")` — the nominal depth-camera model of each sensor.
- `place_cameras` — cameras on a circle in front of the capture volume, looking at it
  (T_world_cam, OpenCV optical frames: x right, y down, z forward; world +y up, floor y = 0).
- `CameraClock` — each Kinect free-runs on its own oscillator (offset, drift, host-arrival
  jitter, dropped frames): the two streams are not hardware-synchronised, as in the paper.
- `DepthCamera.render` — depth by ray casting with open3d's `RaycastingScene` (Embree), then
  the noise model of gtcapture.sim.depth_noise.  The static studio is ray-cast once per camera
  and cached; per frame only the dynamic meshes (the body, a board) are cast, and only over
  their bounding rectangle in the image.
- `record_stream` — renders a scene over time on a camera's clock into a layout DepthStream.
- `plane_realism`, `simulated_plane_noise` — the realism checks: noise on a planar patch of a
  real depth frame, on the same plane simulated, and as the model predicts.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np
import open3d as o3d
import trimesh

from calibration.planes import Plane, oriented
from gtcapture.camera import CameraIntrinsics, depth_to_points
from gtcapture.depth_formats import metres_to_mm
from gtcapture.depth_model import DepthNoiseModel, axial_sigma_m, lateral_sigma_px, noise_model
from gtcapture.errors import InputError
from gtcapture.frames import check_transform, make_transform
from gtcapture.layout import DepthStream
from gtcapture.sim.depth_noise import (
    NoiseTerms,
    PlaneNoise,
    depth_edges,
    draw_depth_noise,
    measure_plane_noise,
    noise_terms,
)
from gtcapture.sim.sensor_effects import (
    DeviceErrors,
    SensorEffects,
    corner_disparity_offset,
    default_effects,
    depth_bias_m,
    edge_noise_gain,
    illumination_ratio,
    interference_effects,
    interference_stripes_m,
    motion_smear,
    multipath_bias_image,
    normalised_radius,
)
from gtcapture.sim.studio import studio_scene

# Kinect v2 depth: 512×424.  Factory IR focal lengths cluster at ≈ 365 px: libfreenect2's
# default 365.456 px; iai_kinect2's per-device calibrations 364.8–366.9 px (../shared/data/
# calibration/kinect_v2_iai).  Together with the 70.6° × 60° field of view of the spec.
KINECT_V2_SIZE = (512, 424)
KINECT_V2_FOCAL_PX = 365.0
# Kinect v1 depth registered to colour: 640×480, f = 525 px (the ROS/OpenNI default used by
# TUM RGB-D and PCL); the raw IR camera is ≈ 580 px (Khoshelham & Oude Elberink 2012).
KINECT_V1_SIZE = (640, 480)
KINECT_V1_FOCAL_PX = 525.0
KINECT_RATE_HZ = 30.0
# Ray-cast rays are padded by this many pixels around a dynamic mesh's projected bounding box
# (covers lateral edge jitter, several σ_L).
_ROI_PAD_PX = 4
# Rays closer than this to the camera (m) are ignored when projecting dynamic meshes.
_NEAR_M = 0.05
# Interference: which surface points another camera lights is tested on every 4th pixel.
_LIT_STRIDE_PX = 4
# Rendered frames waiting for the writer thread (each 0.4 MB), at most.
_WRITES_IN_FLIGHT = 8


def kinect_intrinsics(model: str = "v2") -> CameraIntrinsics:
    """Nominal depth intrinsics of a Kinect "v2" (512×424, f ≈ 365 px) or "v1" (640×480, f = 525 px).

    Principal point at the image centre ((W − 1)/2, (H − 1)/2); no distortion; depth in mm.
    """
    noise_model(model)  # validates the name
    (w, h), f = (KINECT_V2_SIZE, KINECT_V2_FOCAL_PX) if model == "v2" else (KINECT_V1_SIZE, KINECT_V1_FOCAL_PX)
    return CameraIntrinsics(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0,
                            depth_scale_m=0.001, model=f"kinect-{model}")


def look_at(eye_world: np.ndarray, target_world: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at eye (3,) looking at target (3,), world +y up."""
    eye = np.asarray(eye_world, dtype=np.float64)
    z = np.asarray(target_world, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    if np.linalg.norm(x) < 1e-9:
        raise InputError("a camera cannot look straight up or down (its x axis is undefined)")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image, as OpenCV's y
    return make_transform(np.column_stack([x, y, z]), eye)


def _draw(value, rng: np.random.Generator | None, name: str) -> float:
    """A scalar, or uniform in a (lo, hi) range (its middle without an rng)."""
    lo, hi = (float(value), float(value)) if np.isscalar(value) else (float(value[0]), float(value[1]))
    if hi < lo:
        raise InputError(f"{name} range must be (low, high), got {value}")
    return (lo + hi) / 2.0 if rng is None else float(rng.uniform(lo, hi))


def place_cameras(n: int = 2, *, distance_m=(2.0, 3.5), separation_deg=(60.0, 90.0), height_m=(1.2, 2.0),
                  target_world=(0.0, 1.0, 0.0), rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Place n cameras in front of the capture volume (the +z side), all looking at target_world.

    distance_m : horizontal distance to the target (m), scalar or (lo, hi) range.
    separation_deg : azimuth between neighbouring cameras (deg), scalar or range; the fan is
        centred on +z (the subject's front at the T-pose).
    height_m : camera height above the floor (m), scalar or range.
    rng : draws each range uniformly; None = the middle of every range (a nominal studio).
    Returns {"cam0": T_world_cam0 (4, 4), ...}, OpenCV optical frames, metres.
    """
    if n < 1:
        raise InputError(f"need at least one camera, got n={n}")
    target = np.asarray(target_world, dtype=np.float64)
    if target.shape != (3,):
        raise InputError(f"target_world must be a 3-vector, got {target.shape}")
    seps = [_draw(separation_deg, rng, "separation_deg") for _ in range(n - 1)]
    azimuths = np.concatenate([[0.0], np.cumsum(seps)])
    azimuths = np.deg2rad(azimuths - azimuths[-1] / 2.0)
    out = {}
    for i, az in enumerate(azimuths):
        d = _draw(distance_m, rng, "distance_m")
        eye = np.array([target[0] + d * np.sin(az), _draw(height_m, rng, "height_m"), target[2] + d * np.cos(az)])
        out[f"cam{i}"] = look_at(eye, target)
    return out


@dataclass(frozen=True)
class ClockSchedule:
    """Frames a free-running camera delivered: frame (N,) int64 device counter (gaps = dropped
    frames), t_true_s (N,) capture instants on the true clock, t_device_s (N,) the camera's own
    timestamps, t_host_s (N,) arrival on the base station's clock (s); n_scheduled frames were
    captured in all (delivered + dropped)."""

    frame: np.ndarray
    t_true_s: np.ndarray
    t_device_s: np.ndarray
    t_host_s: np.ndarray
    n_scheduled: int


@dataclass(frozen=True)
class CameraClock:
    """A camera's free-running clock.

    offset_s : device clock reading at true time 0 (s).
    drift_ppm : oscillator rate error; the device clock runs (1 + drift·1e-6) × true time, and
        so does its frame period (frames come every 1/rate on the *device* clock).
    jitter_s : σ of the host-arrival delay jitter (USB transfer, driver); half-normal.
    drop_prob : probability a frame never reaches the host.
    rate_hz : nominal frame rate (Kinect: 30 Hz).
    latency_s : mean exposure-to-arrival latency on the host.
    """

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    jitter_s: float = 0.0
    drop_prob: float = 0.0
    rate_hz: float = KINECT_RATE_HZ
    latency_s: float = 0.0

    def __post_init__(self):
        if not self.rate_hz > 0:
            raise InputError(f"rate_hz must be positive, got {self.rate_hz}")
        if not 0.0 <= self.drop_prob < 1.0:
            raise InputError(f"drop_prob must be in [0, 1), got {self.drop_prob}")
        if self.jitter_s < 0 or self.latency_s < 0:
            raise InputError("jitter_s and latency_s must be ≥ 0")

    @classmethod
    def random(cls, rng: np.random.Generator, *, rate_hz: float = KINECT_RATE_HZ) -> "CameraClock":
        """A plausible unsynchronised Kinect: offset up to 1000 s, ±50 ppm (a crystal's
        tolerance), 2 ms arrival jitter, 20–40 ms latency, 0.5 % dropped frames."""
        return cls(offset_s=float(rng.uniform(0.0, 1000.0)), drift_ppm=float(rng.uniform(-50.0, 50.0)),
                   jitter_s=0.002, drop_prob=0.005, rate_hz=rate_hz, latency_s=float(rng.uniform(0.02, 0.04)))

    def schedule(self, duration_s: float, rng: np.random.Generator, *, host_offset_s: float = 0.0) -> ClockSchedule:
        """Frames captured during true time [0, duration_s): a random phase, one frame per device
        period, some dropped.  host clock = true time + host_offset_s (+ latency and jitter)."""
        if not duration_s > 0:
            raise InputError(f"duration_s must be positive, got {duration_s}")
        scale = 1.0 + self.drift_ppm * 1e-6
        period_true_s = 1.0 / (self.rate_hz * scale)
        phase_s = rng.uniform(0.0, period_true_s)
        n = int(np.floor((duration_s - phase_s) / period_true_s)) + 1
        frame = np.arange(n, dtype=np.int64)
        t_true = phase_s + frame * period_true_s
        keep = rng.random(n) >= self.drop_prob
        t_host = t_true + host_offset_s + self.latency_s + np.abs(rng.standard_normal(n)) * self.jitter_s
        t_device = self.offset_s + scale * t_true
        # Arrival jitter could reorder frames on the host; a receiver stamps them in order.
        t_host = np.maximum.accumulate(t_host)
        return ClockSchedule(frame[keep], t_true[keep], t_device[keep], t_host[keep], n)

    def frames(self, duration_s: float, rng: np.random.Generator, *,
               host_offset_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_true_s (N,), t_device_s (N,), t_host_s (N,)) of the delivered frames; see `schedule`."""
        s = self.schedule(duration_s, rng, host_offset_s=host_offset_s)
        return s.t_true_s, s.t_device_s, s.t_host_s

    def to_dict(self) -> dict:
        return {"offset_s": self.offset_s, "drift_ppm": self.drift_ppm, "jitter_s": self.jitter_s,
                "drop_prob": self.drop_prob, "rate_hz": self.rate_hz, "latency_s": self.latency_s}


def _mesh_arrays(meshes: list[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes into one (V, 3) float32 vertex and (F, 3) uint32 face array."""
    verts, faces, base = [], [], 0
    for m in meshes:
        verts.append(np.asarray(m.vertices, dtype=np.float32))
        faces.append(np.asarray(m.faces, dtype=np.int64) + base)
        base += len(m.vertices)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(verts), np.concatenate(faces).astype(np.uint32)


class _Scene:
    """One open3d RaycastingScene (immutable once queried) over a list of meshes."""

    def __init__(self, meshes: list[trimesh.Trimesh]):
        self.vertices, faces = _mesh_arrays(meshes)
        self.scene = None
        if len(faces):
            self.scene = o3d.t.geometry.RaycastingScene()
            self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(faces))

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rays (N, 6) float32 → t_hit (N,) float32 (inf = miss), normals (N, 3) float32."""
        if self.scene is None:
            return np.full(len(rays), np.inf, np.float32), np.zeros((len(rays), 3), np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)))
        return ans["t_hit"].numpy(), ans["primitive_normals"].numpy()

    def occluded(self, rays: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """(N,) bool: is something hit before each ray's tfar (per ray, in direction lengths)?"""
        if self.scene is None or not len(rays):
            return np.zeros(len(rays), dtype=bool)
        t_hit, _ = self.cast(rays)
        return t_hit < tfar


@dataclass
class _Geometry:
    """The clean cast of one frame's world (all (H·W,) flat): depth t (m along the ray with
    z = 1, inf = miss), incidence theta (rad), world normals (H·W, 3), the scenes cast, and
    what the noise and the effects derive from the geometry alone (`DepthCamera._geometry`,
    kept while the scene holds still): the clean depth z (NaN = miss), the depth edges (depth
    behind each edge pixel, NaN elsewhere, `depth_edges`), the band of pixels whose rays the
    lateral noise jitters (flat indices (K,)) with their σ_L (K,) px, the multipath bias, the
    irradiance from the other cameras' illuminators over this one's, the σ gain, extra
    dropout probability and stripe strength of the effects, the surface's depth bias
    (multipath + the device's, m) and the noise's terms (`noise_terms`)."""

    t: np.ndarray
    theta: np.ndarray
    normals_world: np.ndarray
    scenes: list
    z: np.ndarray | None = None
    behind_edge_m: np.ndarray | None = None
    band: np.ndarray | None = None
    band_sigma_px: np.ndarray | None = None
    multipath_m: np.ndarray | None = None
    lit_ratio: np.ndarray | None = None
    sigma_gain: np.ndarray | None = None
    extra_dropout: np.ndarray | None = None
    stripe_strength: np.ndarray | None = None
    bias_m: np.ndarray | None = None
    terms: NoiseTerms | None = None


class DepthCamera:
    """A virtual Kinect at T_world_cam that renders noisy depth images of a world of meshes.

    intrinsics : CameraIntrinsics without distortion (see `kinect_intrinsics`): the nominal
        model a driver reports (cameras/<cam>.json).
    T_world_cam : (4, 4) OpenCV optical frame in the world, metres.
    model : "v2" or "v1", selects the noise model (gtcapture.depth_model).
    static_world : meshes that never move, ray-cast once and cached; default the studio
        (`studio_scene()`); pass [] for an empty world.  `render(meshes_world)` then adds the
        moving meshes of the frame (the body, a board): do not pass the studio again there.
    effects : gtcapture.sim.sensor_effects.SensorEffects; default `default_effects(model)`.
    device : this device's own errors (residual lens distortion, depth bias); default none.
        `DeviceErrors.random(effects, intrinsics, rng)` draws a device.
    other_cameras : T_world_cam (4, 4) of the other Kinects whose illuminators light the scene
        (interference where they light what this one sees).
    """

    def __init__(self, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray, model: str = "v2", *,
                 static_world: list[trimesh.Trimesh] | None = None, effects: SensorEffects | None = None,
                 device: DeviceErrors | None = None, other_cameras: list[np.ndarray] = ()):
        if any(k != 0.0 for k in intrinsics.distortion):
            raise InputError(f"a virtual Kinect is an ideal pinhole; got distortion {intrinsics.distortion}")
        self.intrinsics = intrinsics
        self.T_world_cam = check_transform(T_world_cam, "T_world_cam")
        self.model = model
        self.noise: DepthNoiseModel = noise_model(model)
        self.effects = default_effects(model, intrinsics) if effects is None else effects
        self.device = DeviceErrors() if device is None else device
        self.other_cameras = [check_transform(T, "other camera's T_world_cam") for T in other_cameras]
        self.static_world = studio_scene() if static_world is None else list(static_world)
        true_lens = dataclasses.replace(intrinsics, distortion=tuple(self.device.residual_distortion))
        self._dirs_cam = true_lens.pixel_rays().reshape(-1, 3)  # (H·W, 3), z = 1: the rays really cast
        self._rays_all = self._rays(self._dirs_cam)  # (H·W, 6) float32, origin + world direction
        d_world = self._rays_all[:, 3:]
        self._unit_world = d_world / np.linalg.norm(d_world, axis=1, keepdims=True)  # float32
        self._static_cache: tuple[_Scene, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._last: tuple[bytes, _Geometry] | None = None  # the last frame's geometry, by its vertices
        rho = normalised_radius(intrinsics)
        self._edge_gain = edge_noise_gain(rho, self.effects).astype(np.float32) if self.effects.edge_noise else None
        self._corner_disparity = (corner_disparity_offset(rho, self.effects).astype(np.float32)
                                  if self.effects.corner_distortion and self.noise.disparity_quantised else None)

    def __getstate__(self) -> dict:
        """Picklable (to render in a worker process): the ray-casting caches stay behind."""
        state = dict(self.__dict__)
        state["_static_cache"], state["_last"] = None, None
        return state

    def with_effects(self, effects: SensorEffects) -> "DepthCamera":
        """The same device with other effects (sharing the cached cast of the static world)."""
        twin = DepthCamera(self.intrinsics, self.T_world_cam, self.model, static_world=self.static_world,
                           effects=effects, device=self.device, other_cameras=self.other_cameras)
        twin._static_cache = self._static_cache
        return twin

    # -- geometry ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.intrinsics.height, self.intrinsics.width

    def _rays(self, dirs_cam: np.ndarray) -> np.ndarray:
        """(N, 6) float32 open3d rays (world origin, world direction) for camera directions (N, 3)."""
        rays = np.empty((len(dirs_cam), 6), dtype=np.float32)
        rays[:, :3] = self.T_world_cam[:3, 3]
        rays[:, 3:] = dirs_cam @ self.T_world_cam[:3, :3].T
        return rays

    def _static(self) -> tuple[_Scene, np.ndarray, np.ndarray, np.ndarray]:
        """The static scene, its depth (H·W,) m (inf = miss), incidence (H·W,) rad and world
        normals (H·W, 3), cached."""
        if self._static_cache is None:
            scene = _Scene(self.static_world)
            t, n = scene.cast(self._rays_all)
            self._static_cache = (scene, t, self._incidence_rad(self._unit_world, n), n)
        return self._static_cache

    def _roi(self, meshes_world: list[trimesh.Trimesh]) -> np.ndarray:
        """Flat pixel indices (ascending) of the union of the meshes' padded bounding rectangles
        in the image (a board's and its holder's: far fewer rays than one rectangle round all)."""
        h, w = self.shape
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        intr = self.intrinsics
        inside = np.zeros((h, w), dtype=bool)
        for mesh in meshes_world:
            p_cam = (np.asarray(mesh.vertices, dtype=np.float64) - t) @ R
            if not len(p_cam) or np.all(p_cam[:, 2] < _NEAR_M):
                continue
            if np.any(p_cam[:, 2] < _NEAR_M):  # straddles the camera plane: cast everything
                return np.arange(h * w)
            u = intr.fx * p_cam[:, 0] / p_cam[:, 2] + intr.cx
            v = intr.fy * p_cam[:, 1] / p_cam[:, 2] + intr.cy
            u0, u1 = int(max(np.floor(u.min()) - _ROI_PAD_PX, 0)), int(min(np.ceil(u.max()) + _ROI_PAD_PX, w - 1))
            v0, v1 = int(max(np.floor(v.min()) - _ROI_PAD_PX, 0)), int(min(np.ceil(v.max()) + _ROI_PAD_PX, h - 1))
            inside[v0:v1 + 1, u0:u1 + 1] = True  # empty when the rectangle lies outside the image
        return np.flatnonzero(inside)

    def _cast_all(self, scenes: list[_Scene], dirs_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit over all scenes: depth (N,) m (inf = miss) and world normals (N, 3)."""
        rays = self._rays(dirs_cam)
        t_best, n_best = np.full(len(rays), np.inf, np.float32), np.zeros((len(rays), 3), np.float32)
        for s in scenes:
            t, n = s.cast(rays)
            closer = t < t_best
            t_best[closer], n_best[closer] = t[closer], n[closer]
        return t_best, n_best

    def _cast_dynamic(self, meshes_world: list[trimesh.Trimesh]
                      ) -> tuple[_Scene, np.ndarray, np.ndarray, np.ndarray]:
        """The moving meshes cast over their image rectangle: their scene, the flat pixel
        indices (K,) where they are nearer than the static world, and there their depth (K,) m,
        world normals (K, 3)."""
        _, t_static, _, _ = self._static()
        dyn = _Scene(list(meshes_world))
        roi = self._roi(meshes_world)
        if not len(roi):
            return dyn, roi, np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
        t_dyn, n_dyn = dyn.cast(self._rays_all[roi])
        closer = np.flatnonzero(t_dyn < t_static[roi])
        return dyn, roi[closer], t_dyn[closer], n_dyn[closer]

    def _clean(self, meshes_world: list[trimesh.Trimesh]) -> _Geometry:
        """The clean cast of static_world + meshes_world (arrays owned by the caller)."""
        static, t_static, theta_static, n_static = self._static()
        geo = _Geometry(t_static.copy(), theta_static.copy(), n_static.copy(), [static])
        if meshes_world:
            dyn, pix, t_dyn, n_dyn = self._cast_dynamic(meshes_world)
            geo.t[pix] = t_dyn
            geo.normals_world[pix] = n_dyn
            geo.theta[pix] = self._incidence_rad(self._unit_world[pix], n_dyn)
            geo.scenes.append(dyn)
        return geo

    def _clean_depth(self, meshes_world: list[trimesh.Trimesh]) -> np.ndarray:
        """The clean depth (H·W,) m of static_world + meshes_world, NaN where nothing is hit
        (`_clean`'s depth without its normals and angles)."""
        _, t_static, _, _ = self._static()
        z = np.where(np.isfinite(t_static), t_static, np.nan)
        if meshes_world:
            _, pix, t_dyn, _ = self._cast_dynamic(meshes_world)
            z[pix] = t_dyn
        return z

    def _geometry(self, meshes_world: list[trimesh.Trimesh]) -> _Geometry:
        """`_clean` plus the geometry-only effects and noise terms, reused while the meshes do
        not move (a held board, a subject standing still): the key is the bytes of every vertex."""
        key = _vertex_key(meshes_world)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        geo = self._clean(meshes_world)
        h, w = self.shape
        geo.z = np.where(np.isfinite(geo.t), geo.t, np.nan)
        z = geo.z.reshape(h, w)
        # Lateral noise: the pixels next to a depth edge see the edge displaced by σ_L px
        # (Nguyen 2012); `_render_noisy` re-casts those rays through jittered sub-pixel positions.
        geo.behind_edge_m = depth_edges(z).reshape(-1)
        geo.band = np.flatnonzero(_dilate(~np.isnan(geo.behind_edge_m).reshape(h, w)).reshape(-1))
        geo.band_sigma_px = lateral_sigma_px(self.noise, np.nan_to_num(geo.theta[geo.band]))
        if self.effects.multipath:
            n_cam = (geo.normals_world @ self.T_world_cam[:3, :3]).reshape(h, w, 3)
            geo.multipath_m = multipath_bias_image(z, n_cam, self._dirs_cam.reshape(h, w, 3), self.effects,
                                                   self.intrinsics.fx).reshape(-1)
        geo.sigma_gain = None if self._edge_gain is None else self._edge_gain.reshape(-1)
        if self.effects.interference and self.other_cameras:
            geo.lit_ratio = self._lit_by_others(geo.z, geo.normals_world, geo.scenes)
            lit_gain, geo.stripe_strength, holes = interference_effects(geo.lit_ratio.reshape(h, w), self.effects)
            geo.sigma_gain = lit_gain.reshape(-1) if geo.sigma_gain is None else geo.sigma_gain * lit_gain.reshape(-1)
            geo.extra_dropout = holes.reshape(-1)
        geo.bias_m = self._surface_bias_m(geo.z, geo.multipath_m)
        geo.terms = self._noise_terms(geo, None if self._last is None else self._last[1])
        self._last = (key, geo)
        return geo

    def _noise_terms(self, geo: _Geometry, last: _Geometry | None) -> NoiseTerms:
        """The noise terms of geo: the last frame's, recomputed where depth, incidence, σ gain or
        extra dropout differ (a moving board or body changes a part of the image)."""
        if last is None or any((now is None) != (before is None) for now, before in (
                (geo.sigma_gain, last.sigma_gain), (geo.extra_dropout, last.extra_dropout))):
            return self._terms_at(geo, slice(None), geo.z, geo.theta)
        differs = (geo.t != last.t) | (geo.theta != last.theta)
        for now, before in ((geo.sigma_gain, last.sigma_gain), (geo.extra_dropout, last.extra_dropout)):
            if now is not None:
                differs |= now != before
        index = np.flatnonzero(differs)
        return last.terms.with_pixels(index, self._terms_at(geo, index, geo.z[index], geo.theta[index]))

    def _terms_at(self, geo: _Geometry, index, z_m: np.ndarray, theta_rad: np.ndarray) -> NoiseTerms:
        """`noise_terms` of the pixels at index (flat indices or a slice) with clean depths z_m
        and incidences theta_rad (rad) there, under geo's σ gain and extra dropout."""
        return noise_terms(self.noise, z_m, theta_rad,
                           sigma_gain=None if geo.sigma_gain is None else geo.sigma_gain[index],
                           extra_dropout=None if geo.extra_dropout is None else geo.extra_dropout[index])

    def _surface_bias_m(self, z: np.ndarray, multipath_m: np.ndarray | None) -> np.ndarray | None:
        """The depth bias (K,) float32 m of surface points at clean depths z (K,) m: multipath
        (K,) m, or None, plus the device's bias; None when there is neither."""
        if not (self.effects.device_errors and (self.device.depth_bias_m or self.device.depth_bias_per_m)):
            return multipath_m
        device = np.nan_to_num(depth_bias_m(z, self.device)).astype(np.float32)
        return device if multipath_m is None else multipath_m + device

    @staticmethod
    def _incidence_rad(unit_world: np.ndarray, normals_world: np.ndarray) -> np.ndarray:
        """Angle (N,) rad between unit viewing rays (N, 3) and surface normals (N, 3)."""
        cos = np.abs(np.einsum("ij,ij->i", unit_world, normals_world))
        return np.arccos(np.minimum(cos, 1.0))

    # -- public -------------------------------------------------------------------------------
    def render_clean(self, meshes_world: list[trimesh.Trimesh]) -> np.ndarray:
        """Noise-free depth (H, W) float64 metres along the optical axis; NaN where nothing is hit
        (static_world plus meshes_world, each a trimesh in world coordinates, metres)."""
        t = self._clean(meshes_world).t
        return np.where(np.isfinite(t), t, np.nan).reshape(self.shape).astype(np.float64)

    def incidence_clean(self, meshes_world: list[trimesh.Trimesh]) -> np.ndarray:
        """Incidence angle (H, W) rad between surface normal and viewing ray; NaN where nothing is hit."""
        geo = self._clean(meshes_world)
        return np.where(np.isfinite(geo.t), geo.theta, np.nan).reshape(self.shape).astype(np.float64)

    def render_m(self, meshes_world: list[trimesh.Trimesh], rng: np.random.Generator, *,
                 meshes_before: list[trimesh.Trimesh] | None = None) -> np.ndarray:
        """Noisy depth (H, W) float64 metres, 0 = no reading (see `render`)."""
        return self._render_noisy(meshes_world, rng, meshes_before).astype(np.float64)

    def _render_noisy(self, meshes_world: list[trimesh.Trimesh], rng: np.random.Generator,
                      meshes_before: list[trimesh.Trimesh] | None = None) -> np.ndarray:
        """Noisy depth (H, W) float32 metres, 0 = no reading (the renderer works in float32,
        open3d's ray precision; 1 mm output steps need far less).  While the scene holds still
        only the random parts are drawn per frame: the lateral jitter of the band's rays (and
        their noise terms), the flying pixels, the stripes, the Gaussian noise, the dropouts."""
        h, w = self.shape
        geo = self._geometry(meshes_world)
        z, band, terms, bias = geo.z, geo.band, geo.terms, geo.bias_m
        if len(band):
            jitter = rng.standard_normal((len(band), 2)) * geo.band_sigma_px[:, None]
            dirs = self._dirs_cam[band].copy()
            dirs[:, 0] += jitter[:, 0] / self.intrinsics.fx
            dirs[:, 1] += jitter[:, 1] / self.intrinsics.fy
            t_band, n_band = self._cast_all(geo.scenes, dirs)
            unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
            z = z.copy()
            z[band] = np.where(np.isfinite(t_band), t_band, np.nan)
            theta_band = self._incidence_rad(unit @ self.T_world_cam[:3, :3].T, n_band)
            # Keep the edges found before the jitter: a pixel that now sees the background has
            # z ≈ its "behind" depth, and draw_depth_noise mixes only towards a farther depth.
            terms = terms.with_pixels(band, self._terms_at(geo, band, z[band], theta_band))
            if bias is not None:
                bias = bias.copy()
                bias[band] = self._surface_bias_m(z[band], None if geo.multipath_m is None else geo.multipath_m[band])
        if self.effects.motion_artefacts and meshes_before is not None and _vertex_key(meshes_before) != self._last[0]:
            z = motion_smear(z, self._clean_depth(meshes_before), self.effects, rng)
        if self.noise.projector_baseline_m > 0:
            z = np.where(self._in_projector_shadow(z, geo.scenes), np.nan, z)
        if geo.stripe_strength is not None:
            stripes = interference_stripes_m(geo.stripe_strength, self.effects, rng).reshape(-1)
            bias = stripes if bias is None else bias + stripes
        return draw_depth_noise(z.reshape(h, w), terms, self.noise, rng, behind_edge_m=geo.behind_edge_m.reshape(h, w),
                                bias_m=bias, disparity_offset=self._corner_disparity)

    def render(self, meshes_world: list[trimesh.Trimesh], rng: np.random.Generator, *,
               meshes_before: list[trimesh.Trimesh] | None = None) -> np.ndarray:
        """Noisy depth (H, W) uint16 millimetres (0 = no reading) of static_world + meshes_world.

        meshes_world : the moving meshes of this frame (trimesh, world frame, metres).
        rng : numpy Generator for the noise (same seed, same image).
        meshes_before : the same meshes `effects.capture_span_s` earlier (motion artefacts);
            None = no motion artefacts.
        """
        return metres_to_mm(self._render_noisy(meshes_world, rng, meshes_before))

    def _surface_points_world(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices (M,) of the pixels that see something and their points (M, 3) world."""
        valid = np.flatnonzero(np.isfinite(z))
        R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        return valid, (self._dirs_cam[valid] * z[valid, None]) @ R.T + t

    def _occluded_from(self, source_world: np.ndarray, p_world: np.ndarray, scenes: list[_Scene]) -> np.ndarray:
        """(M,) bool: is the straight path from source_world (3,) to each point (M, 3) blocked?"""
        d = p_world - source_world
        rays = np.hstack([np.broadcast_to(source_world, d.shape), d]).astype(np.float32)
        # The ray reaches the point at parameter 1; a hit clearly before it is a shadow.
        tfar = 1.0 - 0.01 / np.maximum(np.linalg.norm(d, axis=1), 1e-6)
        blocked = np.zeros(len(p_world), dtype=bool)
        for s in scenes:
            blocked |= s.occluded(rays, tfar)
        return blocked

    def _in_projector_shadow(self, z: np.ndarray, scenes: list[_Scene]) -> np.ndarray:
        """(H·W,) bool: hit points the structured-light projector cannot see (v1 shadows)."""
        valid, p_world = self._surface_points_world(z)
        projector_world = self.T_world_cam[:3, 3] + self.T_world_cam[:3, 0] * self.noise.projector_baseline_m
        shadow = np.zeros(z.shape, dtype=bool)
        shadow[valid] = self._occluded_from(projector_world, p_world, scenes)
        return shadow

    def _lit_by_others(self, z: np.ndarray, normals_world: np.ndarray, scenes: list[_Scene]) -> np.ndarray:
        """(H·W,) float32: at each hit point, the irradiance from the other cameras' illuminators
        (at their optical centres) that reach it — inside their field of view and range,
        unoccluded — over this camera's own (`illumination_ratio`); 0 where none does.  Tested
        on every _LIT_STRIDE_PX-th pixel and spread to its block (interference is a soft effect)."""
        h, w = self.shape
        s = _LIT_STRIDE_PX
        grid = (np.arange(s // 2, h, s)[:, None] * w + np.arange(s // 2, w, s)[None, :]).reshape(-1)
        on_grid = np.full(h * w, np.nan, dtype=z.dtype)
        on_grid[grid] = z[grid]
        valid, p_world = self._surface_points_world(on_grid)
        ratio_points = np.zeros(len(valid), dtype=np.float64)
        intr = self.intrinsics
        for T_other in self.other_cameras:
            p = (p_world - T_other[:3, 3]) @ T_other[:3, :3]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = intr.fx * p[:, 0] / p[:, 2] + intr.cx
                v = intr.fy * p[:, 1] / p[:, 2] + intr.cy
            inside = np.flatnonzero((p[:, 2] > self.noise.z_min_m) & (p[:, 2] < self.noise.z_max_m) & (u >= 0)
                                    & (u <= intr.width - 1) & (v >= 0) & (v <= intr.height - 1))
            reached = inside[~self._occluded_from(T_other[:3, 3], p_world[inside], scenes)]
            ratio_points[reached] += illumination_ratio(p_world[reached], normals_world[valid[reached]],
                                                        self.T_world_cam[:3, 3], T_other[:3, 3])
        coarse = np.zeros(h * w, dtype=np.float32)
        coarse[valid] = ratio_points
        block = coarse.reshape(h, w)[s // 2::s, s // 2::s]
        ratio = np.repeat(np.repeat(block, s, axis=0), s, axis=1)[:h, :w]
        if ratio.shape != (h, w):
            ratio = np.pad(ratio, ((0, h - ratio.shape[0]), (0, w - ratio.shape[1])), mode="edge")
        return np.where(np.isfinite(z), ratio.reshape(-1), 0.0).astype(np.float32)


def studio_cameras(T_world_cam: dict[str, np.ndarray], model: str = "v2", *, rng: np.random.Generator | None = None,
                   effects: SensorEffects | None = None) -> dict[str, DepthCamera]:
    """The Kinects of one studio: {cam: DepthCamera} at T_world_cam (4, 4) each, every one lit
    by the others' illuminators (interference) and, with an rng, each its own device
    (`DeviceErrors.random`: residual lens distortion, depth bias); without one, ideal devices.
    effects : default `default_effects(model)`."""
    intr = kinect_intrinsics(model)
    effects = default_effects(model, intr) if effects is None else effects
    return {cam: DepthCamera(intr, T, model, effects=effects,
                             device=None if rng is None else DeviceErrors.random(effects, intr, rng),
                             other_cameras=[T_o for other, T_o in T_world_cam.items() if other != cam])
            for cam, T in T_world_cam.items()}


def render_pool(workers: int) -> ProcessPoolExecutor | None:
    """`workers` spawned processes to render depth streams in (`record_in_parallel`), to keep
    open across recordings — a session's board recording and trials share one, as a new
    process spends seconds importing open3d; None for workers ≤ 1 (render inline).  Use it in
    a `with` block (or call its shutdown())."""
    if workers <= 1:
        return None
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def record_in_parallel(jobs: dict[str, tuple[Callable[..., dict], tuple]], streams: dict[str, DepthStream],
                       workers: int, progress: Callable[[int], object] | None = None, *,
                       pool: ProcessPoolExecutor | None = None) -> dict[str, dict]:
    """Run `fn(*args)` of every job {cam: (fn, args)} — each writes one camera's stream and
    returns its clock truth (`record_stream`) — inline (no pool and workers ≤ 1, fn gets
    progress=), in `pool` (`render_pool`) or else in up to `workers` processes spawned for
    these jobs (fn and args picklable; progress counts the PNGs of `streams` on disk).
    Returns {cam: what fn returned}."""
    if pool is None and workers <= 1:
        return {cam: fn(*args, progress=progress) for cam, (fn, args) in jobs.items()}
    if pool is None:
        with render_pool(min(workers, len(jobs))) as own:
            return record_in_parallel(jobs, streams, workers, progress, pool=own)
    futures = {cam: pool.submit(fn, *args) for cam, (fn, args) in jobs.items()}
    done = 0
    while not all(f.done() for f in futures.values()):
        time.sleep(0.5)
        n = sum(len(list(st.depth_dir.glob("*.png"))) for st in streams.values() if st.depth_dir.is_dir())
        if progress is not None:
            progress(n - done)
        done = n
    return {cam: f.result() for cam, f in futures.items()}


def _vertex_key(meshes: list[trimesh.Trimesh]) -> bytes:
    """The bytes of every vertex of the meshes: equal keys, equal geometry."""
    return b"".join(np.ascontiguousarray(m.vertices, dtype=np.float64).tobytes() for m in meshes)


def _dilate(mask: np.ndarray) -> np.ndarray:
    """3×3 binary dilation (numpy: no image library needed for a boolean OR of 9 shifts)."""
    p = np.pad(mask, 1)
    h, w = mask.shape
    out = np.zeros_like(mask)
    for dv in range(3):
        for du in range(3):
            out |= p[dv:dv + h, du:du + w]
    return out


def record_stream(stream: DepthStream, camera: DepthCamera, clock: CameraClock,
                  scene_at: Callable[[float], list[trimesh.Trimesh]], duration_s: float,
                  rng: np.random.Generator, host_offset_s: float = 0.0,
                  progress: Callable[[int], object] | None = None, *,
                  fast_camera: DepthCamera | None = None, use_fast: Callable[[float], bool] | None = None) -> dict:
    """Render `scene_at(t_true_s)` at every frame of `clock` and write them to `stream`.

    scene_at : true time (s) → the moving meshes at that instant (world frame), e.g. the body.
    duration_s : true-time length of the recording (s), starting at true time 0.
    host_offset_s : base-station clock minus true time (s).
    progress : called with 1 after every frame (e.g. a tqdm bar's `update`).
    With the camera's motion artefacts on, each frame also gets the scene
    `effects.capture_span_s` earlier (`DepthCamera.render`'s meshes_before).
    fast_camera, use_fast : frames at the true times where use_fast(t) is True are rendered by
    fast_camera instead (the same device with cheaper effects: a board on the move, which
    calibration cannot use).
    Writes depth/NNNNNN.png (frame = device frame counter, gaps where frames were dropped) and
    frames.csv; returns the clock truth: {"clock": CameraClock fields, "host_offset_s",
    "n_frames", "n_dropped", "frame": [...], "t_true_s": [...]}.
    """
    sched = clock.schedule(duration_s, rng, host_offset_s=host_offset_s)
    # PNG encoding and the atomic write (its fsync) run on a writer thread while the next frame
    # renders; OpenCV and the file system release the GIL.
    with ThreadPoolExecutor(max_workers=1) as writer:
        pending: deque = deque()
        for frame, t_true, t_dev, t_host in zip(sched.frame, sched.t_true_s, sched.t_device_s, sched.t_host_s):
            cam = fast_camera if fast_camera is not None and use_fast(float(t_true)) else camera
            before = (scene_at(max(float(t_true) - cam.effects.capture_span_s, 0.0))
                      if cam.effects.motion_artefacts else None)
            depth_mm = cam.render(scene_at(float(t_true)), rng, meshes_before=before)
            pending.append(writer.submit(stream.write_frame, int(frame), depth_mm, float(t_dev), float(t_host)))
            while pending and (pending[0].done() or len(pending) > _WRITES_IN_FLIGHT):
                pending.popleft().result()
                if progress is not None:
                    progress(1)
        for written in pending:
            written.result()
            if progress is not None:
                progress(1)
    stream.close()
    return {"clock": clock.to_dict(), "host_offset_s": float(host_offset_s), "n_frames": int(len(sched.frame)),
            "n_dropped": sched.n_scheduled - int(len(sched.frame)), "frame": sched.frame.tolist(),
            "t_true_s": sched.t_true_s.tolist()}


def plane_mesh(plane: Plane, centre: np.ndarray, half_size_m: float = 10.0) -> trimesh.Trimesh:
    """A square (two triangles) of the plane (calibration.planes.Plane), centred on the
    projection of centre (3,) onto the plane, 2 × half_size_m on a side."""
    n = plane.normal
    c = np.asarray(centre, dtype=np.float64)
    c = c - plane.distance_m(c[None])[0] * n
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    verts = c + half_size_m * np.array([-a - b, a - b, a + b, -a + b])
    return trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False)


def _crop(depth: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    """depth with everything outside rows v0:v1, columns u0:u1 set to 0 (no reading)."""
    v0, v1, u0, u1 = rect
    out = np.zeros_like(depth)
    out[v0:v1, u0:u1] = depth[v0:v1, u0:u1]
    return out


def _rendered_plane_noise(intrinsics: CameraIntrinsics, model: str, plane_cam: Plane, centre_cam: np.ndarray,
                          rect: tuple[int, int, int, int], rng: np.random.Generator,
                          effects: SensorEffects | None) -> tuple[PlaneNoise, float]:
    """The plane rendered by a virtual Kinect and measured over rect; and the patch's share of
    pixels with no reading."""
    camera = DepthCamera(intrinsics, np.eye(4), model, static_world=[], effects=effects)
    depth_m = camera.render_m([plane_mesh(plane_cam, centre_cam)], rng)
    return measure_plane_noise(depth_to_points(_crop(depth_m, rect), intrinsics)[0]), _dropout(depth_m, rect)


def _dropout(depth: np.ndarray, rect: tuple[int, int, int, int]) -> float:
    v0, v1, u0, u1 = rect
    return float(np.mean(depth[v0:v1, u0:u1] == 0))


def _model_sigma_m(model: str, plane: PlaneNoise) -> float:
    """RMS of the model's σ_z over a measured patch's inlier depths and angles."""
    return float(np.sqrt(np.mean(axial_sigma_m(noise_model(model), plane.z_m, plane.theta_rad) ** 2)))


def simulated_plane_noise(model: str, z_m: float, tilt_rad: float, rng: np.random.Generator, *,
                          half_crop_px: tuple[int, int] = (40, 60), effects: SensorEffects | None = SensorEffects()
                          ) -> dict:
    """Render a plane through (0, 0, z_m) tilted by tilt_rad about the camera's x axis with a
    virtual Kinect `model` and measure its noise over the central (2·40) × (2·60) px patch.
    effects : the sensor effects (default none: the noise model alone; None = the model's
    defaults, `default_effects`).

    Returns {"sim_sigma_m", "model_sigma_m", "inlier_fraction"} (see `measure_plane_noise`).
    """
    intr = kinect_intrinsics(model)
    n = np.array([0.0, np.sin(tilt_rad), -np.cos(tilt_rad)])
    v, u = intr.height // 2, intr.width // 2
    rect = (v - half_crop_px[0], v + half_crop_px[0], u - half_crop_px[1], u + half_crop_px[1])
    pn, _ = _rendered_plane_noise(intr, model, oriented(n, -z_m * np.cos(tilt_rad)), np.array([0.0, 0.0, z_m]), rect,
                                  rng, effects)
    return {"sim_sigma_m": pn.sigma_m, "model_sigma_m": _model_sigma_m(model, pn), "inlier_fraction": pn.inlier_fraction}


def plane_realism(depth_mm: np.ndarray, intrinsics: CameraIntrinsics, rect: tuple[int, int, int, int], *,
                  model: str = "v1", rng: np.random.Generator, effects: SensorEffects | None = None) -> dict:
    """Compare depth noise on a planar patch of a real frame with the simulation and the model.

    depth_mm : (H, W) uint16 real depth (mm); intrinsics : its camera.
    rect : (v0, v1, u0, u1) pixel rows v0:v1 and columns u0:u1 that see one plane.
    The real patch is fitted (`measure_plane_noise`); the same plane is rendered by a virtual
    Kinect `model` with the same intrinsics (and `effects`, default the model's own) and
    measured over the same pixels.
    Returns {"real_sigma_m", "sim_sigma_m", "model_sigma_m" (RMS of the model's σ_z over the
    inliers' depths and angles), "real_dropout", "sim_dropout" (share of the rect's pixels with
    no reading), "z_median_m", "theta_median_deg", "n_points", "inlier_fraction"}.
    """
    v0, v1, u0, u1 = rect
    real = measure_plane_noise(depth_to_points(_crop(depth_mm, rect), intrinsics)[0])
    pixel = np.array([(u0 + u1) / 2.0, (v0 + v1) / 2.0])
    centre = np.array([(pixel[0] - intrinsics.cx) / intrinsics.fx, (pixel[1] - intrinsics.cy) / intrinsics.fy, 1.0])
    sim, sim_dropout = _rendered_plane_noise(intrinsics, model, real.plane_cam, centre * np.median(real.z_m), rect, rng,
                                             effects)
    return {"real_sigma_m": real.sigma_m, "sim_sigma_m": sim.sigma_m, "model_sigma_m": _model_sigma_m(model, real),
            "real_dropout": _dropout(depth_mm, rect), "sim_dropout": sim_dropout,
            "z_median_m": float(np.median(real.z_m)), "theta_median_deg": float(np.rad2deg(np.median(real.theta_rad))),
            "n_points": real.n_points, "inlier_fraction": real.inlier_fraction}
