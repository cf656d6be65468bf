"""Elbows and knees as hinges: joint axes from the gyroscopes, mountings re-aligned online.

Joint-axis identification (Seel, Raisch, Schauer, "IMU-based joint angle measurement for gait
analysis", Sensors 14(4), 2014, Sec. 3.1): for a hinge between sensors 1 and 2, the angular
rates differ only by a rotation about the axis, so the components of g1 and g2 orthogonal to
the axis have equal length at every instant:

    ‖g1(t) × j1‖ − ‖g2(t) × j2‖ = 0,

with j1, j2 the unit axis in each sensor's frame.  With j = (cos φ cos θ, cos φ sin θ, sin φ)
the four angles are found by least squares over a window of samples (scipy least_squares,
Gauss–Newton/trust region, as the paper's Gauss–Newton).  Only the gyroscopes are used.

Tracking (`track_hinge_axes`): the identification is repeated over trailing windows (online:
a window ends at the time it is used), each started from the previous solution; a window is
used only where the joint moves — the residual of the best *rigid* map g2 ≈ R g1 (orthogonal
Procrustes, also gyroscope-only) measures the flexion; below `min_flexion_radps` the axis is
unobservable (a straight, still elbow: any j1 with j2 = R j1 fits) and the last axis is kept.
A window whose fit residual exceeds MAX_FIT_RESIDUAL × the flexion rate moved like no hinge
(a ball-like swing) and is not used either.

Re-alignment (`realigned_mountings`): the anatomical axis is known in the segment frame (the
body model: elbow flexion about the segment's y, up at the T-pose; knee about x, left).  Given
a sensor's T-pose mounting R0 = R_seg_imu and the tracked axis j_imu(t), the mounting is
corrected by the smallest rotation taking R0 j_imu(t) onto ±j_seg — a sensor that twisted about
the bone turns the hinge axis in its frame, and is re-aligned.  A rotation about the hinge
axis itself stays unobservable and is not corrected.

Hinge limit (`constrain_joints`): at the knees the joint rotation is projected onto its hinge
axis (swing–twist decomposition) and the off-axis part — how far the two sensors' mountings
disagree — is split evenly between thigh and shin, so each segment is re-aligned by its
neighbour instead of kept where its drifted sensor says.

Assumptions and failure: the joint is a hinge.  The human elbow is nearly one (plus forearm
pronation, which the forearm sensor sees as a rotation about the bone — it breaks the
constraint), the knee nearly one when not loaded; a ball-like motion gives a compromise axis,
and a sensor that turns against its bone while the joint moves (a loose sleeve's play) corrupts
the identification (docs/fusion.md has the measurement).  Accelerometer
and magnetometer are not used, so the heading of the two segments is not tied here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

# (parent segment, child segment, axis in both segments' frames at the T-pose) — the body
# model's (gtcapture.body) T-pose axes: x = subject's left, y = up, z = forward.
HINGES = (
    ("LShoulder", "LForearm", (0.0, 1.0, 0.0)),
    ("RShoulder", "RForearm", (0.0, 1.0, 0.0)),
    ("LThigh", "LShin", (1.0, 0.0, 0.0)),
    ("RThigh", "RShin", (1.0, 0.0, 0.0)),
)
WINDOW_S = 4.0
STEP_S = 0.5
FIT_RATE_HZ = 25.0
MIN_FLEXION_RADPS = 0.5
MAX_FIT_EVALUATIONS = 60  # Levenberg–Marquardt steps per window (from the previous window's axes)
MAX_FIT_RESIDUAL = 0.25  # hinge fit RMS residual / flexion rate above which the joint is no hinge
MAX_CORRECTION_DEG = 30.0  # an axis further than this from the T-pose one is not believed


def _axis(phi: float, theta: float) -> np.ndarray:
    return np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])


def _angles(j: np.ndarray) -> tuple[float, float]:
    j = j / np.linalg.norm(j)
    return float(np.arcsin(np.clip(j[2], -1, 1))), float(np.arctan2(j[1], j[0]))


def identify_hinge_axes(gyr1_radps: np.ndarray, gyr2_radps: np.ndarray, *,
                        j0: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Seel et al.'s hinge-axis identification.

    gyr1_radps, gyr2_radps : (N, 3) rad/s, the two sensors' gyroscopes on a common time grid
    (rows with NaN are dropped).  j0 : starting axes (each (3,), sensor frames), default x.
    Returns j1 (3,), j2 (3,) unit axes in frames imu1, imu2 (sign: each as found — a hinge axis
    has no sign) and the RMS residual, rad/s.
    """
    g1, g2 = np.asarray(gyr1_radps, dtype=np.float64), np.asarray(gyr2_radps, dtype=np.float64)
    if g1.ndim != 2 or g1.shape[1] != 3 or g2.shape != g1.shape:
        raise InputError(f"gyr1_radps and gyr2_radps must both be (N, 3), got {g1.shape} and {g2.shape}")
    ok = np.isfinite(g1).all(axis=1) & np.isfinite(g2).all(axis=1)
    g1, g2 = g1[ok], g2[ok]
    if len(g1) < 4:
        raise InputError(f"hinge-axis identification needs ≥ 4 valid samples, got {len(g1)}")
    x0 = np.array([*_angles(j0[0]), *_angles(j0[1])]) if j0 is not None else np.array([0.0, 0.0, 0.0, 0.0])

    gg1, gg2 = (g1 * g1).sum(axis=1), (g2 * g2).sum(axis=1)

    def orthogonal_norm(g, gg, j):  # ‖g × j‖ = √(‖g‖² − (g·j)²) for a unit j
        return np.sqrt(np.maximum(gg - (g @ j) ** 2, 1e-18))

    def residual(x):
        return orthogonal_norm(g1, gg1, _axis(x[0], x[1])) - orthogonal_norm(g2, gg2, _axis(x[2], x[3]))

    def jacobian(x):
        # ∂‖g × j‖/∂j = (‖g‖² j − (g·j) g) / ‖g × j‖, chained with ∂j/∂(φ, θ)
        out = np.empty((len(g1), 4))
        for k, (g, gg, sign) in enumerate(((g1, gg1, 1.0), (g2, gg2, -1.0))):
            phi, theta = x[2 * k], x[2 * k + 1]
            j = _axis(phi, theta)
            dj = np.array([[-np.sin(phi) * np.cos(theta), -np.sin(phi) * np.sin(theta), np.cos(phi)],
                           [-np.cos(phi) * np.sin(theta), np.cos(phi) * np.cos(theta), 0.0]])
            gj = g @ j
            grad = (gg[:, None] * j - gj[:, None] * g) / orthogonal_norm(g, gg, j)[:, None]
            out[:, 2 * k:2 * k + 2] = sign * grad @ dj.T
        return out

    sol = least_squares(residual, x0, jac=jacobian, method="lm", max_nfev=MAX_FIT_EVALUATIONS)
    return _axis(*sol.x[:2]), _axis(*sol.x[2:]), float(np.sqrt(np.mean(sol.fun ** 2)))


