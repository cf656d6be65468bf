"""Skeleton fit v2 over a trial: start, subject shape, forward tracking and the lag-free
smoothing pass.

- **Start**: the start frame — the first of the first SHAPE_WINDOW_S seconds seen by the most
  cameras (a camera starting a frame late would leave a one-sided cloud) — has its largest
  cluster fitted from several standing poses (held T-pose, arms down, A-pose, guard stance;
  gtcapture.fit.poses.START_POSES) at candidate heights over the cloud's top; the lowest cost
  wins.  Frames before it are tracked backwards from it.  A start whose thighs or knees are bent
  more than STANDING_MAX_DEG is refused (InputError) unless the subject's shape is given: a
  seated subject's cloud gives no height.
- **Shape**: unless given, the subject's height, segment-length scales (BodyDimensions.scale),
  girth per body region and clothing thickness are fitted to SHAPE_FRAMES frames of the first
  SHAPE_WINDOW_S seconds, together with those frames' poses (`fit_shape`).
- **Tracking** (`Tracker`): every frame's foreground points (all cameras; a camera that
  dropped the frame simply adds none) within GATE_M of the surface predicted at constant
  velocity are the subject's; each camera's points are compared with the pose moved on, at that
  velocity, to the camera's own exposure time (free-running cameras see the frame up to half a
  period apart) — a second person or the board holder farther away is ignored
  (continuity, not "the largest cluster"); a frame with fewer than MIN_POINTS of them keeps the
  prediction, flagged, and the motion stops there until points return.
- **Lost track** (gtcapture.fit.recovery): every fitted frame is checked (unexplained points,
  a limb segment off its points, a limb inside the torso, crossed knees, a person in view but
  none near the prediction); when the check fails the frame is re-fitted from several
  hypotheses on the subject's cluster and the lowest cost kept.  Frames still failing are
  flagged `lost`, re-initialised ones `recovered`.
- **Smoothing** (gtcapture.fit.smoothing): zero-phase, so without lag; each stretch between
  re-initialisations is smoothed alone.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from gtcapture.body import JOINT_NAMES, SEGMENTS, BodyDimensions
from gtcapture.errors import InputError
from gtcapture.fit.articulated import N_REF_POINTS, ArticulatedFitter, CameraTimes, FrameResult
from gtcapture.fit.capsule_kernel import signed_distances
from gtcapture.fit.joints import FITTED_JOINTS, FittedJoint
from gtcapture.fit.poses import START_POSES, placed_rotvec_layout
from gtcapture.fit.recovery import (
    BAND_M,
    RECOVERY_MARGIN,
    SegmentFigures,
    lost_reasons,
    reinitialise,
    segment_figures,
    subject_cluster,
)
from gtcapture.fit.skeleton import GIRTH_REGIONS, HEIGHT_STEPS, INLIER_M, MIN_POINTS, SequenceFit, estimate_height_m
from gtcapture.fit.smoothing import smooth_rotvec_parameters

GATE_M = 0.25  # points farther than this from the predicted surface are not the subject's
MAX_POINTS = 1200  # points per frame given to the fit (a seeded random subset)
SHAPE_WINDOW_S = 0.5
SHAPE_FRAMES = 5
STANDING_MAX_DEG = 30.0
RETRY_FRAMES = 3  # frames between re-initialisation attempts while the detector keeps firing …
MAX_RETRY_FRAMES = 12  # … doubling up to this (0.4 s at 30 Hz: a lost track is retried within 1 s)
SMOOTH_MIN_FRAMES = 12  # stretches between re-initialisations this short are not smoothed
SMOOTH_CUTOFF_HZ = 6.0  # the smoothing pass (gtcapture.fit.smoothing)
CLOTHING_RANGE_M = (-0.01, 0.04)  # the fitted clothing thickness is kept within this
# The clothing's pull towards 0 weighs like a log-scale prior per CLOTHING_PRIOR_M metres: at
# 1 m the data decide.  A pull at 2 cm (before the shape and poses were solved together, and
# when the clothing thickened the head and feet too) held it near 0 while the simulated
# garment is 12–15 mm thick, and the limbs' capsules sat 1–2 cm towards the cameras
# (upper-arms, seed 1: mean joint error 18.8 mm with the pull, 15.7 mm without).
CLOTHING_PRIOR_M = 1.0
_SCALE_KEYS = ("arm", "forearm", "thigh", "shin", "shoulder_width", "hip_width", "torso", "foot")


@dataclass(frozen=True)
class SubjectShape:
    """A subject's body: dims (height and segment-length scales), girth (radius multiplier: one
    number or {GIRTH_REGIONS entry: multiplier}) and clothing_m (added to every clothed
    capsule's radius, m: clothes add a thickness, not a proportion)."""

    dims: BodyDimensions
    girth: float | dict[str, float] = 1.0
    clothing_m: float = 0.0

    def fitter(self, **fitter_kwargs) -> ArticulatedFitter:
        """The ArticulatedFitter of this body (fitter_kwargs: joints and the fit's settings)."""
        return ArticulatedFitter(self.dims, girth=self.girth, clothing_m=self.clothing_m, **fitter_kwargs)


@dataclass(frozen=True)
class TrackResult(SequenceFit):
    """SequenceFit (v1 parameter layout) plus the v2 extras: shape, start pose name, held (F,)
    bool (the frame kept the prediction), lost (F,) bool (the detector judged the frame's
    pose lost, after any re-initialisation), recovered (F,) bool (the frame's pose is a
    re-initialisation's), per-segment figures {column: (F,)} and the forward-pass parameters
    before smoothing x_forward (F, 3 + 3K)."""

    shape: SubjectShape = None
    start_pose: str = ""
    held: np.ndarray = None
    lost: np.ndarray = None
    recovered: np.ndarray = None
    per_segment: dict[str, np.ndarray] = field(default_factory=dict)
    x_forward: np.ndarray = None


def _start_parameters(fitter: ArticulatedFitter, cloud: np.ndarray, pose: dict) -> np.ndarray:
    centre = cloud.mean(axis=0)
    hip_y = fitter.body.rest[0, 1]  # the T-pose's hip height
    return fitter.from_rotvec_layout(placed_rotvec_layout(pose, [centre[0], hip_y, centre[2]], 0.0))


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
    fitter = middle.fitter(joints=joints, **fitter_kwargs)
    fits = [(fitter.fit_frame(cloud, _start_parameters(fitter, cloud, pose), iterations=30), name)
            for name, pose in START_POSES]
    fit, name = min(fits, key=lambda f: f[0].cost)
    best = (fitter, fit, name)
    for s in candidates:
        if s is middle:
            continue
        other = s.fitter(joints=joints, **fitter_kwargs)
        f = other.fit_frame(cloud, fit.x, iterations=15)
        if f.cost < best[1].cost:
            best = (other, f, name)
    return best


def fit_shape(frames: list[np.ndarray], x0: np.ndarray, shape: SubjectShape, joints: tuple[FittedJoint, ...],
              *, iterations: int = 10, prior_w: float = 2.0, floor_w: float = 0.3, **fitter_kwargs) -> SubjectShape:
    """Subject shape fitted to person clouds (each (N, 3) world m) of standing frames, poses
    starting from x0.  Unknowns, solved together (Levenberg–Marquardt, at most `iterations`
    steps, on a Jacobian by finite differences, each frame's pose columns touching only its own
    rows): log height, log scales (8), log girth (the trunk's), the clothing thickness (m;
    pulled towards 0 with prior_w per CLOTHING_PRIOR_M), the log girths of the other
    GIRTH_REGIONS relative to the trunk's, and every frame's pose.  Residuals: the frames'
    robust (Huber) point distances, the ankles at their standing height above the floor (y = 0;
    weight floor_w·√N per metre — the soles are on the floor, which separates the height from
    the segment scales), each frame's ArticulatedFitter.pose_prior_residuals (the balls' pull
    towards the T-pose, the pelvis upright), and a weak pull (prior_w·√(N/1500) per unit log)
    of the scales and girths towards 1, the clothing towards 0.  Solving poses and shape together matters: fitted
    alternately, each pose step moves the capsules' axes to make up for a radius that is still
    wrong, and the clothing crept up by a few mm per round (rendered T-pose: 5 mm after 4
    rounds, 10 mm after 30, against the simulated garment's 12–15 mm)."""
    n_pts = sum(len(f) for f in frames)
    feet = [JOINT_NAMES.index(n) for n in ("LFoot", "RFoot")]
    n_shape = 10 + len(GIRTH_REGIONS)
    regions = np.r_[0.0, np.ones(len(GIRTH_REGIONS) - 1)]

    def make(s):
        dims = BodyDimensions(float(np.clip(np.exp(s[0]), 1.0, 2.5)), dict(zip(_SCALE_KEYS, np.exp(s[1:9]))))
        girth = dict(zip(GIRTH_REGIONS, np.exp(s[9] + regions * np.r_[0.0, s[11:n_shape]])))
        return ArticulatedFitter(dims, girth=girth, clothing_m=float(np.clip(s[10], *CLOTHING_RANGE_M)), joints=joints,
                                 **fitter_kwargs)

    girth0 = shape.girth if isinstance(shape.girth, dict) else dict.fromkeys(GIRTH_REGIONS, shape.girth)
    log_girth = np.log([girth0.get(r, 1.0) for r in GIRTH_REGIONS])
    s0 = np.concatenate([[np.log(shape.dims.height_m)], np.log([shape.dims.scale.get(k, 1.0) for k in _SCALE_KEYS]),
                         [log_girth[0], shape.clothing_m], log_girth[1:] - log_girth[0]])
    frames = [np.ascontiguousarray(f, dtype=np.float64) for f in frames]
    fitter = make(s0)
    xs = [fitter.fit_frame(pts, x0, iterations=15).x for pts in frames]
    n_x = fitter.n_params
    delta = fitter.huber_m

    def frame_residuals(f, x, pts):
        p, R = f.pose(x)
        r = signed_distances(pts, *f.capsules(p, R), f.r0, f.r1)[0]
        a = np.abs(r)
        return np.concatenate([
            np.where(a <= delta, r, np.sign(r) * np.sqrt(np.maximum(2 * delta * a - delta**2, 0.0))),
            floor_w * np.sqrt(len(pts)) * (p[feet, 1] - f.dims.length_m("ankle_height")),
            f.pose_prior_residuals(x, R, len(pts) / N_REF_POINTS)])

    def unpack(u):
        return u[:n_shape], u[n_shape:].reshape(len(frames), n_x)

    def residuals(u):
        s, x = unpack(u)
        f = make(s)
        parts = [frame_residuals(f, xk, pts) for xk, pts in zip(x, frames)]
        parts.append(prior_w * np.sqrt(n_pts / N_REF_POINTS) * np.r_[s[1:10], s[10] / CLOTHING_PRIOR_M, s[11:]])
        return np.concatenate(parts)

    sizes = [len(f) + len(feet) + n_x + 2 for f in frames]  # points, ankles, pose priors
    rows = np.cumsum([0] + sizes)

    def jacobian(u, r):
        """Forward differences at u, whose residuals are r."""
        h = 1e-5
        J = np.zeros((len(r), len(u)))
        for i in range(n_shape):
            u_i = u.copy()
            u_i[i] += h
            J[:, i] = (residuals(u_i) - r) / h
        s, x = unpack(u)
        f = make(s)
        for j in range(n_x):  # column j of every frame's pose at once: each frame's rows are its own
            for k, pts in enumerate(frames):
                xk = x[k].copy()
                xk[j] += h
                J[rows[k]:rows[k + 1], n_shape + k * n_x + j] = (frame_residuals(f, xk, pts) - r[rows[k]:rows[k + 1]]) / h
        return J

    # Levenberg–Marquardt on the normal equations (a dense SVD of the Jacobian, as scipy's
    # trust-region solver does, costs seconds at ~6000 × 180)
    u = np.concatenate([s0, *xs])
    r = residuals(u)
    cost, lam = r @ r, 1e-3
    for _ in range(iterations):
        J = jacobian(u, r)
        A, g = J.T @ J, J.T @ r
        while lam < 1e6:
            u_new = u - np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-9), g)
            r_new = residuals(u_new)
            if r_new @ r_new < cost:
                break
            lam *= 10.0
        else:
            break
        done = cost - r_new @ r_new < 1e-4 * cost
        u, r, cost, lam = u_new, r_new, r_new @ r_new, max(lam / 10.0, 1e-7)
        if done:
            break
    f = make(u[:n_shape])
    return SubjectShape(f.dims, dict(zip(GIRTH_REGIONS, f.girth_by_region)), f.clothing_m)


