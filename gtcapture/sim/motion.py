"""Procedural motion programs for the paper's five motion types, and BVH motion, as smooth
functions of time on the body model (gtcapture.body).

Each program starts with a held T-pose facing north (+z of the studio world, which the
simulator aligns with north: R_earth_world = R_EARTH_BODY_TPOSE), then performs 2–6
repetitions of its motion (Xiao & Zarar, Sec. III-B, Table II), then returns to the T-pose.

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

from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world, tpose_offsets
from gtcapture.errors import InputError

MOTION_TYPES: tuple[str, ...] = ("upper-arms", "lower-arms", "arm-swing", "boxing", "walking")
TPOSE_HOLD_S = 3.0  # held calibration pose at the start (paper Fig. 8: ~700 frames ≈ 23 s was theirs; 3 s suffices)
END_HOLD_S = 1.5
_J = len(JOINT_NAMES)
_IDX = {name: i for i, name in enumerate(JOINT_NAMES)}
_DEG = np.pi / 180.0


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ clipped to [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def mirror_rotvec(rv: np.ndarray) -> np.ndarray:
    """Mirror rotation vector(s) (…, 3) through the body's sagittal plane (x → −x)."""
    return np.asarray(rv, float) * np.array([1.0, -1.0, -1.0])


def _rv(axis: str, angle_deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, angle_deg, degrees=True).as_rotvec()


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


def _sym(pose: dict[str, np.ndarray], left: str, rv: np.ndarray, right_rv: np.ndarray | None = None) -> None:
    """Set the left joint and its mirrored right twin ("L…" → "R…")."""
    pose[left] = np.asarray(rv, float)
    pose["R" + left[1:]] = mirror_rotvec(rv if right_rv is None else right_rv)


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


# ----------------------------------------------------------------------------- programs
class _Timeline:
    """Collects keyed poses: move(dur, pose) eases from the previous key to `pose`, hold(dur) stays."""

    def __init__(self, base: np.ndarray, root0: np.ndarray):
        self.base = base  # (J, 3) rest rotation vectors (the subject's own T-pose)
        self.t = [0.0]
        self.rv = [base.copy()]
        self.root = [root0.copy()]

    @property
    def now(self) -> float:
        return self.t[-1]

    def move(self, dur: float, pose: dict[str, np.ndarray] | None = None, root: np.ndarray | None = None) -> None:
        rv = self.base.copy()
        for name, v in (pose or {}).items():
            rv[_IDX[name]] = (Rotation.from_rotvec(v) * Rotation.from_rotvec(self.base[_IDX[name]])).as_rotvec()
        self.t.append(self.t[-1] + dur)
        self.rv.append(rv)
        self.root.append(self.root[-1].copy() if root is None else np.asarray(root, float))

    def hold(self, dur: float) -> None:
        self.t.append(self.t[-1] + dur)
        self.rv.append(self.rv[-1].copy())
        self.root.append(self.root[-1].copy())

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.t), np.array(self.rv), np.array(self.root)


def _arms(elev_l: float, az_l: float, elev_r: float | None = None, az_r: float | None = None,
          fore_l: tuple[float, float] = (0.0, 0.0), fore_r: tuple[float, float] | None = None) -> dict:
    pose: dict[str, np.ndarray] = {}
    _sym(pose, "LShoulder", arm_rotvec(elev_l, az_l),
         arm_rotvec(elev_l if elev_r is None else elev_r, az_l if az_r is None else az_r))
    fr = fore_l if fore_r is None else fore_r
    _sym(pose, "LForearm", arm_rotvec(*fore_l), arm_rotvec(*fr))
    return pose


def _upper_arms(tl: _Timeline, reps: int, speed: float, rng: np.random.Generator) -> None:
    # extremities of the straight arm: (elevation, azimuth) deg, left and right mirrored
    extremities = [(0.0, -90.0), (85.0, -20.0), (0.0, 0.0), (-75.0, 0.0), (-10.0, 35.0), (45.0, -45.0), (0.0, 0.0)]
    for _ in range(reps):
        for e, a in extremities:
            je, ja = rng.normal(0.0, 4.0, 2)
            tl.move(1.3 / speed, _arms(e + je, a + ja))
            tl.hold(0.4 / speed)