def rigid_residual_radps(gyr1_radps: np.ndarray, gyr2_radps: np.ndarray) -> float:
    """RMS of g2 − R g1 (rad/s) for the best constant rotation R (orthogonal Procrustes, Kabsch):
    zero when the two sensors move as one rigid body, growing with the joint's flexion (its rate,
    plus the parent's rate seen through the changing joint angle).  (N, 3) each."""
    ok = np.isfinite(gyr1_radps).all(axis=1) & np.isfinite(gyr2_radps).all(axis=1)
    g1, g2 = gyr1_radps[ok], gyr2_radps[ok]
    if len(g1) < 3:
        return 0.0
    u, _, vt = np.linalg.svd(g2.T @ g1)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, 1.0, d]) @ vt
    return float(np.sqrt(np.mean(np.sum((g2 - g1 @ R.T) ** 2, axis=1))))


@dataclass(frozen=True)
class AxisTrack:
    """Hinge axes over time: t_s (W,) s (window ends); j1, j2 (W, 3) in imu1 / imu2, each the
    last axis observed by then (NaN before the first); observed1, observed2 (W,) bool, whether
    the window itself identified that side's axis."""

    t_s: np.ndarray
    j1: np.ndarray
    j2: np.ndarray
    observed1: np.ndarray
    observed2: np.ndarray