@dataclass(frozen=True)
class FrameOutcome:
    """One tracked frame: x its parameters; n_points the points near the prediction; mean
    residual (m, NaN if not fitted) and inlier fraction of the fitted points; held (too few
    points: the prediction kept); lost (the detector's verdict after any re-initialisation);
    recovered (the pose is a re-initialisation's, not the tracked fit's); reasons (why the
    detector fired, empty if it did not); segments the per-segment figures (None if held)."""

    x: np.ndarray
    n_points: int
    mean_residual_m: float
    inlier_fraction: float
    held: bool
    lost: bool
    recovered: bool
    reasons: tuple[str, ...]
    segments: SegmentFigures | None


class Tracker:
    """Forward tracking of the subject, one frame at a time, with lost-track detection and
    re-initialisation (gtcapture.fit.recovery).

    fitter : the subject's ArticulatedFitter; x_start : the first frame's parameters;
    n_cameras : cameras the points' camera indices refer to; rng : draws the point subsets;
    recover : False to track without re-initialisation (detection still flags frames).

    State (the constant-velocity prediction's two previous poses x_prev, x_prev2, their times
    t_prev, t_prev2 (None: not given) and the last pose that passed the detector, x_good) is
    public: a test may perturb it to lose the track.
    After a re-initialisation that kept the tracked fit or still failed the check, the next
    attempt waits `wait` frames (doubling from RETRY_FRAMES up to MAX_RETRY_FRAMES while the
    detector keeps firing; back to none after a frame that passes).
    """

    def __init__(self, fitter: ArticulatedFitter, x_start: np.ndarray, n_cameras: int, *,
                 rng: np.random.Generator, recover: bool = True):
        self.fitter, self.n_cameras, self.rng, self.recover = fitter, n_cameras, rng, recover
        self.x_prev = self.x_prev2 = self.x_good = np.array(x_start, dtype=np.float64)
        self.t_prev = self.t_prev2 = None
        self.first = True
        self.wait = 0
        self.backoff = RETRY_FRAMES

    def prediction(self) -> np.ndarray:
        """The constant-velocity prediction from the two previous frames' parameters."""
        return self.x_prev if self.first else self.x_prev + (self.x_prev - self.x_prev2)

    def velocity(self) -> np.ndarray | None:
        """The parameters' rate of change per second from the two previous frames (None when
        their times are not known or equal: the first frame, after a re-initialisation)."""
        if self.first or self.t_prev is None or self.t_prev2 is None or self.t_prev == self.t_prev2:
            return None
        return (self.x_prev - self.x_prev2) / (self.t_prev - self.t_prev2)

    def step(self, points: np.ndarray, camera: np.ndarray, views=None, t_s: float | None = None,
             camera_offset_s: np.ndarray | None = None) -> FrameOutcome:
        """Track one frame's foreground points (N, 3) world m with their camera (N,) indices;
        views: the frame's FreeSpaceView per camera for the free-space term (None: without);
        t_s: the frame's time, s, and camera_offset_s (C,) s each camera's exposure time less
        it: each camera's points are fitted at its own time, the pose moved on at the constant
        velocity of the two previous frames (None: all at the frame's)."""
        fitter = self.fitter
        x_pred = self.prediction()
        velocity = self.velocity()
        self.t_prev2, self.t_prev = self.t_prev, t_s
        d = fitter.signed_distance(x_pred, points)[0] if len(points) else np.zeros(0)
        near = np.flatnonzero(np.abs(d) < GATE_M)
        if len(near) < MIN_POINTS:
            in_view = len(points) >= MIN_POINTS  # a person in view, but not where predicted
            if in_view:
                outcome = self._reinitialise(points, camera, x_pred, x_pred, len(near), views, held=True)
                if outcome is not None:
                    return outcome
            # hold the prediction; the motion stops there until points return
            self.x_prev = self.x_prev2 = x_pred
            self.t_prev2 = self.t_prev
            self.first = False
            return FrameOutcome(x_pred, len(near), np.nan, 0.0, True, in_view, False,
                                ("no points near the prediction",) if in_view else (), None)
        keep = _subset_index(near, MAX_POINTS, self.rng)
        times = (None if velocity is None or camera_offset_s is None
                 else CameraTimes(camera[keep].astype(np.int64), np.asarray(camera_offset_s, float), velocity))
        fit = fitter.fit_frame(points[keep], x_pred, x_pred, views=views, times=times)
        segments = segment_figures(fit, camera[keep], self.n_cameras)
        beyond = points[(np.abs(d) >= GATE_M) & (np.abs(d) < BAND_M)]
        reasons = lost_reasons(fitter, fit, segments, len(near), beyond)
        if reasons:
            outcome = self._reinitialise(points, camera, fit.x, x_pred, len(near), views, held=False)
            if outcome is not None:
                return outcome
        return self._accept(fit, segments, len(near), reasons, recovered=False)

    def _accept(self, fit: FrameResult, segments: SegmentFigures, n_points: int, reasons: tuple[str, ...], *,
                recovered: bool) -> FrameOutcome:
        # after a re-initialisation no velocity from the poses before it
        self.x_prev2 = fit.x if recovered else self.x_prev
        self.x_prev = fit.x
        if recovered:
            self.t_prev2 = self.t_prev
        self.first = False
        if not reasons:
            self.x_good = fit.x
            self.wait, self.backoff = 0, RETRY_FRAMES
        r = np.abs(fit.residual_m)
        ok = r < INLIER_M
        return FrameOutcome(fit.x, n_points, float(r[ok].mean()) if ok.any() else np.nan, float(ok.mean()),
                            False, bool(reasons), recovered, reasons, segments)

    def _reinitialise(self, points: np.ndarray, camera: np.ndarray, x_tracked: np.ndarray, x_pred: np.ndarray,
                      n_points: int, views, *, held: bool) -> FrameOutcome | None:
        """The best hypothesis fitted to the subject's cluster (with the frame's free-space
        views, as step()); None when not tried (recovery off, waiting after a failed attempt,
        or no cluster) or when the winner fails the check too and does not beat the tracked
        pose by RECOVERY_MARGIN.  held: the frame had too few points near the prediction (then
        any winner is a recovery)."""
        if not self.recover:
            return None
        if self.wait > 0:
            self.wait -= 1
            return None
        fitter = self.fitter
        cluster = subject_cluster(fitter, points, x_tracked, self.x_good[:3])
        if len(cluster) < MIN_POINTS:
            return None
        keep = _subset_index(cluster, MAX_POINTS, self.rng)
        fits = reinitialise(fitter, points[keep], x_tracked, x_pred, self.x_good, views=views)
        name = min(fits, key=lambda n: fits[n].cost)
        fit = fits[name]
        segments = segment_figures(fit, camera[keep], self.n_cameras)
        after = lost_reasons(fitter, fit, segments)
        # a winner that passes the check replaces the frame's fit; one that does not only when
        # clearly better than the tracked pose re-fitted (else every hypothesis may be wrong)
        stay = not held and bool(after) and fit.cost > RECOVERY_MARGIN * fits["tracked"].cost
        if stay or after:  # try again later, less often while it lasts
            self.wait, self.backoff = self.backoff, min(2 * self.backoff, MAX_RETRY_FRAMES)
        if stay:
            return None
        return self._accept(fit, segments, max(n_points, len(cluster)), after, recovered=True)