def _lower_arms(tl: _Timeline, reps: int, speed: float, rng: np.random.Generator) -> None:
    # upper arm held in the T-pose, forearm to: forward, up, forward-inward, down-forward, straight
    forearm = [(0.0, -90.0), (90.0, 0.0), (0.0, -125.0), (-60.0, -40.0), (60.0, -60.0), (0.0, 0.0)]
    for _ in range(reps):
        for e, a in forearm:
            je, ja = rng.normal(0.0, 4.0, 2)
            tl.move(1.0 / speed, _arms(0.0, 0.0, fore_l=(e + je, a + ja)))
            tl.hold(0.35 / speed)


def _arm_swing(tl: _Timeline, reps: int, speed: float, rng: np.random.Generator) -> list[Oscillator]:
    oscs = []
    down = _arms(-80.0, 0.0, fore_l=(0.0, -10.0))
    for _ in range(reps):
        tl.move(1.2 / speed, down)
        n_cycles = 4
        f = 0.65 * speed
        dur = n_cycles / f
        t_on = tl.now
        amp = (50.0 + rng.normal(0.0, 5.0)) * _DEG
        for side in ("L", "R"):
            # both arms together about the left axis x: −θ swings a hanging arm forward
            # (Rx(θ)·(−y) = (0, −cos θ, −sin θ)); the elbow bends a little with the swing
            elbow_axis = np.array([0.0, 1.0, 0.0]) if side == "L" else mirror_rotvec([0.0, 1.0, 0.0])
            oscs.append(Oscillator(f"{side}Shoulder", np.array([1.0, 0.0, 0.0]), f, t_on, t_on + dur,
                                   (amp,), (0.0,), offset_rad=-10.0 * _DEG, ramp_s=0.6 / speed))
            oscs.append(Oscillator(f"{side}Forearm", elbow_axis, f, t_on, t_on + dur, (8.0 * _DEG,), (0.5,),
                                   offset_rad=-12.0 * _DEG, ramp_s=0.6 / speed))
        tl.hold(dur)
        tl.move(1.2 / speed, {})
        tl.hold(0.5 / speed)
    return oscs


def _boxing(tl: _Timeline, reps: int, speed: float, rng: np.random.Generator) -> None:
    """Guard (upper arms down-forward, forearms up so the fists are in front of the chin),
    alternating straight punches with a torso twist, knees slightly bent."""
    def arm(upper_dir, fore_dir):
        up = aim_rotvec(upper_dir)
        return up, aim_rotvec(fore_dir, up)

    guard_up, guard_fore = arm([0.35, -0.75, 0.55], [-0.45, 0.75, 0.5])
    guard: dict[str, np.ndarray] = {}
    _sym(guard, "LShoulder", guard_up)
    _sym(guard, "LForearm", guard_fore)
    for leg in ("LThigh", "RThigh"):
        guard[leg] = _rv("x", -12.0)
    for shin in ("LShin", "RShin"):
        guard[shin] = _rv("x", 20.0)
    tl.move(1.2 / speed, guard)
    tl.hold(0.5 / speed)
    for _ in range(reps):
        for _punch in range(4):
            for side in ("L", "R"):
                p = dict(guard)
                twist = 20.0 if side == "L" else -20.0
                p["MiddleSpine"] = _rv("y", -twist + rng.normal(0.0, 3.0))
                up, fore = arm([-0.1 + rng.normal(0.0, 0.1), 0.15 + rng.normal(0.0, 0.1), 1.0], [-0.1, 0.15, 1.0])
                if side == "L":
                    p["LShoulder"], p["LForearm"] = up, fore
                else:
                    p["RShoulder"], p["RForearm"] = mirror_rotvec(up), mirror_rotvec(fore)
                tl.move(0.3 / speed, p)
                tl.move(0.4 / speed, guard)
            tl.hold(0.4 / speed)
    tl.move(1.2 / speed, {})


