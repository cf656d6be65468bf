"""Motion on the body model (gtcapture.body) as smooth functions of time: keyed poses with
oscillators (the procedural programs of gtcapture.sim.programs build them), and BVH motion.

Every motion starts with a held T-pose facing north (+z of the studio world, which the
simulator aligns with north: R_earth_world = R_EARTH_BODY_TPOSE).

A pose is the root (Hip) position in the world, metres, and the local rotation of every
joint of JOINT_NAMES (identity = the T-pose).  Motions are evaluated at any time: keyed poses
are joined by minimum-jerk slerps (Flash & Hogan, J. Neurosci. 5(7), 1985: reaching movements
follow s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, zero velocity and acceleration at both ends), periodic
movements are sums of sinusoids with minimum-jerk envelopes, and BVH motion is splined in time
(scipy RotationSpline / CubicSpline), so the IMU synthesis can sample and differentiate densely.

Joint rotations are built in each joint's local T-pose frame (x = subject's left, y = up,
z = forward).  For the left arm (bone along +x), Rz(e) raises it by elevation e and Ry(a)
turns it horizontally (a = −90° points it forward); the right side is the mirror image through
the sagittal plane, i.e. rotation vector (x, y, z) → (x, −y, −z).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from gtcapture.body import JOINT_NAMES, BodyDimensions, tpose_offsets
from gtcapture.errors import InputError

TPOSE_HOLD_S = 3.0  # held calibration pose at the start (paper Fig. 8: ~700 frames ≈ 23 s was theirs; 3 s suffices)
_J = len(JOINT_NAMES)
_IDX = {name: i for i, name in enumerate(JOINT_NAMES)}


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ clipped to [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def mirror_rotvec(rv: np.ndarray) -> np.ndarray:
    """Mirror rotation vector(s) (…, 3) through the body's sagittal plane (x → −x)."""
    return np.asarray(rv, float) * np.array([1.0, -1.0, -1.0])


def arm_rotvec(elevation_deg: float, azimuth_deg: float, twist_deg: float = 0.0) -> np.ndarray:
    """Local rotation vector of a LEFT limb bone that points along +x at the T-pose:
    R = Ry(azimuth) · Rz(elevation) · Rx(twist) (elevation up, azimuth −90° = forward)."""
    r = (Rotation.from_euler("y", azimuth_deg, degrees=True) * Rotation.from_euler("z", elevation_deg, degrees=True)
         * Rotation.from_euler("x", twist_deg, degrees=True))
    return r.as_rotvec()


def aim_rotvec(direction: np.ndarray, parent_rotvec: np.ndarray | None = None) -> np.ndarray:
    """Local rotation vector that turns a bone along +x (LEFT limb) to point along `direction`
    (world T-pose axes) by the shortest arc, given the parent's own local rotation (rotvec)."""
    v = np.asarray(direction, float) / np.linalg.norm(direction)
    if parent_rotvec is not None:
        v = Rotation.from_rotvec(parent_rotvec).inv().apply(v)
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(x, v)
    s = np.linalg.norm(axis)
    return axis / s * np.arctan2(s, np.dot(x, v)) if s > 1e-12 else np.zeros(3)


# The elbow (humero-ulnar joint) is a hinge: flexion 0–150°; the arm's other turns are the
# shoulder's, among them the humerus's rotation about its own axis, internal 70° / external 90°
# (AAOS normal values as tabulated in Norkin & White, Measurement of Joint Motion, 4th ed., 2009).
ELBOW_FLEXION_MAX_DEG = 150.0
# Below this flexion the forearm's plane hardly shows, and a plane aimed at it would turn the
# humerus by an arbitrary angle (a keyed pose's jitter would swing it about): the humerus stays.
NEARLY_STRAIGHT_DEG = 20.0


def elbow_plane_twist(forearm_rotvec: np.ndarray) -> float:
    """The rotation ψ (rad) of a LEFT humerus about its own axis (+x) that turns the elbow's
    flexion plane onto the forearm direction of the ball-joint rotation forearm_rotvec (3,)
    (forearm in the upper arm's frame): Rx(ψ)·Ry(−φ)·x = (cos φ, −sin φ sin ψ, sin φ cos ψ).
    0 for a forearm within NEARLY_STRAIGHT_DEG of straight."""
    f = Rotation.from_rotvec(forearm_rotvec).apply([1.0, 0.0, 0.0])
    if np.degrees(np.arccos(np.clip(f[0], -1.0, 1.0))) < NEARLY_STRAIGHT_DEG:
        return 0.0
    return float(np.arctan2(-f[1], f[2]))