def _subset_index(index: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return index if len(index) <= n else rng.choice(index, n, replace=False)


def smooth_forward(fitter: ArticulatedFitter, x_rv_forward: np.ndarray, t_s: np.ndarray, recovered: np.ndarray,
                   smooth_cutoff_hz: float | str | None = SMOOTH_CUTOFF_HZ) -> np.ndarray:
    """The smoothing pass over forward-pass parameters x_rv_forward (F, 3 + 3K) (v1 layout) at
    times t_s (F,) s (cutoff in Hz, or "residual": gtcapture.fit.smoothing): zero-phase low-pass of each stretch between re-initialisations
    (recovered (F,) bool) longer than SMOOTH_MIN_FRAMES, hinges kept on their axes; unchanged
    when smooth_cutoff_hz is None."""
    if smooth_cutoff_hz is None:
        return x_rv_forward
    F = len(x_rv_forward)
    rate_hz = 1.0 / float(np.median(np.diff(t_s))) if F > 1 else 30.0
    x_rv = x_rv_forward.copy()
    # each stretch between re-initialisations alone: the smoothing does not blend a lost
    # track into the recovered one
    bounds = np.r_[0, np.flatnonzero(recovered[1:]) + 1, F]
    for a, b in itertools.pairwise(bounds):
        if b - a > SMOOTH_MIN_FRAMES:
            x_rv[a:b] = smooth_rotvec_parameters(x_rv_forward[a:b], rate_hz, smooth_cutoff_hz)
    # hinges stay hinges: keep the on-axis part of the smoothed rotation vectors
    return np.stack([fitter.to_rotvec_layout(fitter.from_rotvec_layout(x)) for x in x_rv])


def track(frames, t_s: np.ndarray, *, shape: SubjectShape | None = None, joints: tuple[FittedJoint, ...] = FITTED_JOINTS,
          largest_cluster=None, smooth_cutoff_hz: float | str | None = SMOOTH_CUTOFF_HZ, cameras: tuple[str, ...] = ("cam0", "cam1"), progress=None, seed: int = 0,
          recover: bool = True, camera_offset_s: np.ndarray | None = None, **fitter_kwargs) -> TrackResult:
    """Fit a trial's frames.

    frames : sequence (len F, indexable) whose items start with (points (N, 3) world m,
    camera (N,) int) foreground points, optionally followed by the frame's FreeSpaceView per
    camera (gtcapture.fit.free_space; None for a camera left out) for the free-space term
    (further items are ignored); t_s (F,) their times, s;
    shape : the subject's stored shape (None: fit it); largest_cluster : callable (N, 3) →
    (M, 3) selecting the person in the first frame (it may raise InputError, e.g. for two
    people); smooth_cutoff_hz : the smoothing pass's cutoff, Hz, or "residual": each signal's
    own by residual analysis (gtcapture.fit.smoothing; None: none); cameras : the names
    of the camera indices; progress : called per frame; recover : re-initialise lost tracks;
    camera_offset_s : (F, C) s each camera's exposure time less the frame's (FramePairs'
    camera_offset_s), each camera's points fitted at their own time (None: all at t_s).
    """
    rng = np.random.default_rng(seed)
    F = len(frames)
    if F == 0:
        raise InputError("no frames to fit")
    window = np.flatnonzero(t_s - t_s[0] <= SHAPE_WINDOW_S)
    # the start: the first frame of the window seen by the most cameras (a camera that starts a
    # frame late leaves the first frames to the others, and one side of the body is no start)
    n_seen = [len(np.unique(frames[int(i)][1])) for i in window]
    s0 = int(window[int(np.argmax(n_seen))])
    first_pts = frames[s0][0]
    try:
        first = largest_cluster(first_pts) if largest_cluster is not None else first_pts
    except InputError as e:
        raise InputError(f"frame {s0}: {e}") from None
    if len(first) < MIN_POINTS:
        raise InputError(f"frame {s0}: no person in view ({len(first)} person points, need {MIN_POINTS})")
    first = _subset(first, MAX_POINTS, rng)
    fitter, start, start_name = fit_start(first, shape, joints, **fitter_kwargs)
    if shape is None:
        if _standing_angles_deg(fitter, start.x) > STANDING_MAX_DEG:
            raise InputError(f"frame {s0}: the subject is not standing (legs bent {_standing_angles_deg(fitter, start.x):.0f}°"
                             f" > {STANDING_MAX_DEG:.0f}°); the fit needs a standing start or the subject's stored shape")
        picks = np.unique(np.linspace(0, window[-1], SHAPE_FRAMES).round().astype(int))
        clouds = []
        for i in picks:
            pts = frames[int(i)][0]
            d = fitter.signed_distance(start.x, pts)[0]
            clouds.append(_subset(pts[np.abs(d) < GATE_M], MAX_POINTS, rng))
        shape = fit_shape(clouds, start.x, SubjectShape(fitter.dims, fitter.girth, fitter.clothing_m), joints, **fitter_kwargs)
        fitter = shape.fitter(joints=joints, **fitter_kwargs)
        start = fitter.fit_frame(first, start.x, iterations=20)

    tracker = Tracker(fitter, start.x, len(cameras), rng=rng, recover=recover)
    n_seg = len(SEGMENTS)
    xs = np.empty((F, fitter.n_params))
    n_points = np.zeros(F, int)
    mean_res = np.full(F, np.nan)
    inlier = np.zeros(F)
    held, lost, recovered = np.zeros(F, bool), np.zeros(F, bool), np.zeros(F, bool)
    seg_points = np.zeros((F, n_seg, len(cameras)), int)
    seg_res = np.full((F, n_seg), np.nan)
    # forward from the start, then the frames before it backward from the start's fit
    for i in [*range(s0, F), *range(s0 - 1, -1, -1)]:
        if i == s0 - 1:
            tracker = Tracker(fitter, xs[s0], len(cameras), rng=rng, recover=recover)
        item = frames[i]
        pts, cam = item[:2]
        views = item[2] if len(item) > 2 else None  # free-space views, if the loader gives them
        out = tracker.step(pts, cam, views, float(t_s[i]), None if camera_offset_s is None else camera_offset_s[i])
        xs[i], n_points[i], mean_res[i], inlier[i] = out.x, out.n_points, out.mean_residual_m, out.inlier_fraction
        held[i], lost[i], recovered[i] = out.held, out.lost, out.recovered
        if out.segments is not None:
            seg_points[i], seg_res[i] = out.segments.points, out.segments.residual_m
        if progress is not None:
            progress()
    x_rv_forward = np.stack([fitter.to_rotvec_layout(x) for x in xs])
    x_rv = smooth_forward(fitter, x_rv_forward, t_s, recovered, smooth_cutoff_hz)
    per_segment = {}
    for k, s in enumerate(SEGMENTS):
        per_segment[f"{s}_residual_mm"] = 1000 * seg_res[:, k]
        for c, cam in enumerate(cameras):
            per_segment[f"{s}_points_{cam}"] = seg_points[:, k, c]
    return TrackResult(shape.dims, x_rv, n_points, mean_res, inlier, shape=shape, start_pose=start_name, held=held,
                       lost=lost, recovered=recovered, per_segment=per_segment, x_forward=x_rv_forward)
