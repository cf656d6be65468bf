"""Heading of adjacent segments tied through their joint instead of the magnetometer.

A MARG filter takes each sensor's heading from the magnetic field at that sensor; near steel or
electronics the field differs from sensor to sensor, and the two segments of a joint then
disagree in heading by an error that enters the joint angle directly.  The joint itself says
how the two headings relate: both segments carry the joint centre, so its acceleration is one
vector in the earth frame whichever side it is computed from (the joint-position constraint of
Seel, Schauer & Raisch, "Joint axis and position estimation from inertial measurement data by
exploiting kinematic constraints", IEEE CCA 2012; its use for the relative heading without
magnetometers: Laidig, Schauer & Seel, "Exploiting kinematic constraints to compensate
magnetometer disturbances when calculating joint angles of the upper limb", 2017, for hinges;
Kok, Eckhoff, Weygers & Seel, "Observability of the relative motion from inertial data in
kinematic chains", Control Eng. Practice 125, 2022, for its observability in general joints).

For a sensor k at r_k from the joint centre (sensor frame), the joint centre's specific force is

    a_joint,k = a_k + ω_k × (ω_k × r_k) + ω̇_k × r_k          (sensor frame, m/s²)

and u_k = R_earth_imu_k a_joint,k must agree between the parent's and the child's sensor up to
the relative heading error δ (a rotation about the vertical; gravity is vertical and does not
take part): R_z(δ) u_child,h ≈ u_parent,h on the horizontal components.  Over a smoothing
window the least-squares δ is

    δ = atan2(Σ (u_c,h × u_p,h)_z, Σ u_c,h · u_p,h + λ),

λ ((m/s²)² per sample) a prior pull towards δ = 0, i.e. towards the magnetometers' heading.  How
far the magnetometers are trusted is read from the field itself (`field_disturbed`): where both
sensors see the studio's field — its magnitude as most sensors see it most of the time —
λ = trust_prior, large, and the joint changes little; where either sees
another field (steel, a motor), and for FIELD_HOLD_S after it (the filter's heading takes that
long to recover), λ = prior, small, and the joint ties the headings.  Without magnetometers
(the 6-axis filter, `mag_uT=None`) the joints alone tie them.  Where the joint centre does not
accelerate horizontally (standing still) δ is unobservable and the estimate holds what the
surrounding motion says.  The sums are smoothed forward and backward (zero phase, time constant
tau_s): `gtcapture fuse` works on a whole recording.

Each child segment is turned about the vertical by the sum of the δ along its chain from the
hip (`joint_heading_segments`), and its mounting is re-calibrated for the heading it had at the
T-pose (the recording's first sample: the trial starts in the calibration T-pose), so the joint
angles no longer depend on the magnetometers' heading, only on the gyroscopes and accelerometers
and on the geometry.

Assumptions and failure: the joint centre's position in each segment is the body model's at its
default size (gtcapture.body.BodyDimensions) and the sensors sit at their nominal garment
positions — a sleeve that slides, or a subject of another size, moves r_k by centimetres and
biases the rotational terms; the torso-to-shoulder "joint" of the paper's segments spans the
chest and clavicle, which are not rigid with the middle spine.  Without horizontal acceleration
of the joint (slow, vertical or no motion) the heading falls back to the magnetometers'.  The
correction does nothing against the mounting drift of a sensor in its sleeve: it ties the
sensors' earth frames, not the sensors to the bones.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter1d, uniform_filter1d
from scipy.signal import filtfilt
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from fusion.kinematics import segment_imus
from gtcapture.body import JOINT_NAMES, PAPER_JOINTS, SEGMENTS, BodyDimensions, tpose_positions
from gtcapture.errors import InputError
from gtcapture.frames import R_EARTH_BODY_TPOSE, quat_multiply_xyzw

HEADING_RATE_HZ = 50.0  # accelerations are low-passed and decimated to this rate
HEADING_TAU_S = 5.0
HEADING_PRIOR_MPS2_SQ = 0.25  # λ where the field is disturbed (or not measured)
TRUST_PRIOR_MPS2_SQ = 100.0  # λ where both sensors see the studio's field
FIELD_NORM_TOL_UT = 3.0  # magnitude departing from the studio's by more than this: disturbed (bias σ 1 µT/axis)
FIELD_HOLD_S = 6.0


def joint_centre_acceleration(acc_mps2: np.ndarray, gyr_radps: np.ndarray, r_imu_m: np.ndarray,
                              rate_hz: float) -> np.ndarray:
    """Specific force of a point rigidly attached to a sensor: a + ω × (ω × r) + ω̇ × r.

    acc_mps2, gyr_radps : (N, 3) m/s², rad/s, frame imu<k>, on a uniform grid of rate_hz (Hz);
    r_imu_m : (3,) m, the point relative to the sensor, frame imu<k>.  ω̇ is the central
    difference of the gyroscope.  Returns (N, 3) m/s², frame imu<k>.
    """
    w = np.asarray(gyr_radps, dtype=np.float64)
    r = np.broadcast_to(np.asarray(r_imu_m, dtype=np.float64), w.shape)
    w_dot = np.gradient(w, 1.0 / rate_hz, axis=0)
    return np.asarray(acc_mps2, dtype=np.float64) + np.cross(w, np.cross(w, r)) + np.cross(w_dot, r)


def field_disturbed(mag_uT: np.ndarray, rate_hz: float, *, norm_tol_uT: float = FIELD_NORM_TOL_UT,
                    hold_s: float = FIELD_HOLD_S) -> np.ndarray:
    """Where each magnetometer does not see the studio's field: (N, I) bool.

    mag_uT : (N, I, 3) µT, frame imu<k>, on a uniform grid of rate_hz.  The studio's field
    magnitude is the median over all sensors and samples; a sample departing from it by more
    than norm_tol_uT, or NaN, is disturbed, and so are the hold_s (s) after it.  (The field's
    dip would tell more, but in the filter's earth frame it carries the filter's inclination
    error during motion, ≈ 10° at the 90th percentile on the simulated arms; a sensor's own median
    would hide a disturbance that lasts the whole recording.)
    """
    norm = np.linalg.norm(np.asarray(mag_uT, dtype=np.float64), axis=-1)
    if not np.isfinite(norm).any():
        return np.ones(norm.shape, dtype=bool)
    off = ~(np.abs(norm - np.nanmedian(norm)) <= norm_tol_uT)  # NaN → disturbed
    hold = max(1, round(hold_s * rate_hz))
    return maximum_filter1d(off.astype(np.uint8), hold, axis=0, origin=(hold - 1) // 2).astype(bool)


def relative_heading_rad(u_parent: np.ndarray, u_child: np.ndarray, rate_hz: float, *, tau_s: float = HEADING_TAU_S,
                         prior: float | np.ndarray = HEADING_PRIOR_MPS2_SQ) -> np.ndarray:
    """δ (N,) rad, counter-clockwise about the earth's up: R_z(δ) u_child ≈ u_parent on the horizontal.

    u_parent, u_child : (N, 3) the joint centre's specific force in each side's earth frame
    (ENU, m/s²), on a uniform grid of rate_hz; NaN rows count as no information.  The products
    are smoothed with a zero-phase first-order low-pass (time constant tau_s, s); `prior` is λ of
    the module docstring, a constant or (N,) per sample.
    """
    hp, hc = np.asarray(u_parent)[:, :2], np.asarray(u_child)[:, :2]
    cross = np.nan_to_num(hc[:, 0] * hp[:, 1] - hc[:, 1] * hp[:, 0])
    dot = np.nan_to_num((hc * hp).sum(axis=1)) + np.broadcast_to(prior, cross.shape)
    alpha = 1.0 - np.exp(-1.0 / (tau_s * rate_hz))
    b, a = [alpha], [1.0, alpha - 1.0]
    pad = min(len(cross) - 1, int(3 * tau_s * rate_hz))
    smooth = filtfilt(b, a, np.stack([cross, dot]), axis=1, padtype="even", padlen=pad)
    return np.arctan2(smooth[0], smooth[1])


def _joint_lever_arms_seg(garment: Garment, ids: dict[str, int]) -> dict[tuple[str, str], np.ndarray]:
    """Per paper joint (parent, child): r (3,) from the chosen sensor to the joint centre in each
    side's segment frame, metres (body model at its default size, nominal sensor positions)."""
    dims = BodyDimensions()
    p_tpose = tpose_positions(dims)
    p_imu_seg = garment.nominal_positions_seg(dims)
    out = {}
    for j in PAPER_JOINTS:
        # segment frames are world-aligned at the T-pose; a segment's origin is its own joint
        centre_in_parent = p_tpose[JOINT_NAMES.index(j.child)] - p_tpose[JOINT_NAMES.index(j.parent)]
        out[(j.parent, j.child)] = centre_in_parent - p_imu_seg[ids[j.parent]]
        out[(j.child, j.child)] = -p_imu_seg[ids[j.child]]
    return out