def track_hinge_axes(t_s: np.ndarray, gyr1_radps: np.ndarray, gyr2_radps: np.ndarray, *,
                     window_s: float = WINDOW_S, step_s: float = STEP_S, fit_rate_hz: float = FIT_RATE_HZ,
                     min_flexion_radps: float = MIN_FLEXION_RADPS) -> AxisTrack:
    """`identify_hinge_axes` over trailing windows of window_s every step_s (s), the gyroscopes
    decimated to ≈ fit_rate_hz.  t_s (N,) s uniform; gyr1_radps, gyr2_radps (N, 3) rad/s.

    A window is used where the joint flexes (`rigid_residual_radps` ≥ min_flexion_radps) like a
    hinge (fit RMS ≤ MAX_FIT_RESIDUAL × flexion), and each side's axis only where that side's
    own gyroscope turns (RMS ≥ min_flexion_radps): a still segment leaves its axis undetermined.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    if np.shape(gyr1_radps) != (len(t_s), 3) or np.shape(gyr2_radps) != (len(t_s), 3):
        raise InputError(f"gyroscopes must be (N={len(t_s)}, 3), got {np.shape(gyr1_radps)}, {np.shape(gyr2_radps)}")
    if len(t_s) < 2:
        raise InputError("too few samples to track a hinge axis")
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    stride = max(1, int(round(rate_hz / fit_rate_hz)))
    g1, g2 = np.asarray(gyr1_radps)[::stride], np.asarray(gyr2_radps)[::stride]
    t = t_s[::stride]
    ends = np.arange(t[0] + window_s, t[-1] + 1e-9, step_s)
    j = np.full((2, len(ends), 3), np.nan)
    observed = np.zeros((2, len(ends)), dtype=bool)
    last = [None, None]
    for w, t_end in enumerate(ends):
        sel = (t > t_end - window_s) & (t <= t_end)
        flexion = rigid_residual_radps(g1[sel], g2[sel])
        if flexion >= min_flexion_radps:
            start = None if last[0] is None or last[1] is None else tuple(last)
            axes = identify_hinge_axes(g1[sel], g2[sel], j0=start)
            if axes[2] <= MAX_FIT_RESIDUAL * flexion:
                for side, g in enumerate((g1[sel], g2[sel])):
                    if np.sqrt(np.nanmean(np.sum(g * g, axis=1))) >= min_flexion_radps:
                        a = axes[side]
                        last[side] = a if last[side] is None or a @ last[side] >= 0 else -a  # continuous sign
                        observed[side, w] = True
        for side in (0, 1):
            if last[side] is not None:
                j[side, w] = last[side]
    return AxisTrack(ends, j[0], j[1], observed[0], observed[1])


def axis_correction(R_seg_imu: np.ndarray, j_imu: np.ndarray, j_seg: np.ndarray, *,
                    max_deg: float = MAX_CORRECTION_DEG) -> np.ndarray:
    """Smallest rotations C (W, 3, 3) with C R_seg_imu j_imu(w) = ±j_seg (the sign nearer).

    R_seg_imu : (3, 3) T-pose mounting; j_imu : (W, 3) tracked axes (NaN rows → identity);
    j_seg : (3,) the anatomical axis in the segment frame.  The corrected mounting is C R_seg_imu.
    An axis more than max_deg from j_seg is not believed (identity).
    """
    j_seg = np.asarray(j_seg, dtype=np.float64) / np.linalg.norm(j_seg)
    a = np.asarray(j_imu, dtype=np.float64) @ R_seg_imu.T  # the axis where the T-pose mounting puts it
    ok = np.isfinite(a).all(axis=1)
    a = np.where(ok[:, None], a, j_seg)
    a = a / np.linalg.norm(a, axis=1, keepdims=True) * np.where(a @ j_seg < 0, -1.0, 1.0)[:, None]
    cross = np.cross(a, j_seg)
    angle = np.arctan2(np.linalg.norm(cross, axis=1), a @ j_seg)
    n = np.linalg.norm(cross, axis=1, keepdims=True)
    angle = np.where(angle <= np.radians(max_deg), angle, 0.0)
    rotvec = np.where(n > 1e-12, cross / np.where(n > 1e-12, n, 1.0), 0.0) * angle[:, None]
    return Rotation.from_rotvec(rotvec).as_matrix()


# Hinges imposed by `constrain_joints`: (parent, child, hinge axis in the child segment's frame).
# Only the knees: an elbow limit (no axial twist, pronation left to the wrist) halves the
# forearm error on the procedural motions but doubles it on motions retargeted from real mocap,
# whose elbows do twist (docs/fusion.md) — it is not imposed.
HINGE_LIMITS = (
    ("LThigh", "LShin", (1.0, 0.0, 0.0)),
    ("RThigh", "RShin", (1.0, 0.0, 0.0)),
)


def swing_twist_xyzw(q_xyzw: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swing–twist decomposition q = swing ⊗ twist about the unit `axis` (of q's own frame).

    q_xyzw (…, 4) x,y,z,w.  twist: the rotation about axis nearest q (the projection of q's vector
    part on the axis, renormalised; identity for a pure swing of 180°); swing = q ⊗ twist⁻¹, a
    rotation about an axis perpendicular to `axis`.  Returns (swing, twist), each (…, 4).
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    twist = np.concatenate([(q[..., :3] @ a)[..., None] * a, q[..., 3:]], axis=-1)
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    twist = np.where(norm > 1e-12, twist / np.where(norm > 1e-12, norm, 1.0), [0.0, 0.0, 0.0, 1.0])
    return quat_multiply_xyzw(q, quat_conjugate_xyzw(twist)), twist


def constrain_joint(q_earth_parent: np.ndarray, q_earth_child: np.ndarray, axis: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Make a joint a hinge about `axis` (3,) (child frame) by turning both segments half way each.

    q_earth_parent, q_earth_child (N, 4) x,y,z,w.  With the joint E = R_pᵀ R_c = A Δ, A its
    rotation about the axis (`swing_twist_xyzw`), the segments become R_c' = R_c Δ^(−1/2) and
    R_p' = R_p A Δ^(1/2) A⁻¹, so R_p'ᵀ R_c' = A: the off-axis part Δ — what the two sensors'
    mountings disagree by — is split evenly between the segments.  NaN rows stay NaN.
    Returns (q_earth_parent', q_earth_child').
    """
    E = quat_multiply_xyzw(quat_conjugate_xyzw(q_earth_parent), q_earth_child)
    allowed = swing_twist_xyzw(E, axis)[1]
    delta = quat_multiply_xyzw(quat_conjugate_xyzw(allowed), E)
    ok = np.all(np.isfinite(delta), axis=-1)
    half = np.full(delta.shape, np.nan)
    half[ok] = (Rotation.from_quat(delta[ok]) ** 0.5).as_quat()
    child = quat_multiply_xyzw(q_earth_child, quat_conjugate_xyzw(half))
    parent = quat_multiply_xyzw(q_earth_parent,
                                quat_multiply_xyzw(allowed, quat_multiply_xyzw(half, quat_conjugate_xyzw(allowed))))
    return parent, child


def constrain_joints(q_earth_seg: np.ndarray, segments: tuple[str, ...]) -> np.ndarray:
    """`constrain_joint` for every HINGE_LIMITS joint, on segment orientations (N, S, 4) x,y,z,w
    in the order of `segments`.  Returns a constrained copy."""
    out = np.array(q_earth_seg, dtype=np.float64)
    for parent, child, axis in HINGE_LIMITS:
        p, c = segments.index(parent), segments.index(child)
        out[:, p], out[:, c] = constrain_joint(out[:, p], out[:, c], np.array(axis))
    return out