def _walking(tl: _Timeline, reps: int, speed: float, rng: np.random.Generator,
             dims: BodyDimensions) -> tuple[list[Oscillator], list[tuple[float, float, float, float]]]:
    """Gait from sagittal joint-angle curves shaped after Winter's normal-cadence averages
    (Biomechanics and Motor Control of Human Movement, Ch. 4): hip +30°/−10°, knee up to ≈60°
    in swing, ankle ±10°.  One repetition walks two strides forward, turns round, walks back and
    turns again.  Returns the oscillators and the walking bouts (t_start, t_end, heading_rad,
    speed_mps) for the root progression."""
    oscs: list[Oscillator] = []
    bouts = []
    f = 0.9 * speed  # strides per second
    stride_m = 0.75 * dims.height_m * min(1.0, 0.8 + 0.2 * speed)  # ≈ 1.3 m at 1.75 m height
    arms_down = _arms(-80.0, 0.0, fore_l=(0.0, -15.0))
    tl.move(1.2 / speed, arms_down)
    heading = 0.0
    X = np.array([1.0, 0.0, 0.0])
    Y = np.array([0.0, 1.0, 0.0])
    ramp = 0.6 / speed
    for _ in range(2 * reps):
        dur = 2.0 / f
        t_on = tl.now
        bouts.append((t_on, t_on + dur, heading, stride_m * f))
        for side, ph in (("L", 0.0), ("R", np.pi)):
            # hip: flexion is −x (thigh forward); knee: flexion +x; ankle: dorsiflexion −x
            oscs.append(Oscillator(f"{side}Thigh", X, f, t_on, t_on + dur, (-20.0 * _DEG,), (ph + np.pi / 2,),
                                   offset_rad=-10.0 * _DEG, ramp_s=ramp))
            oscs.append(Oscillator(f"{side}Shin", X, f, t_on, t_on + dur, (24.0 * _DEG, 8.0 * _DEG),
                                   (ph - 2.2, ph + 0.8), offset_rad=26.0 * _DEG, ramp_s=ramp))
            oscs.append(Oscillator(f"{side}Foot", X, f, t_on, t_on + dur, (10.0 * _DEG,), (ph - 0.5,), ramp_s=ramp))
            # arms swing opposite to the same-side leg, ±18°
            oscs.append(Oscillator(f"{side}Shoulder", X, f, t_on, t_on + dur, (18.0 * _DEG,), (ph + np.pi / 2,),
                                   ramp_s=ramp))
        oscs.append(Oscillator("MiddleSpine", Y, f, t_on, t_on + dur, (6.0 * _DEG,), (np.pi / 2,), ramp_s=ramp))
        oscs.append(Oscillator("Hip", Y, f, t_on, t_on + dur, (-5.0 * _DEG,), (np.pi / 2,), ramp_s=ramp))
        tl.hold(dur)
        # turn round on the spot: the base pose carries the hip's heading from here on
        heading += np.pi
        turn = dict(arms_down)
        turn["Hip"] = _rv("y", 180.0 + rng.normal(0.0, 3.0))
        tl.move(2.0 / speed, turn)
        tl.base = tl.base.copy()
        tl.base[_IDX["Hip"]] = Rotation.from_euler("y", heading).as_rotvec()
    return oscs, bouts


def _progress_spline(motion: ProceduralMotion, bouts, rate_hz: float = 200.0) -> CubicSpline:
    """Root displacement (M, 3) of walking: the bouts' forward velocity (minimum-jerk ramps)
    integrated on a dense grid, plus the vertical shift that keeps the lower foot on the floor
    (which makes the pelvis bob); sampled at rate_hz and splined for derivatives."""
    t = np.arange(0.0, motion.duration_s + 1.0 / rate_hz, 1.0 / rate_hz)
    v = np.zeros((len(t), 3))
    for t0, t1, heading, speed_mps in bouts:
        ramp = min(0.7, 0.25 * (t1 - t0))
        env = min_jerk((t - t0) / ramp) * min_jerk((t1 - t) / ramp)
        v += speed_mps * env[:, None] * np.array([np.sin(heading), 0.0, np.cos(heading)])
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) / rate_hz, axis=0)])
    root, R = motion.pose(t)
    joints, _ = body_pose_world(motion.dims, root, R)
    feet = [_IDX[n] for n in ("LFoot", "LToe", "RFoot", "RToe")]
    lowest = joints[:, feet, 1].min(axis=1)
    p[:, 1] = lowest[0] - lowest
    return CubicSpline(t, p, axis=0)


