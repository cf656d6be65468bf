"""Skeleton fit v2 over a trial: start, subject shape, forward tracking and the lag-free
smoothing pass.

- **Start**: the first frame's largest cluster is fitted from several standing poses (held
  T-pose, arms down, A-pose; START_POSES) at candidate heights over the cloud's top; the lowest
  cost wins.  A start whose thighs or knees are bent more than STANDING_MAX_DEG is refused
  (InputError) unless the subject's shape is given: a seated subject's cloud gives no height.
- **Shape**: unless given, the subject's height, segment-length scales (BodyDimensions.scale)
  girth and clothing thickness are fitted to SHAPE_FRAMES frames of the first SHAPE_WINDOW_S seconds, alternating
  the frames' poses and a Gauss–Newton step of the shape (finite differences).
- **Tracking**: every frame's foreground points (both cameras) within GATE_M of the surface
  predicted at constant velocity are the subject's — a second person or the board holder
  farther away is ignored (continuity, not "the largest cluster"); a frame with fewer than
  MIN_POINTS of them keeps the prediction and is flagged.
- **Smoothing** (gtcapture.fit.smoothing): zero-phase, so without lag.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gtcapture.body import JOINT_NAMES, SEGMENTS, BodyDimensions
from gtcapture.errors import InputError
from gtcapture.fit.articulated import ArticulatedFitter, FrameResult
from gtcapture.fit.joints import FITTED_JOINTS, FittedJoint
from gtcapture.fit.skeleton import CAPSULES, HEIGHT_STEPS, INLIER_M, MIN_POINTS, SequenceFit, estimate_height_m
from gtcapture.fit.smoothing import smooth_rotvec_parameters

GATE_M = 0.25  # points farther than this from the predicted surface are not the subject's
MAX_POINTS = 1200  # points per frame given to the fit (a seeded random subset)
SHAPE_WINDOW_S = 0.5
SHAPE_FRAMES = 5
STANDING_MAX_DEG = 30.0
CLOTHING_RANGE_M = (-0.01, 0.04)  # the fitted clothing thickness is kept within this
# The clothing's pull towards 0 weighs like a log-scale prior per CLOTHING_PRIOR_M metres: so
# weak that the data decide (upper-arms, seed 1: fitted 9.9 mm, girth 0.984 vs the simulated
# subject's 0.985; with a 2 cm scale the pull kept it at 0.3 mm, girth 1.025, and the
# capsules, too thin, sat 7–18 mm towards the cameras: mean joint error 19.4 → 16.8 mm)
CLOTHING_PRIOR_M = 1.0
# (name, {joint: rotation vector}) of the standing poses tried at the start; arms as rotations
# about the forward axis z (left arm: −, right arm: +, 80° arms down, 45° A-pose)
START_POSES: tuple[tuple[str, dict[str, tuple[float, float, float]]], ...] = (
    ("T-pose", {}),
    ("arms down", {"LShoulder": (0.0, 0.0, -np.radians(80.0)), "RShoulder": (0.0, 0.0, np.radians(80.0))}),
    ("A-pose", {"LShoulder": (0.0, 0.0, -np.radians(45.0)), "RShoulder": (0.0, 0.0, np.radians(45.0))}),
)
_SCALE_KEYS = ("arm", "forearm", "thigh", "shin", "shoulder_width", "hip_width", "torso", "foot")
_SEG_OF_CAPSULE = np.array([SEGMENTS.index(c.bone) if c.bone in SEGMENTS else -1 for c in CAPSULES])


@dataclass(frozen=True)
class SubjectShape:
    """A subject's body: dims (height and segment-length scales), girth (radius multiplier) and
    clothing_m (added to every capsule radius, m: clothes add a thickness, not a proportion)."""

    dims: BodyDimensions
    girth: float = 1.0
    clothing_m: float = 0.0


@dataclass(frozen=True)
class TrackResult(SequenceFit):
    """SequenceFit (v1 parameter layout) plus the v2 extras: shape, start pose name, recovered
    (F,) bool (frame kept the prediction), per-segment figures {column: (F,)} and the
    forward-pass parameters before smoothing x_forward (F, 3 + 3K)."""

    shape: SubjectShape = None
    start_pose: str = ""
    held: np.ndarray = None
    per_segment: dict[str, np.ndarray] = field(default_factory=dict)
    x_forward: np.ndarray = None


def _start_parameters(fitter: ArticulatedFitter, cloud: np.ndarray, pose: dict) -> np.ndarray:
    rv = np.zeros((len(FITTED_JOINTS), 3))
    for k, j in enumerate(FITTED_JOINTS):
        if j.name in pose:
            rv[k] = pose[j.name]
    centre = cloud.mean(axis=0)
    hip_y = fitter.body.rest[0, 1]  # the T-pose's hip height
    return fitter.from_rotvec_layout(np.concatenate([[centre[0], hip_y, centre[2]], rv.reshape(-1)]))


def _standing_angles_deg(fitter: ArticulatedFitter, x: np.ndarray) -> float:
    rv = fitter.rotvecs(x)
    names = [j.name for j in FITTED_JOINTS]
    legs = [names.index(n) for n in ("LThigh", "RThigh", "LShin", "RShin")]
    return float(np.degrees(np.linalg.norm(rv[legs], axis=1)).max())


def _subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return points if len(points) <= n else points[rng.choice(len(points), n, replace=False)]


def fit_start(cloud: np.ndarray, shape: SubjectShape | None, joints: tuple[FittedJoint, ...], **fitter_kwargs
              ) -> tuple[ArticulatedFitter, FrameResult, str]:
    """The best start over START_POSES × candidate heights (or the given shape) on the first
    frame's person cloud (N, 3): the fitter, its fit and the start pose's name."""
    if shape is not None:
        candidates = [shape]
    else:
        top = estimate_height_m(cloud)
        candidates = [SubjectShape(BodyDimensions(float(np.clip(h, 1.0, 2.5)))) for h in top * (1.0 + HEIGHT_STEPS)]
    # the start pose at the middle candidate height, then the height for that pose
    middle = candidates[len(candidates) // 2]
    fitter = ArticulatedFitter(middle.dims, girth=middle.girth, clothing_m=middle.clothing_m, joints=joints, **fitter_kwargs)
    fits = [(fitter.fit_frame(cloud, _start_parameters(fitter, cloud, pose), iterations=30), name)
            for name, pose in START_POSES]
    fit, name = min(fits, key=lambda f: f[0].cost)
    best = (fitter, fit, name)
    for s in candidates:
        if s is middle:
            continue
        other = ArticulatedFitter(s.dims, girth=s.girth, clothing_m=s.clothing_m, joints=joints, **fitter_kwargs)
        f = other.fit_frame(cloud, fit.x, iterations=15)
        if f.cost < best[1].cost:
            best = (other, f, name)
    return best


def fit_shape(frames: list[np.ndarray], x0: np.ndarray, shape: SubjectShape, joints: tuple[FittedJoint, ...],
              *, rounds: int = 4, prior_w: float = 2.0, floor_w: float = 0.3, **fitter_kwargs) -> SubjectShape:
    """Subject shape fitted to person clouds (each (N, 3) world m) of standing frames, poses
    starting from x0.  Unknowns: log height, log scales (8), log girth, the clothing thickness
    (m; pulled towards 0 with prior_w per CLOTHING_PRIOR_M) and each frame's root
    height; residuals: the frames' robust point distances, the ankles at their standing height
    above the floor (y = 0; weight floor_w·√N per metre — the soles are on the floor, which
    separates the height from the segment scales), and a weak pull (prior_w·√(N/1500) per unit
    log) of the scales and girth towards 1, the clothing towards 0.  Poses and shape alternate for `rounds` rounds."""
    n_pts = sum(len(f) for f in frames)
    feet = [JOINT_NAMES.index(n) for n in ("LFoot", "RFoot")]

    def make(s):
        dims = BodyDimensions(float(np.clip(np.exp(s[0]), 1.0, 2.5)), dict(zip(_SCALE_KEYS, np.exp(s[1:9]))))
        return ArticulatedFitter(dims, girth=float(np.exp(s[9])), clothing_m=float(np.clip(s[10], *CLOTHING_RANGE_M)),
                                 joints=joints, **fitter_kwargs)

    s = np.concatenate([[np.log(shape.dims.height_m)], np.log([shape.dims.scale.get(k, 1.0) for k in _SCALE_KEYS]),
                        [np.log(shape.girth), shape.clothing_m], np.full(len(frames), x0[1])])
    xs = [x0.copy() for _ in frames]
    delta = fitter_kwargs.get("huber_m", 0.015)

    def residuals(u):
        f = make(u)
        parts = []
        for k, (x, pts) in enumerate(zip(xs, frames)):
            x = x.copy()
            x[1] = u[11 + k]
            r = f.signed_distance(x, pts)[0]
            a = np.abs(r)
            parts.append(np.where(a <= delta, r, np.sign(r) * np.sqrt(np.maximum(2 * delta * a - delta**2, 0.0))))
            ankle_y = f.pose(x)[0][feet, 1]
            parts.append(floor_w * np.sqrt(len(pts)) * (ankle_y - f.dims.length_m("ankle_height")))
        parts.append(prior_w * np.sqrt(n_pts / 1500.0) * np.r_[u[1:10], u[10] / CLOTHING_PRIOR_M])
        return np.concatenate(parts)

    for _ in range(rounds):
        fitter = make(s)
        xs = [fitter.fit_frame(pts, np.r_[x[0], s[11 + k], x[2:]], iterations=15).x
              for k, (x, pts) in enumerate(zip(xs, frames))]
        s[11:] = [x[1] for x in xs]
        r = residuals(s)
        h = 1e-4
        J = np.stack([(residuals(s + h * e) - r) / h for e in np.eye(len(s))], axis=1)
        s = s - np.linalg.lstsq(J, r, rcond=None)[0]
    f = make(s)
    return SubjectShape(f.dims, f.girth, f.clothing_m)


def track(frames, t_s: np.ndarray, *, shape: SubjectShape | None = None, joints: tuple[FittedJoint, ...] = FITTED_JOINTS,
          largest_cluster=None, smooth_cutoff_hz: float | str | None = 6.0, cameras: tuple[str, ...] = ("cam0", "cam1"), progress=None, seed: int = 0,
          **fitter_kwargs) -> TrackResult:
    """Fit a trial's frames.

    frames : sequence (len F, indexable) of (points (N, 3) world m, camera (N,) int) foreground
    points, optionally with a third element, the frame's FreeSpaceView per camera
    (gtcapture.fit.free_space; None for a camera left out) for the free-space term; t_s (F,) their times, s; shape : the subject's stored shape (None: fit it);
    largest_cluster : callable (N, 3) → (M, 3) selecting the person in the first frame;
    smooth_cutoff_hz : the smoothing pass's cutoff, Hz, or "residual": each signal's own by
    residual analysis (gtcapture.fit.smoothing; None: no smoothing); cameras : the names of the
    camera indices; progress : called per frame.
    """
    rng = np.random.default_rng(seed)
    F = len(frames)
    if F == 0:
        raise InputError("no frames to fit")
    first_pts = frames[0][0]
    first = largest_cluster(first_pts) if largest_cluster is not None else first_pts
    if len(first) < MIN_POINTS:
        raise InputError(f"frame 0: no person in view ({len(first)} person points, need {MIN_POINTS})")
    first = _subset(first, MAX_POINTS, rng)
    fitter, start, start_name = fit_start(first, shape, joints, **fitter_kwargs)
    if shape is None:
        if _standing_angles_deg(fitter, start.x) > STANDING_MAX_DEG:
            raise InputError(f"frame 0: the subject is not standing (legs bent {_standing_angles_deg(fitter, start.x):.0f}°"
                             f" > {STANDING_MAX_DEG:.0f}°); the fit needs a standing start or the subject's stored shape")
        window = np.flatnonzero(t_s - t_s[0] <= SHAPE_WINDOW_S)
        picks = np.unique(np.linspace(0, window[-1], SHAPE_FRAMES).round().astype(int))
        clouds = []
        for i in picks:
            pts = frames[int(i)][0]
            d = fitter.signed_distance(start.x, pts)[0]
            clouds.append(_subset(pts[np.abs(d) < GATE_M], MAX_POINTS, rng))
        shape = fit_shape(clouds, start.x, SubjectShape(fitter.dims, fitter.girth, fitter.clothing_m), joints, **fitter_kwargs)
        fitter = ArticulatedFitter(shape.dims, girth=shape.girth, clothing_m=shape.clothing_m, joints=joints, **fitter_kwargs)
        start = fitter.fit_frame(first, start.x, iterations=20)

    n_seg = len(SEGMENTS)
    xs = np.empty((F, fitter.n_params))
    n_points = np.zeros(F, int)
    mean_res = np.full(F, np.nan)
    inlier = np.zeros(F)
    held = np.zeros(F, bool)
    seg_points = np.zeros((F, n_seg, len(cameras)), int)
    seg_res = np.full((F, n_seg), np.nan)
    x_prev = x_prev2 = start.x
    for i in range(F):
        pts, cam = frames[i][:2]
        views = frames[i][2] if len(frames[i]) > 2 else None  # free-space views, if the loader gives them
        x_pred = x_prev if i < 2 else x_prev + (x_prev - x_prev2)
        d = fitter.signed_distance(x_pred, pts)[0] if len(pts) else np.zeros(0)
        near = np.flatnonzero(np.abs(d) < GATE_M)
        n_points[i] = len(near)
        if len(near) < MIN_POINTS:
            xs[i] = x_pred
            held[i] = True
        else:
            keep = near if len(near) <= MAX_POINTS else rng.choice(near, MAX_POINTS, replace=False)
            fit = fitter.fit_frame(pts[keep], x_pred, x_pred, views=views)
            xs[i] = fit.x
            r = np.abs(fit.residual_m)
            ok = r < INLIER_M
            mean_res[i] = float(r[ok].mean()) if ok.any() else np.nan
            inlier[i] = float(ok.mean())
            seg = _SEG_OF_CAPSULE[fit.nearest]
            valid = ok & (seg >= 0)
            np.add.at(seg_points[i], (seg[valid], cam[keep][valid].astype(int)), 1)
            sums = np.bincount(seg[seg >= 0], weights=r[seg >= 0], minlength=n_seg)
            counts = np.bincount(seg[seg >= 0], minlength=n_seg)
            seg_res[i] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        x_prev2, x_prev = x_prev, xs[i]
        if progress is not None:
            progress()
    x_rv_forward = np.stack([fitter.to_rotvec_layout(x) for x in xs])
    x_rv = x_rv_forward
    if smooth_cutoff_hz is not None and F > 12:
        rate_hz = 1.0 / float(np.median(np.diff(t_s)))
        x_rv = smooth_rotvec_parameters(x_rv_forward, rate_hz, smooth_cutoff_hz)
        # hinges stay hinges: keep the on-axis part of the smoothed rotation vectors
        x_rv = np.stack([fitter.to_rotvec_layout(fitter.from_rotvec_layout(x)) for x in x_rv])
    per_segment = {}
    for k, s in enumerate(SEGMENTS):
        per_segment[f"{s}_residual_mm"] = 1000 * seg_res[:, k]
        for c, cam in enumerate(cameras):
            per_segment[f"{s}_points_{cam}"] = seg_points[:, k, c]
    return TrackResult(shape.dims, x_rv, n_points, mean_res, inlier, shape=shape, start_pose=start_name, held=held,
                       per_segment=per_segment, x_forward=x_rv_forward)