def joint_heading_offsets(t_s: np.ndarray, acc_mps2: np.ndarray, gyr_radps: np.ndarray, q_earth_imu: np.ndarray,
                          q_seg_imu: np.ndarray, garment: Garment, *, mag_uT: np.ndarray | None = None,
                          tau_s: float = HEADING_TAU_S, prior: float = HEADING_PRIOR_MPS2_SQ,
                          trust_prior: float = TRUST_PRIOR_MPS2_SQ) -> np.ndarray:
    """Relative heading δ (N, 12) rad of each PAPER_JOINTS child's sensor against its parent's
    (the paper's sensor of each segment, `segment_imus(garment, "first")`), from the joint centre's
    acceleration (module docstring).

    t_s (N,) s uniform; acc_mps2, gyr_radps (N, I, 3) m/s², rad/s; q_earth_imu (N, I, 4) x,y,z,w
    filter output (ENU); q_seg_imu (I, 4) x,y,z,w T-pose mountings; mag_uT (N, I, 3) µT the
    magnetometers the filter used, None for the 6-axis filter (then λ = prior throughout; with
    them, λ = trust_prior where both sensors see the studio's field, `field_disturbed`).
    Computed at HEADING_RATE_HZ and held between; a joint without both sensors calibrated gets δ = 0.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    n, n_imus = len(t_s), len(garment.imus)
    for name, x in (("acc_mps2", acc_mps2), ("gyr_radps", gyr_radps)):
        if np.shape(x) != (n, n_imus, 3):
            raise InputError(f"{name} must be (N={n}, {n_imus}, 3), got {np.shape(x)}")
    if mag_uT is not None and np.shape(mag_uT) != (n, n_imus, 3):
        raise InputError(f"mag_uT must be (N={n}, {n_imus}, 3) or None, got {np.shape(mag_uT)}")
    if np.shape(q_earth_imu) != (n, n_imus, 4) or np.shape(q_seg_imu) != (n_imus, 4):
        raise InputError(f"q_earth_imu must be (N={n}, {n_imus}, 4) and q_seg_imu ({n_imus}, 4), "
                         f"got {np.shape(q_earth_imu)} and {np.shape(q_seg_imu)}")
    rate_hz = (n - 1) / (t_s[-1] - t_s[0])
    stride = max(1, round(rate_hz / HEADING_RATE_HZ))
    rate_d = rate_hz / stride
    ids = {seg: chosen[0] for seg, chosen in segment_imus(garment, "first").items()}
    levers = _joint_lever_arms_seg(garment, ids)

    def low(x):  # average over one decimated step, then decimate (NaN kept as NaN)
        return uniform_filter1d(np.asarray(x, dtype=np.float64), stride, axis=0, mode="nearest")[::stride]

    cache = {}

    def centre_acc_earth(seg, joint_child):
        i = ids[seg]
        if (i, joint_child) not in cache:
            R_seg_imu = Rotation.from_quat(q_seg_imu[i])
            r_imu = R_seg_imu.inv().apply(levers[(seg, joint_child)])
            a_imu = joint_centre_acceleration(low(acc_mps2[:, i]), low(gyr_radps[:, i]), r_imu, rate_d)
            q = np.asarray(q_earth_imu[::stride, i], dtype=np.float64)
            ok = np.isfinite(q).all(axis=1) & np.isfinite(a_imu).all(axis=1)
            u = np.full(a_imu.shape, np.nan)
            u[ok] = Rotation.from_quat(q[ok]).apply(a_imu[ok])
            cache[(i, joint_child)] = u
        return cache[(i, joint_child)]

    n_d = len(t_s[::stride])
    disturbed = np.ones((n_d, n_imus), dtype=bool) if mag_uT is None else \
        field_disturbed(np.asarray(mag_uT)[::stride], rate_d)
    delta_d = np.zeros((n_d, len(PAPER_JOINTS)))
    for k, j in enumerate(PAPER_JOINTS):
        if not (np.isfinite(q_seg_imu[ids[j.parent]]).all() and np.isfinite(q_seg_imu[ids[j.child]]).all()):
            continue
        lam = np.where(disturbed[:, ids[j.parent]] | disturbed[:, ids[j.child]], prior, trust_prior)
        delta_d[:, k] = relative_heading_rad(centre_acc_earth(j.parent, j.child), centre_acc_earth(j.child, j.child),
                                             rate_d, tau_s=tau_s, prior=lam)
    return delta_d[np.minimum(np.arange(n) // stride, len(delta_d) - 1)]


def joint_heading_segments(q_earth_seg: np.ndarray, delta_rad: np.ndarray) -> np.ndarray:
    """Segment orientations (N, 13, 4) x,y,z,w (SEGMENTS order) with each child turned about the
    earth's up by the relative headings δ (N, 12) rad accumulated from the hip along its chain,
    R_earth_seg' = R_z(Δ(t)) R_earth_seg R_y,seg(−Δ(0)): the second factor re-calibrates the
    mounting for the heading the sensor had at the T-pose (first sample; the segment frame's y is
    up at the T-pose, gtcapture.frames.R_EARTH_BODY_TPOSE)."""
    q = np.asarray(q_earth_seg, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (len(SEGMENTS), 4) or np.shape(delta_rad) != (len(q), len(PAPER_JOINTS)):
        raise InputError(f"q_earth_seg must be (N, {len(SEGMENTS)}, 4) and delta_rad (N, {len(PAPER_JOINTS)}), "
                         f"got {q.shape} and {np.shape(delta_rad)}")
    total = np.zeros((len(q), len(SEGMENTS)))
    out = q.copy()
    up_seg = R_EARTH_BODY_TPOSE.T @ np.array([0.0, 0.0, 1.0])
    for k, j in enumerate(PAPER_JOINTS):  # parents come before their children
        p, c = SEGMENTS.index(j.parent), SEGMENTS.index(j.child)
        total[:, c] = total[:, p] + delta_rad[:, k]
        left = Rotation.from_rotvec(np.outer(total[:, c], [0.0, 0.0, 1.0])).as_quat()
        right = Rotation.from_rotvec(-total[0, c] * up_seg).as_quat()
        out[:, c] = quat_multiply_xyzw(quat_multiply_xyzw(left, q[:, c]), right[None])
    return out

