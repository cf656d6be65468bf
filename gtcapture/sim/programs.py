"""The procedural motion programs of the paper's five motion types (Xiao & Zarar, Sec. III-B,
Table II): a held T-pose, 2–6 repetitions of the motion, back to the T-pose.

Each program keys poses on a timeline (joined by minimum-jerk slerps, gtcapture.sim.motion)
and adds oscillators for periodic movements; `procedural_motion` builds the ProceduralMotion.
Joint rotations are built in each joint's local T-pose frame (see gtcapture.sim.motion).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from gtcapture.body import JOINT_NAMES, BodyDimensions, body_pose_world, segment_index, tpose_offsets
from gtcapture.errors import InputError
from gtcapture.sim.motion import (
    TPOSE_HOLD_S,
    Oscillator,
    ProceduralMotion,
    aim_rotvec,
    arm_rotvec,
    elbow_plane_twist,
    hinged_elbow,
    min_jerk,
    mirror_rotvec,
)

MOTION_TYPES: tuple[str, ...] = ("upper-arms", "lower-arms", "arm-swing", "boxing", "walking")
END_HOLD_S = 1.5
_DEG = np.pi / 180.0


def _rv(axis: str, angle_deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, angle_deg, degrees=True).as_rotvec()


def _sym(pose: dict[str, np.ndarray], left: str, rv: np.ndarray, right_rv: np.ndarray | None = None) -> None:
    """Set the left joint and its mirrored right twin ("L…" → "R…")."""
    pose[left] = np.asarray(rv, float)
    pose["R" + left[1:]] = mirror_rotvec(rv if right_rv is None else right_rv)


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
            j = segment_index(name)
            rv[j] = (Rotation.from_rotvec(v) * Rotation.from_rotvec(self.base[j])).as_rotvec()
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
    """Both arms (left; the right mirrored, or its own) by upper-arm and forearm (elevation,
    azimuth) deg, `arm_rotvec`, reached with a hinged elbow (`hinged_elbow`)."""
    left = hinged_elbow(arm_rotvec(elev_l, az_l), arm_rotvec(*fore_l))
    right = hinged_elbow(arm_rotvec(elev_l if elev_r is None else elev_r, az_l if az_r is None else az_r),
                         arm_rotvec(*(fore_l if fore_r is None else fore_r)))
    pose: dict[str, np.ndarray] = {}
    _sym(pose, "LShoulder", left[0], right[0])
    _sym(pose, "LForearm", left[1], right[1])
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
    def arm(upper_dir, fore_dir, twist_rad=None):
        up = aim_rotvec(upper_dir)
        return hinged_elbow(up, aim_rotvec(fore_dir, up), twist_rad=twist_rad)

    guard_up_dir = [0.35, -0.75, 0.55]
    guard_up, guard_fore = arm(guard_up_dir, [-0.45, 0.75, 0.5])
    # the punch straightens the elbow in the guard's flexion plane (the humerus keeps its turn)
    guard_twist = elbow_plane_twist(aim_rotvec([-0.45, 0.75, 0.5], aim_rotvec(guard_up_dir)))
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
                up, fore = arm([-0.1 + rng.normal(0.0, 0.1), 0.15 + rng.normal(0.0, 0.1), 1.0], [-0.1, 0.15, 1.0],
                               twist_rad=guard_twist)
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
        tl.base[segment_index("Hip")] = Rotation.from_euler("y", heading).as_rotvec()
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
    feet = [segment_index(n) for n in ("LFoot", "LToe", "RFoot", "RToe")]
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
    base = np.zeros((len(JOINT_NAMES), 3))
    for name in ("LowerSpine", "MiddleSpine", "Chest", "Neck", "Head", "LClavicle", "RClavicle", "LShoulder",
                 "RShoulder", "LForearm", "RForearm", "LHand", "RHand", "LThigh", "RThigh", "LShin", "RShin",
                 "LFoot", "RFoot"):
        base[segment_index(name)] = rng.normal(0.0, tpose_error_deg * _DEG, 3)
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
