"""Synthetic inputs and small checks shared by several test modules (not a test module itself)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import emulator
from fusion.garment import load_garment
from fusion.samples import GarmentSamples
from fusion.tpose import TposeWindow
from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world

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


# -- a rendered person: the simulator's body surface seen by two virtual Kinect v2 ---------------
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}
BODY_DIMS = BodyDimensions(1.72)
BODY_ROOT_M = np.array([0.1, 0.0, -0.05])  # where the subject stands (the hip is above it)


def arm_lowering_poses(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n poses of BODY_DIMS: the T-pose, then both upper arms lowering and the left elbow
    bending (a hinge flexion).  Returns root_m (n, 3) and R_local (n, J, 3, 3)."""
    from gtcapture.sim.motion import arm_rotvec, mirror_rotvec

    R_local = np.broadcast_to(np.eye(3), (n, len(JOINT_NAMES), 3, 3)).copy()
    root = np.tile(BODY_ROOT_M + [0.0, BODY_DIMS.length_m("hip_height"), 0.0], (n, 1))
    for k in range(1, n):
        s = k / (n - 1)
        left = arm_rotvec(-35.0 * s, -20.0 * s)
        R_local[k, JOINT_INDEX["LShoulder"]] = Rotation.from_rotvec(left).as_matrix()
        R_local[k, JOINT_INDEX["RShoulder"]] = Rotation.from_rotvec(mirror_rotvec(left)).as_matrix()
        R_local[k, JOINT_INDEX["LForearm"]] = Rotation.from_euler("y", -40.0 * s, degrees=True).as_matrix()
    return root, R_local


def guard_poses(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n poses of BODY_DIMS standing in a guard stance (upper arms down and forward, elbows
    flexed 95° / 110°, the fists before the chest), the fists drifting by a few cm.  Returns
    root_m (n, 3) and R_local (n, J, 3, 3)."""
    from gtcapture.sim.motion import arm_rotvec, mirror_rotvec

    R_local = np.broadcast_to(np.eye(3), (n, len(JOINT_NAMES), 3, 3)).copy()
    root = np.tile(BODY_ROOT_M + [0.0, BODY_DIMS.length_m("hip_height"), 0.0], (n, 1))
    for k in range(n):
        left = arm_rotvec(-60.0 + 2.0 * k, -25.0)
        R_local[k, JOINT_INDEX["LShoulder"]] = Rotation.from_rotvec(left).as_matrix()
        R_local[k, JOINT_INDEX["RShoulder"]] = Rotation.from_rotvec(mirror_rotvec(arm_rotvec(-65.0, -20.0))).as_matrix()
        R_local[k, JOINT_INDEX["LForearm"]] = Rotation.from_euler("y", -95.0, degrees=True).as_matrix()
        R_local[k, JOINT_INDEX["RForearm"]] = Rotation.from_euler("y", 110.0 - 2.0 * k, degrees=True).as_matrix()
    return root, R_local


def render_person(n: int = 6, seed: int = 3, poses=arm_lowering_poses):
    """`poses(n)` (default arm_lowering_poses) rendered by two Kinect v2 in the studio: cameras
    {cam: DepthCamera}, empty {cam: (3, H, W)} empty-room frames, depth [{cam: (H, W)}] × n, and
    the true joint positions p (n, J, 3) m."""
    from gtcapture.sim.body_surface import BodySurface
    from gtcapture.sim.kinect import DepthCamera, kinect_intrinsics, place_cameras

    intr = kinect_intrinsics("v2")
    cameras = {c: DepthCamera(intr, T, "v2") for c, T in place_cameras(2).items()}
    rng = np.random.default_rng(seed)
    empty = {c: np.stack([cam.render([], rng) for _ in range(3)]) for c, cam in cameras.items()}
    surface = BodySurface.build(BODY_DIMS)
    root, R_local = poses(n)
    p, R = body_pose_world(BODY_DIMS, root, R_local)
    depth = [{c: cam.render([surface.posed(p[k], R[k])], rng) for c, cam in cameras.items()} for k in range(n)]
    return cameras, empty, depth, p


def person_segmenter(cameras, empty):
    """A PersonSegmenter of `render_person`'s cameras with their empty-room backgrounds."""
    from calibration.background import background_from_frames
    from gtcapture.fit.person import PersonSegmenter
    from gtcapture.layout import DepthStream

    streams = {c: DepthStream(f"/nonexistent/{c}", cam.intrinsics) for c, cam in cameras.items()}
    backgrounds = {c: background_from_frames(empty[c], cam.intrinsics, "empty-room") for c, cam in cameras.items()}
    return PersonSegmenter(streams, backgrounds, {c: cam.T_world_cam for c, cam in cameras.items()})


def depth_trial(tmp_path, rendered, repeat: int = 4, frames_of: dict[str, int] | None = None):
    """A session on disk: calibration, empty-room background and one trial "t1" of the rendered
    poses (`render_person`, each held for `repeat` frames at 30 Hz); frames_of {cam: n} writes
    only the first n frames of that camera (a stream cut short).  Returns the Trial."""
    from gtcapture import atomic
    from gtcapture.layout import Session, extrinsics_to_json

    cameras, empty, depth, _ = rendered
    session = Session.create(tmp_path / "s", {c: cam.intrinsics for c, cam in cameras.items()})
    atomic.write_json(session.calibration_path, {"cameras": extrinsics_to_json({c: cam.T_world_cam
                                                                               for c, cam in cameras.items()})})
    for c in cameras:
        bg = session.background(c)
        for i, img in enumerate(empty[c]):
            bg.write_frame(i, img, i / 30, 100 + i / 30)
        bg.close()
    trial = session.create_trial("t1")
    for c in cameras:
        stream = trial.kinect(c)
        for i in range((frames_of or {}).get(c, len(depth) * repeat)):
            stream.write_frame(i, depth[i // repeat][c], i / 30, 200 + i / 30)
        stream.close()
    return trial