def hinged_elbow(upper_rotvec: np.ndarray, forearm_rotvec: np.ndarray, *, twist_rad: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A LEFT arm's pose (local rotation vectors of the upper arm and of the forearm in the
    upper arm's frame, bones along +x at the T-pose) made anatomical: the forearm reached by
    elbow flexion about the upper arm's −y (it swings forward at the T-pose) after a rotation of
    the humerus about its own axis by twist_rad (default `elbow_plane_twist`, which turns the
    flexion plane onto the forearm) — not by a ball-joint turn at the elbow.  The flexion is the
    one nearest the given forearm direction in that plane, within 0…ELBOW_FLEXION_MAX_DEG, so
    the forearm points where the ball joint put it unless it was nearly straight or over-bent.
    Returns (upper_rotvec', forearm_rotvec') (3,), (3,)."""
    twist = elbow_plane_twist(forearm_rotvec) if twist_rad is None else float(twist_rad)
    f = Rotation.from_rotvec(forearm_rotvec).apply([1.0, 0.0, 0.0])
    flexion = np.clip(np.arctan2(-f[1] * np.sin(twist) + f[2] * np.cos(twist), f[0]),
                      0.0, np.radians(ELBOW_FLEXION_MAX_DEG))
    upper = Rotation.from_rotvec(upper_rotvec) * Rotation.from_rotvec([twist, 0.0, 0.0])
    return upper.as_rotvec(), np.array([0.0, -float(flexion), 0.0])


@dataclass
class Oscillator:
    """A periodic joint rotation: angle(t) = env(t) · (offset + Σ_h amp_h sin(h·2πf(t−t_on) + phase_h))
    about a fixed local axis, with env a minimum-jerk ramp up over [t_on, t_on+ramp] and down over
    [t_off−ramp, t_off].  Angles in radians."""

    joint: str
    axis: np.ndarray
    freq_hz: float
    t_on: float
    t_off: float
    amps_rad: tuple[float, ...]
    phases_rad: tuple[float, ...]
    offset_rad: float = 0.0
    ramp_s: float = 0.8

    def envelope(self, t: np.ndarray) -> np.ndarray:
        return min_jerk((t - self.t_on) / self.ramp_s) * min_jerk((self.t_off - t) / self.ramp_s)

    def angle(self, t: np.ndarray) -> np.ndarray:
        w = 2.0 * np.pi * self.freq_hz * (t - self.t_on)
        a = np.full_like(t, self.offset_rad)
        for h, (amp, ph) in enumerate(zip(self.amps_rad, self.phases_rad), start=1):
            a = a + amp * np.sin(h * w + ph)
        return self.envelope(t) * a


class Motion(Protocol):
    """A body-model motion, evaluable at any time (ProceduralMotion, SplineMotion).

    duration_s : float, s.  dims : BodyDimensions of the subject.
    pose(t_s (N,)) → (root_position_m (N, 3) world metres, R_local (N, J, 3, 3) in JOINT_NAMES order).
    """

    duration_s: float
    dims: BodyDimensions
    name: str

    def pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class ProceduralMotion:
    """Keyed poses joined by minimum-jerk slerps, times oscillators, and a root path.

    key_t_s : (K,) strictly increasing key times, s.  key_rotvec : (K, J, 3) local rotation vectors.
    key_root_m : (K, 3) root positions at the keys (minimum-jerk between keys).
    root_progress : optional spline t → (3,) root displacement added to the keyed root, metres
        (walking progression and pelvis bob).
    """

    name: str
    dims: BodyDimensions
    key_t_s: np.ndarray
    key_rotvec: np.ndarray
    key_root_m: np.ndarray
    oscillators: list[Oscillator] = field(default_factory=list)
    root_progress: CubicSpline | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.duration_s = float(self.key_t_s[-1])
        rots = Rotation.from_rotvec(self.key_rotvec.reshape(-1, 3)).as_matrix().reshape(-1, _J, 3, 3)
        self._key_R = rots
        # relative rotation of each interval, as a rotation vector in the start key's frame
        rel = np.swapaxes(rots[:-1], -1, -2) @ rots[1:]
        self._rel_rv = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(-1, _J, 3)

    def pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t_s, float), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self.key_t_s, t, side="right") - 1, 0, len(self.key_t_s) - 2)
        tau = (t - self.key_t_s[k]) / (self.key_t_s[k + 1] - self.key_t_s[k])
        s = min_jerk(tau)
        step = Rotation.from_rotvec((s[:, None, None] * self._rel_rv[k]).reshape(-1, 3)).as_matrix()
        R = self._key_R[k] @ step.reshape(-1, _J, 3, 3)
        for osc in self.oscillators:
            Ro = Rotation.from_rotvec(osc.angle(t)[:, None] * osc.axis).as_matrix()
            j = _IDX[osc.joint]
            R[:, j] = R[:, j] @ Ro
        root = self.key_root_m[k] + s[:, None] * (self.key_root_m[k + 1] - self.key_root_m[k])
        if self.root_progress is not None:
            root = root + self.root_progress(t)
        return root, R


@dataclass
class SplineMotion:
    """Motion given as frames (e.g. a retargeted BVH), splined in time: CubicSpline for the root,
    RotationSpline per joint.  t_s (F,), root_position_m (F, 3), R_local (F, J, 3, 3)."""

    name: str
    dims: BodyDimensions
    t_s: np.ndarray
    root_position_m: np.ndarray
    R_local: np.ndarray

    def __post_init__(self):
        if len(self.t_s) < 4:
            raise InputError(f"motion needs at least 4 frames to spline, got {len(self.t_s)}")
        self.duration_s = float(self.t_s[-1] - self.t_s[0])
        t = self.t_s - self.t_s[0]
        self._root = CubicSpline(t, self.root_position_m, axis=0)
        self._rot = [RotationSpline(t, Rotation.from_matrix(self.R_local[:, j])) for j in range(_J)]

    def pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t_s, float), 0.0, self.duration_s)
        R = np.stack([sp(t).as_matrix() for sp in self._rot], axis=1)
        return self._root(t), R


BVH_LEAD_IN_S = 1.5  # min-jerk blend from the held T-pose into the file's first frame


def bvh_motion(path: str | Path, *, dims: BodyDimensions | None = None, seconds: float | None = None,
               speed: float = 1.0, calibration_pose: bool = True, joint_map=None) -> SplineMotion:
    """A BVH file retargeted onto the body model (gtcapture.retarget) and splined in time.

    speed : plays the file `speed` times faster; seconds : keeps the first `seconds` of the result.
    calibration_pose : as in the studio, the subject first holds the T-pose facing north for
    TPOSE_HOLD_S, then blends (min-jerk, BVH_LEAD_IN_S) into the file's first frame; the file's
    motion is turned about the vertical so that it starts facing north (+z) too, and moved
    along the floor so that its horizontal path (the root's x, z range over the kept seconds)
    is centred on the capture volume (the world origin): a clip recorded anywhere is performed
    in view of the studio's cameras.  False keeps the file as it is (start pose, heading and
    place).  joint_map : as gtcapture.retarget.retarget_to_body
    (default: matched by role).
    """
    if not 0.2 <= speed <= 3.0:
        raise InputError(f"speed factor must be within 0.2–3, got {speed}")
    if calibration_pose and seconds is not None and seconds <= TPOSE_HOLD_S:
        raise InputError(f"seconds must exceed the {TPOSE_HOLD_S} s T-pose hold, got {seconds}")
    from gtcapture.bvh_parse import read_bvh
    from gtcapture.retarget import retarget_to_body

    res = retarget_to_body(read_bvh(path), dims=dims, joint_map=joint_map)
    dt = res.frame_time_s / speed
    root, R = res.root_position_m, res.R_local
    if calibration_pose:
        root, R = _with_calibration_pose(root, R, res.dims, round(TPOSE_HOLD_S / dt), round(BVH_LEAD_IN_S / dt))
    t = np.arange(len(root)) * dt
    if seconds is not None:
        keep = t <= seconds + 1e-9
        t, root, R = t[keep], root[keep], R[keep]
    if calibration_pose:
        middle = 0.5 * (root.min(axis=0) + root.max(axis=0))
        root = root - [middle[0], 0.0, middle[2]]
    return SplineMotion(Path(path).stem, res.dims, t, root, R)


def _with_calibration_pose(root_m: np.ndarray, R_local: np.ndarray, dims: BodyDimensions, n_hold: int,
                           n_blend: int) -> tuple[np.ndarray, np.ndarray]:
    """Turn the motion (F frames) to face +z at its start and prepend n_hold T-pose frames and
    n_blend min-jerk frames into its first frame.  Returns root (F', 3) m, R_local (F', J, 3, 3)."""
    root_rot = Rotation.from_matrix(R_local[:, 0])
    forward = root_rot[0].apply([0.0, 0.0, 1.0])
    heading = Rotation.from_euler("y", -np.arctan2(forward[0], forward[2]))  # yaw that brings forward to +z
    pivot = root_m[0] * [1.0, 0.0, 1.0]
    root_m = heading.apply(root_m - pivot) + pivot
    R_local = R_local.copy()
    R_local[:, 0] = (heading * root_rot).as_matrix()
    tpose_root = np.array([root_m[0, 0], tpose_offsets(dims)[0][0, 1], root_m[0, 2]])
    s = min_jerk(np.arange(1, n_blend + 1) / (n_blend + 1))
    rotvec0 = Rotation.from_matrix(R_local[0]).as_rotvec()  # (J, 3): geodesic from the T-pose
    blend_R = Rotation.from_rotvec((s[:, None, None] * rotvec0[None]).reshape(-1, 3)).as_matrix()
    blend_root = tpose_root + s[:, None] * (root_m[0] - tpose_root)
    hold_R = np.broadcast_to(np.eye(3), (n_hold, _J, 3, 3))
    return (np.concatenate([np.repeat(tpose_root[None], n_hold, axis=0), blend_root, root_m]),
            np.concatenate([hold_R, blend_R.reshape(n_blend, _J, 3, 3), R_local]))