def procedural_motion(kind: str, *, dims: BodyDimensions = BodyDimensions(), repetitions: int | None = None,
                      speed: float = 1.0, seconds: float | None = None, rng: np.random.Generator | None = None,
                      tpose_error_deg: float = 3.0, start_world_m: tuple[float, float] = (0.0, 0.0)) -> ProceduralMotion:
    """Build one of MOTION_TYPES.

    repetitions : 2–6 in the paper; None → as many as fit in `seconds` (at least 1), or 3.
    speed : speed factor (1 = natural pace); move durations scale by 1/speed, frequencies by speed.
    seconds : trial length, s; the motion is cut there, or the end pose is held up to it.
    tpose_error_deg : σ of the subject's T-pose imperfection per joint (the calibration pose is
        never perfect; paper Sec. IV-A, Fig. 8).
    start_world_m : (x, z) of the root over the floor at the start, metres.
    """
    if kind not in MOTION_TYPES:
        raise InputError(f"unknown motion {kind!r}; choose one of {list(MOTION_TYPES)} or a .bvh file")
    if not 0.2 <= speed <= 3.0:
        raise InputError(f"speed factor must be within 0.2–3, got {speed}")
    if repetitions is not None and repetitions < 1:
        raise InputError(f"repetitions must be ≥ 1, got {repetitions}")
    if seconds is not None and seconds <= TPOSE_HOLD_S:
        raise InputError(f"seconds must exceed the {TPOSE_HOLD_S} s T-pose hold, got {seconds}")
    rng = np.random.default_rng(0) if rng is None else rng
    if repetitions is None and seconds is not None:
        one = procedural_motion(kind, dims=dims, repetitions=1, speed=speed, rng=np.random.default_rng(0),
                                tpose_error_deg=0.0)
        two = procedural_motion(kind, dims=dims, repetitions=2, speed=speed, rng=np.random.default_rng(0),
                                tpose_error_deg=0.0)
        per_rep = two.duration_s - one.duration_s
        repetitions = max(1, 1 + int((seconds - one.duration_s) // per_rep))
    reps = 3 if repetitions is None else int(repetitions)
    offsets, _ = tpose_offsets(dims)
    base = np.zeros((_J, 3))
    for name in ("LowerSpine", "MiddleSpine", "Chest", "Neck", "Head", "LClavicle", "RClavicle", "LShoulder",
                 "RShoulder", "LForearm", "RForearm", "LHand", "RHand", "LThigh", "RThigh", "LShin", "RShin",
                 "LFoot", "RFoot"):
        base[_IDX[name]] = rng.normal(0.0, tpose_error_deg * _DEG, 3)
    root0 = np.array([start_world_m[0], offsets[0, 1], start_world_m[1]])
    tl = _Timeline(base, root0)
    tl.hold(TPOSE_HOLD_S)
    oscs: list[Oscillator] = []
    bouts = []
    if kind == "upper-arms":
        _upper_arms(tl, reps, speed, rng)
    elif kind == "lower-arms":
        _lower_arms(tl, reps, speed, rng)
    elif kind == "arm-swing":
        oscs = _arm_swing(tl, reps, speed, rng)
    elif kind == "boxing":
        _boxing(tl, reps, speed, rng)
    else:
        oscs, bouts = _walking(tl, reps, speed, rng, dims)
    tl.move(1.2 / speed, {})
    tl.hold(END_HOLD_S)
    if seconds is not None:
        if tl.now > seconds:
            _cut(tl, seconds)
        else:
            tl.hold(seconds - tl.now)
    key_t, key_rv, key_root = tl.arrays()
    motion = ProceduralMotion(kind, dims, key_t, key_rv, key_root, oscs, None,
                              meta={"repetitions": reps, "speed": speed})
    if bouts:
        motion.root_progress = _progress_spline(motion, bouts)
    return motion


def _cut(tl: _Timeline, seconds: float) -> None:
    """Drop keys after `seconds`; a move still unfinished at `seconds` is dropped and the last
    kept key is held up to `seconds`; the motion ends at `seconds` (an oscillator still running stops there)."""
    t = np.array(tl.t)
    k = int(np.searchsorted(t, seconds, side="right"))
    tl.t, tl.rv, tl.root = tl.t[:k], tl.rv[:k], tl.root[:k]
    if tl.t[-1] < seconds:
        tl.hold(seconds - tl.t[-1])


BVH_LEAD_IN_S = 1.5  # min-jerk blend from the held T-pose into the file's first frame


def bvh_motion(path: str | Path, *, dims: BodyDimensions | None = None, seconds: float | None = None,
               speed: float = 1.0, calibration_pose: bool = True, joint_map=None) -> SplineMotion:
    """A BVH file retargeted onto the body model (gtcapture.retarget) and splined in time.

    speed : plays the file `speed` times faster; seconds : keeps the first `seconds` of the result.
    calibration_pose : as in the studio, the subject first holds the T-pose facing north for
    TPOSE_HOLD_S, then blends (min-jerk, BVH_LEAD_IN_S) into the file's first frame; the file's
    motion is turned about the vertical so that it starts facing north (+z) too.  False keeps
    the file as it is (start pose and heading).  joint_map : as gtcapture.retarget.retarget_to_body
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
