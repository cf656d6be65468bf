"""Garment sensor synthesis: IMU (accelerometer, gyroscope, magnetometer) and IR proximity
readings from densely sampled body motion, with the garment's sensor displacement.

Kinematics.  The motion is sampled at `knot_rate_hz` (200 Hz); each sensor's world pose
(segment pose ∘ its displaced mounting) is splined there — scipy RotationSpline for the
orientation, CubicSpline for the position — and the splines are evaluated and differentiated
analytically at the sensor rates (760 Hz): no finite differences of video-rate frames.
- accelerometer: specific force a = R_world_imuᵀ (p̈ − g_world), reads +g upward at rest;
- gyroscope: body angular rate ω in the sensor frame (RotationSpline's first derivative, which
  scipy returns in the rotated frame);
- magnetometer: R_world_imuᵀ R_earth_worldᵀ m_earth (+ an optional dipole disturbance), updated
  at 100 Hz and held between updates.

Site.  The paper's studio was at Microsoft Research, Redmond, WA (47.67° N, 122.12° W).  Normal
gravity there from the WGS-84 Somigliana formula, ≈ 9.8076 m/s².  Main field (NOAA WMM2025,
approximate for Redmond in 2025): total intensity ≈ 52.6 µT, inclination ≈ 67.5° (down),
declination ≈ +15.0° (east of true north).  Earth frame = ENU with y = true north.

Sensor model: ST LSM9DS0 (Xiao & Zarar Table I; values from the LSM9DS0 datasheet, DocID024763
Rev 2, Table 3, where given): ranges ±2 g, ±245 °/s, ±2 gauss; sensitivities 0.061 mg/LSB,
8.75 m°/s/LSB, 0.08 mgauss/LSB; gyro rate-noise density 0.03 °/s/√Hz; typical zero-g offset
±60 mg and zero-rate level ±10 °/s (we draw smaller per-sensor residual biases, as after a
factory trim — our assumption, documented in docs/simulator.md); accelerometer noise density
and magnetometer noise are not in the datasheet: 150 µg/√Hz and 0.5 µT RMS are our
assumptions, typical of this class of MEMS sensors.  Noise is white at the output rate
(σ = density · √(rate/2)).

Garment displacement (DisplacementModel): each IMU's mounting R_seg_imu(t), p_seg_imu(t)
departs from the nominal one by three motion-driven terms, all in the segment frame:
1. fabric lag — a backlash (play) between limb and fabric: the sensor stays put until the limb
   has turned by the play angle, then is dragged along; when the limb stops, the sensor stops
   at once, offset by up to the play (hysteresis, paper Sec. IV-A, Fig. 8 discussion);
2. drift — an Ornstein–Uhlenbeck random walk whose driving noise scales with the segment's
   angular speed (faster motion, more slip; paper Fig. 9), mostly a twist of the sleeve about
   the bone, smaller tilts and a slide along the bone;
3. slips — sudden jumps, a Poisson process whose rate grows with the angular speed above a
   threshold, smoothed over ~0.1 s.
Driving noise is shared within a garment piece (hat, jacket, pants, gloves, shoes) with the
correlation exp(−distance / correlation_length_m) between nominal positions, so neighbours on
the same fabric move together (paper Fig. 10).  Amplitudes scale per segment: largest on the
upper limbs, smallest on the hat (paper Fig. 11).
The IR sensors ride with the fabric too (`ir_displacement`): each takes the displacement of
the IMUs on its segment, weighted exp(−distance / correlation_length_m), so its ray starts where
the displaced sensor is and looks where it now looks; the IMUs' own displacement (and every
random draw) is the same with or without IR.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation, RotationSpline

from fusion.garment import Garment
from fusion.samples import GarmentSamples
from gtcapture.body import (
    JOINT_NAMES,
    PAPER_JOINTS,
    SEGMENTS,
    BodyDimensions,
    body_pose_world,
    paper_joint_rotations,
    segment_bones_m,
    tpose_positions,
)
from gtcapture.errors import InputError
from gtcapture.frames import R_EARTH_BODY_TPOSE
from gtcapture.sim.motion import Motion

_DEG = np.pi / 180.0
_IDX = {name: i for i, name in enumerate(JOINT_NAMES)}


def normal_gravity_mps2(latitude_deg: float) -> float:
    """WGS-84 normal gravity on the ellipsoid (Somigliana formula, NIMA TR8350.2 Eq. 4-1)."""
    s2 = np.sin(np.radians(latitude_deg)) ** 2
    return float(9.7803253359 * (1.0 + 0.00193185265241 * s2) / np.sqrt(1.0 - 0.00669437999013 * s2))


@dataclass(frozen=True)
class Site:
    """Gravity and geomagnetic field of the studio.  Defaults: Redmond, WA (see module docstring)."""

    latitude_deg: float = 47.67
    field_total_uT: float = 52.6
    inclination_deg: float = 67.5
    declination_deg: float = 15.0

    @property
    def gravity_mps2(self) -> float:
        return normal_gravity_mps2(self.latitude_deg)

    @property
    def m_earth_uT(self) -> np.ndarray:
        """(3,) field in ENU, µT: horizontal part points to magnetic north, vertical part down."""
        inc, dec = np.radians(self.inclination_deg), np.radians(self.declination_deg)
        h = self.field_total_uT * np.cos(inc)
        return np.array([h * np.sin(dec), h * np.cos(dec), -self.field_total_uT * np.sin(inc)])


@dataclass(frozen=True)
class MagneticDipole:
    """A local disturbance: a magnetic dipole (steel furniture, a rack) at position_world_m (3,)
    with moment_Am2 (3,) in the world frame.  B = μ0/4π · (3 r̂(m·r̂) − m) / r³."""

    position_world_m: tuple[float, float, float]
    moment_Am2: tuple[float, float, float]

    def field_world_uT(self, p_world_m: np.ndarray) -> np.ndarray:
        r = np.asarray(p_world_m) - np.asarray(self.position_world_m)
        d = np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 0.05)
        rh = r / d
        m = np.asarray(self.moment_Am2, float)
        return 1e-7 * (3.0 * rh * (rh @ m)[..., None] - m) / d**3 * 1e6


@dataclass(frozen=True)
class ImuNoiseModel:
    """LSM9DS0 error model (module docstring).  Units: g, °/s, gauss as in the datasheet."""

    acc_range_g: float = 2.0
    gyr_range_dps: float = 245.0
    mag_range_gauss: float = 2.0
    acc_lsb_mg: float = 0.061
    gyr_lsb_mdps: float = 8.75
    mag_lsb_mgauss: float = 0.08
    gyr_noise_dps_rthz: float = 0.03
    acc_noise_ug_rthz: float = 150.0
    mag_noise_uT: float = 0.5
    gyr_bias_sigma_dps: float = 0.5
    acc_bias_sigma_mg: float = 20.0
    mag_bias_sigma_uT: float = 1.0


@dataclass(frozen=True)
class DisplacementModel:
    """Garment displacement parameters (module docstring; tuned in docs/simulator.md).

    segment_gain : per segment, multiplies every displacement term.
    play_twist_deg / play_tilt_deg : backlash about the bone / perpendicular to it, at gain 1;
        each sensor's play is drawn within ×(1 ± play_spread) per axis.
    drift_twist / drift_tilt : OU driving noise, °/√s at drive 1; drift_slide_m: m/√s.
    drift_tau_s : OU relaxation time; drift_smooth_s: time constant smoothing the creep.  drive = drive_rest + min(|ω_segment| / drive_ref_dps, drive_cap) ** drive_exponent
        (+ the coupling term below): sub-linear, so fast punches do not tear the garment apart.
    slip_rate_hz : Poisson rate per unit of drive above slip_threshold; slip_twist_deg,
        slip_tilt_deg: σ of a jump; slip_smooth_s: time constant of the jump's onset.
    correlation_length_m : within-piece correlation length of the driving noise.
    coupling, coupling_length_m : a sensor's drive also gets `coupling` × the exp(−d/ℓ)-weighted
        mean drive of the other sensors of its piece (the fabric pulls on its neighbours).
    """

    segment_gain: dict[str, float] = field(default_factory=lambda: {
        "Head": 0.1, "MiddleSpine": 0.2, "Hip": 0.25,
        "LShoulder": 1.0, "RShoulder": 1.0, "LForearm": 1.0, "RForearm": 1.0, "LHand": 0.4, "RHand": 0.4,
        "LThigh": 0.4, "RThigh": 0.4, "LShin": 0.4, "RShin": 0.4, "LFoot": 0.15, "RFoot": 0.15,
    })
    play_twist_deg: float = 20.0
    play_tilt_deg: float = 13.0
    play_spread: float = 0.5
    drift_twist: float = 8.0
    drift_tilt: float = 3.5
    drift_slide_m: float = 0.004
    drift_tau_s: float = 10.0
    drive_rest: float = 0.3
    drive_exponent: float = 0.7
    drive_cap: float = 2.0
    drive_ref_dps: float = 90.0
    slip_rate_hz: float = 0.3
    slip_threshold: float = 1.2
    slip_twist_deg: float = 12.0
    slip_tilt_deg: float = 4.0
    slip_smooth_s: float = 0.08
    drift_smooth_s: float = 0.4
    correlation_length_m: float = 0.15
    coupling: float = 1.0
    coupling_length_m: float = 0.5


@dataclass
class GarmentTruth:
    """What the garment really did, on true time.

    samples, clean : GarmentSamples as the sensors read them / without noise, bias, quantisation
        and saturation.
    t_s : (M,) truth time grid (truth_rate_hz); q_world_seg (M, 13, 4) in SEGMENTS order,
    q_world_imu (M, I, 4), q_seg_imu (M, I, 4) xyzw; p_seg_imu_m (M, I, 3);
    q_parent_child (M, 12, 4) in PAPER_JOINTS order.  R_earth_world (3, 3).
    p_seg_ir_m (M, R, 3) m, dir_seg_ir (M, R, 3) unit: each IR sensor's place and look direction
    in its segment's frame (displaced with its fabric).
    """

    samples: GarmentSamples
    clean: GarmentSamples
    t_s: np.ndarray
    q_world_seg: np.ndarray
    q_world_imu: np.ndarray
    q_seg_imu: np.ndarray
    p_seg_imu_m: np.ndarray
    q_parent_child: np.ndarray
    R_earth_world: np.ndarray
    bias: dict
    p_seg_ir_m: np.ndarray
    dir_seg_ir: np.ndarray


def _local_bases(garment: Garment, dims: BodyDimensions) -> np.ndarray:
    """(I, 3, 3) columns (bone axis u, a, b) in each IMU's segment frame."""
    bones = segment_bones_m(dims)
    out = []
    for m in garment.imus:
        u = bones[m.segment] / np.linalg.norm(bones[m.segment])
        a = np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.cross(u, [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        out.append(np.column_stack([u, a, np.cross(u, a)]))
    return np.array(out)


def _nominal_world_tpose(garment: Garment, dims: BodyDimensions) -> tuple[np.ndarray, np.ndarray]:
    """(I, 3) nominal IMU positions at the T-pose, world metres, and (I,) garment piece names."""
    tpose = tpose_positions(dims)
    pos = np.array([tpose[_IDX[m.segment]] for m in garment.imus]) + garment.nominal_positions_seg(dims)
    piece = {c.id: c.piece for c in garment.cpus}
    return pos, np.array([piece[m.cpu] for m in garment.imus])


def _piece_weights(garment: Garment, dims: BodyDimensions, length_m: float) -> np.ndarray:
    """(I, I) row-normalised exp(−d/ℓ) weights among the OTHER sensors of the same piece."""
    pos, pieces = _nominal_world_tpose(garment, dims)
    return _exp_weights(pos, pos, length_m, (pieces[:, None] == pieces[None]) & ~np.eye(len(pos), dtype=bool))


def _exp_weights(p_a_m: np.ndarray, p_b_m: np.ndarray, length_m: float, mask: np.ndarray) -> np.ndarray:
    """(A, B) weights exp(−d/ℓ) of the distance d (m) between points p_a_m (A, 3) and p_b_m (B, 3)
    where mask (A, B) is true, each row summing to 1 (a row without a true entry stays 0)."""
    W = np.exp(-np.linalg.norm(p_a_m[:, None] - p_b_m[None], axis=-1) / length_m) * mask
    s = W.sum(axis=1, keepdims=True)
    return np.divide(W, s, out=np.zeros_like(W), where=s > 0)


def _piece_cholesky(garment: Garment, dims: BodyDimensions, length_m: float) -> np.ndarray:
    """(I, I) mixing matrix L (block-diagonal by garment piece) with L Lᵀ = exp(−d/ℓ) within a piece."""
    pos, pieces = _nominal_world_tpose(garment, dims)
    n = len(garment.imus)
    L = np.zeros((n, n))
    for p in np.unique(pieces):
        idx = np.flatnonzero(pieces == p)
        d = np.linalg.norm(pos[idx, None] - pos[None, idx], axis=-1)
        C = np.exp(-d / length_m) + 1e-9 * np.eye(len(idx))
        L[np.ix_(idx, idx)] = np.linalg.cholesky(C)
    return L


def displacement_states(t_s: np.ndarray, R_world_joint: np.ndarray, garment: Garment, dims: BodyDimensions,
                        model: DisplacementModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Every IMU's displacement on a uniform time grid, in its segment's local basis (bone u, a, b;
    `_local_bases`): the three terms of the module docstring.

    t_s : (N,) uniform, s.  R_world_joint : (N, J, 3, 3) body-model joint orientations.
    Returns disp_local (N, I, 3) rad, rotation vector (twist about u, tilts about a and b), and
    slide_m (N, I) m along the bone.
    """
    n, n_imu = len(t_s), len(garment.imus)
    dt = float(t_s[1] - t_s[0])
    seg = np.array([_IDX[m.segment] for m in garment.imus])
    gain = np.array([model.segment_gain.get(m.segment, 1.0) for m in garment.imus])
    B = _local_bases(garment, dims)
    L = _piece_cholesky(garment, dims, model.correlation_length_m)
    # segment increments over each step, in the segment frame: R_{n}ᵀ R_{n−1}
    R_seg = R_world_joint[:, seg]  # (N, I, 3, 3)
    step = np.swapaxes(R_seg[1:], -1, -2) @ R_seg[:-1]
    step_rv = np.concatenate([np.zeros((1, n_imu, 3)),
                              Rotation.from_matrix(step.reshape(-1, 3, 3)).as_rotvec().reshape(n - 1, n_imu, 3)])
    omega_dps = np.linalg.norm(step_rv, axis=-1) / dt / _DEG
    # the fabric carries motion across a piece: each sensor also feels its neighbours' drive
    W = _piece_weights(garment, dims, model.coupling_length_m)
    own = np.minimum(omega_dps / model.drive_ref_dps, model.drive_cap) ** model.drive_exponent
    drive = model.drive_rest + own + model.coupling * own @ W.T  # (N, I)
    step_local = np.einsum("kji,nkj->nki", B, step_rv)  # in (u, a, b)

    # 1. fabric lag: backlash in the local basis, a box of half-widths (twist, tilt, tilt)
    # each sensor's play differs (how tight the fabric sits there), so neighbours do not lag alike
    play = (np.outer(gain, [model.play_twist_deg, model.play_tilt_deg, model.play_tilt_deg]) * _DEG
            * rng.uniform(1.0 - model.play_spread, 1.0 + model.play_spread, (n_imu, 3)))
    lag = np.zeros((n, n_imu, 3))
    e = np.zeros((n_imu, 3))
    for i in range(1, n):  # sequential by nature (hysteresis); vectorised over sensors
        e = np.clip(e + step_local[i], -play, play)
        lag[i] = e

    # 2. drift (OU, motion-driven) and 3. slips, with within-piece correlated driving noise
    sig = np.array([model.drift_twist * _DEG, model.drift_tilt * _DEG, model.drift_tilt * _DEG, model.drift_slide_m])
    xi = rng.standard_normal((n, 4, n_imu)) @ L.T  # (N, 4, I), correlated across sensors
    incr = np.sqrt(dt) * sig[None, :, None] * xi * (gain * drive)[:, None, :]
    p_slip = model.slip_rate_hz * np.clip(drive - model.slip_threshold, 0.0, None) * dt * gain
    events = rng.random((n, n_imu)) < p_slip
    jumps = rng.standard_normal((n, 4, n_imu)) * np.array(
        [model.slip_twist_deg * _DEG, model.slip_tilt_deg * _DEG, model.slip_tilt_deg * _DEG, 0.0])[None, :, None]
    C = L @ L.T
    slips = np.einsum("nci,ik->nck", jumps * events[:, None, :], C) * gain[None, None, :]
    a = 1.0 - dt / model.drift_tau_s
    drift = np.zeros_like(incr)
    # both relax with drift_tau_s (OU); the creep is smoothed over drift_smooth_s, a slip's onset
    # over slip_smooth_s (critically damped 2nd order), so the sensor moves, never teleports
    for part, smooth_s in ((incr, model.drift_smooth_s), (slips, model.slip_smooth_s)):
        b = np.exp(-dt / smooth_s)
        ou = lfilter([1.0], [1.0, -a], part, axis=0)
        drift += lfilter([(1.0 - b) ** 2], [1.0, -2.0 * b, b * b], ou, axis=0)
    drift = np.swapaxes(drift, 1, 2)  # (N, I, 4)

    return lag + drift[..., :3], drift[..., 3]


def _displaced(disp_local: np.ndarray, slide_m: np.ndarray, B: np.ndarray, p0_seg_m: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The displacement (N, K, 3) rad and slide (N, K) m of K sensors with local bases B (K, 3, 3)
    and nominal positions p0_seg_m (K, 3) → R_disp (N, K, 3, 3), the rotation of the sensor in
    its segment's frame, and its position p_seg_m (N, K, 3): the fabric turns about the bone
    with the twist and slides along it."""
    n, k = slide_m.shape
    disp_seg = np.einsum("kij,nkj->nki", B, disp_local)
    R_disp = Rotation.from_rotvec(disp_seg.reshape(-1, 3)).as_matrix().reshape(n, k, 3, 3)
    u = B[:, :, 0]
    R_twist = Rotation.from_rotvec((disp_local[..., 0:1] * u[None]).reshape(-1, 3)).as_matrix().reshape(n, k, 3, 3)
    return R_disp, np.einsum("nkij,kj->nki", R_twist, p0_seg_m) + slide_m[..., None] * u[None]


def garment_displacement(t_s: np.ndarray, R_world_joint: np.ndarray, garment: Garment, dims: BodyDimensions,
                         model: DisplacementModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Displaced IMU mountings on a uniform time grid (`displacement_states`).

    t_s : (N,) uniform, s.  R_world_joint : (N, J, 3, 3) body-model joint orientations.
    Returns R_seg_imu (N, I, 3, 3) and p_seg_imu_m (N, I, 3).
    """
    return imu_mountings(*displacement_states(t_s, R_world_joint, garment, dims, model, rng), garment, dims)


def imu_mountings(disp_local: np.ndarray, slide_m: np.ndarray, garment: Garment, dims: BodyDimensions
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The IMUs' displaced mountings R_seg_imu (N, I, 3, 3) and p_seg_imu_m (N, I, 3) from their
    displacement disp_local (N, I, 3) rad and slide_m (N, I) m (`displacement_states`)."""
    R_disp, p = _displaced(disp_local, slide_m, _local_bases(garment, dims), garment.nominal_positions_seg(dims))
    return R_disp @ np.array([m.R_seg_imu for m in garment.imus]), p


def ir_weights(garment: Garment, dims: BodyDimensions, length_m: float) -> np.ndarray:
    """(R, I) weights of the IMUs whose displacement each IR sensor shares: the IMUs on its own
    segment, exp(−d/ℓ) of the nominal distance d, rows summing to 1 (a segment without IMUs
    gives a zero row: that sensor stays at its nominal mounting)."""
    p_imu, p_ir = garment.nominal_positions_seg(dims), garment.nominal_ir_positions_seg(dims)
    same = np.array([[m.segment == s.segment for m in garment.imus] for s in garment.ir_sensors])
    return _exp_weights(p_ir, p_imu, length_m, same)


def ir_displacement(disp_local: np.ndarray, slide_m: np.ndarray, garment: Garment, dims: BodyDimensions,
                    model: DisplacementModel) -> tuple[np.ndarray, np.ndarray]:
    """The IR sensors ride with the fabric they are sewn on: each takes the displacement of the
    IMUs on its segment (`ir_weights`, the within-piece correlation length), interpolated at its
    own place, and is turned, twisted and slid by it as an IMU is (`_displaced`).

    disp_local (N, I, 3) rad, slide_m (N, I) m: the IMUs' (`displacement_states`).  Returns the
    sensors' positions p_seg_ir_m (N, R, 3) m and look directions dir_seg_ir (N, R, 3) (unit),
    each in its segment's frame."""
    W = ir_weights(garment, dims, model.correlation_length_m)
    B_imu = _local_bases(garment, dims)
    # the IMUs of one segment share its local basis: the IR sensor's is theirs
    first = np.argmax(W > 0, axis=1)
    B = np.where(W.any(axis=1)[:, None, None], B_imu[first], np.eye(3))
    R_disp, p = _displaced(np.einsum("ri,nic->nrc", W, disp_local), slide_m @ W.T, B,
                           garment.nominal_ir_positions_seg(dims))
    return p, np.einsum("nrij,rj->nri", R_disp, garment.ir_directions_seg())


def _quantise_saturate(x: np.ndarray, lsb: float, full_scale: float) -> np.ndarray:
    """Round to whole LSB counts and saturate at the last whole count inside ±full_scale."""
    max_count = np.floor(full_scale / lsb)
    return np.clip(np.round(x / lsb), -max_count, max_count) * lsb


@dataclass(frozen=True)
class _MountedImus:
    """The garment's sensors moving with the body, on the knot grid t_knot (K,) s: seg (I,) the
    joint index each IMU rides on, p_seg_imu (K, I, 3) m, their world orientation as rotation
    splines (one per IMU) and their world position as one cubic spline of (K, 3·I); the IR
    sensors' places p_seg_ir (K, R, 3) m and look directions dir_seg_ir (K, R, 3), each in its
    segment's frame."""

    t_knot: np.ndarray
    seg: np.ndarray
    p_seg_imu: np.ndarray
    rotation: list[RotationSpline]
    position: CubicSpline
    p_seg_ir: np.ndarray
    dir_seg_ir: np.ndarray

    def R_world_imu(self, t_s: np.ndarray) -> np.ndarray:
        """(N, I, 3, 3) world orientation of every IMU at times t_s (N,)."""
        return np.stack([sp(t_s).as_matrix() for sp in self.rotation], axis=1)

    def p_world_imu(self, t_s: np.ndarray, derivative: int = 0) -> np.ndarray:
        """(N, I, 3) world position (m) of every IMU, or its derivative (m/s^derivative)."""
        return self.position(t_s, derivative).reshape(len(t_s), len(self.seg), 3)

    def ir_mountings(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The IR sensors' places (N, R, 3) m and unit look directions (N, R, 3) at times t_s (N,),
        linear between knots."""
        def at(x):
            flat = x.reshape(len(self.t_knot), -1)
            return np.stack([np.interp(t_s, self.t_knot, c) for c in flat.T], axis=-1).reshape(len(t_s), *x.shape[1:])

        d = at(self.dir_seg_ir)
        return at(self.p_seg_ir), d / np.linalg.norm(d, axis=-1, keepdims=True)


def _mount_imus(motion: Motion, garment: Garment, displacement: DisplacementModel | None, rng: np.random.Generator,
                knot_rate_hz: float) -> _MountedImus:
    """Step 1: pose the body on a knot grid, displace the mountings (the IR sensors' with their
    fabric's), spline the IMUs' world motion."""
    t_knot = np.arange(0.0, motion.duration_s + 0.5 / knot_rate_hz, 1.0 / knot_rate_hz)
    root, R_local = motion.pose(t_knot)
    p_joint, R_joint = body_pose_world(motion.dims, root, R_local)
    seg = np.array([_IDX[m.segment] for m in garment.imus])
    n_imu, n_ir, n = len(seg), len(garment.ir_sensors), len(t_knot)
    if displacement is None:
        R_seg_imu = np.broadcast_to(np.array([m.R_seg_imu for m in garment.imus]), (n, n_imu, 3, 3))
        p_seg_imu = np.broadcast_to(garment.nominal_positions_seg(motion.dims), (n, n_imu, 3))
        p_seg_ir = np.broadcast_to(garment.nominal_ir_positions_seg(motion.dims), (n, n_ir, 3))
        dir_seg_ir = np.broadcast_to(garment.ir_directions_seg(), (n, n_ir, 3))
    else:
        disp_local, slide_m = displacement_states(t_knot, R_joint, garment, motion.dims, displacement, rng)
        R_seg_imu, p_seg_imu = imu_mountings(disp_local, slide_m, garment, motion.dims)
        p_seg_ir, dir_seg_ir = ir_displacement(disp_local, slide_m, garment, motion.dims, displacement)
    R_world_imu = R_joint[:, seg] @ R_seg_imu
    p_world_imu = p_joint[:, seg] + np.einsum("nkij,nkj->nki", R_joint[:, seg], p_seg_imu)
    rotation = [RotationSpline(t_knot, Rotation.from_matrix(R_world_imu[:, k])) for k in range(n_imu)]
    position = CubicSpline(t_knot, p_world_imu.reshape(len(t_knot), -1), axis=0)
    return _MountedImus(t_knot, seg, p_seg_imu, rotation, position, p_seg_ir, dir_seg_ir)


def _clean_samples(motion: Motion, garment: Garment, imus: _MountedImus, site: Site, dipole: MagneticDipole | None,
                   ir_distance) -> tuple[GarmentSamples, np.ndarray, np.ndarray]:
    """Step 2: what ideal sensors read: specific force and angular rate at the IMU rate, the
    magnetic field at its own update rate (held in between), IR distances at theirs.
    Returns the clean samples, the field at each magnetometer update (U, I, 3) µT and, per IMU
    sample, the index (N,) of the update it holds."""
    n_imu = len(imus.seg)
    t = np.arange(0.0, motion.duration_s, 1.0 / garment.rates_hz["gyr"])
    R_wi = imus.R_world_imu(t)  # (N, I, 3, 3)
    gyr = np.stack([sp(t, 1) for sp in imus.rotation], axis=1)  # rad/s in imu frame
    g_world = np.array([0.0, -site.gravity_mps2, 0.0])
    acc = np.einsum("nkji,nkj->nki", R_wi, imus.p_world_imu(t, 2) - g_world)

    t_mag = np.arange(0.0, motion.duration_s, 1.0 / garment.rates_hz["mag"])
    m_world = np.broadcast_to(R_EARTH_BODY_TPOSE.T @ site.m_earth_uT, (len(t_mag), n_imu, 3)).copy()
    if dipole is not None:
        m_world += dipole.field_world_uT(imus.p_world_imu(t_mag))
    mag_at_update = np.einsum("nkji,nkj->nki", imus.R_world_imu(t_mag), m_world)
    held = np.clip(np.searchsorted(t_mag, t + 1e-12, side="right") - 1, 0, len(t_mag) - 1)

    t_ir = np.arange(0.0, motion.duration_s, 1.0 / garment.rates_hz["ir"])
    if ir_distance is None:
        ir_mm = np.full((len(t_ir), len(garment.ir_sensors)), np.nan)
    else:
        root_ir, R_local_ir = motion.pose(t_ir)
        p_ir, R_ir = body_pose_world(motion.dims, root_ir, R_local_ir)
        ir_mm = ir_distance(t_ir, R_ir, p_ir, *imus.ir_mountings(t_ir))
    clean = GarmentSamples(t, acc, gyr, mag_at_update[held], np.ones((len(t), n_imu), bool), t_ir, ir_mm,
                           np.isfinite(ir_mm))
    return clean, mag_at_update, held


def _sensor_readings(clean: GarmentSamples, mag_at_update: np.ndarray, held: np.ndarray, noise: ImuNoiseModel,
                     rate_hz: float, rng: np.random.Generator) -> tuple[GarmentSamples, dict]:
    """Step 3: the LSM9DS0's readings: per-sensor bias, white noise (density × √(rate/2)),
    quantisation and saturation; IR rounded to 1 mm.  Returns the samples and the biases."""
    n_imu = clean.acc_mps2.shape[1]
    g0 = 9.80665  # datasheet units: 1 g = standard gravity (ISO 80000-3)
    acc_bias = rng.normal(0.0, noise.acc_bias_sigma_mg * 1e-3 * g0, (n_imu, 3))
    gyr_bias = rng.normal(0.0, noise.gyr_bias_sigma_dps * _DEG, (n_imu, 3))
    mag_bias = rng.normal(0.0, noise.mag_bias_sigma_uT, (n_imu, 3))
    acc_sigma = noise.acc_noise_ug_rthz * 1e-6 * g0 * np.sqrt(rate_hz / 2.0)
    gyr_sigma = noise.gyr_noise_dps_rthz * _DEG * np.sqrt(rate_hz / 2.0)
    acc_n = clean.acc_mps2 + acc_bias + rng.normal(0.0, acc_sigma, clean.acc_mps2.shape)
    gyr_n = clean.gyr_radps + gyr_bias + rng.normal(0.0, gyr_sigma, clean.gyr_radps.shape)
    mag_n = (mag_at_update + mag_bias + rng.normal(0.0, noise.mag_noise_uT, mag_at_update.shape))[held]
    acc_n = _quantise_saturate(acc_n, noise.acc_lsb_mg * 1e-3 * g0, noise.acc_range_g * g0)
    gyr_n = _quantise_saturate(gyr_n, noise.gyr_lsb_mdps * 1e-3 * _DEG, noise.gyr_range_dps * _DEG)
    mag_n = _quantise_saturate(mag_n, noise.mag_lsb_mgauss * 0.1, noise.mag_range_gauss * 100.0)  # 1 mgauss = 0.1 µT
    ir_n = np.where(clean.ir_valid, np.round(clean.ir_mm), np.nan)
    samples = GarmentSamples(clean.t_s, acc_n, gyr_n, mag_n, clean.valid, clean.ir_t_s, ir_n, clean.ir_valid)
    return samples, {"acc_mps2": acc_bias, "gyr_radps": gyr_bias, "mag_uT": mag_bias}


def _xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (…, 3, 3) → quaternions (…, 4) x, y, z, w."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))


def simulate_garment(motion: Motion, garment: Garment, rng: np.random.Generator, *,
                     displacement: DisplacementModel | None = DisplacementModel(),
                     noise: ImuNoiseModel = ImuNoiseModel(), site: Site = Site(),
                     dipole: MagneticDipole | None = None, knot_rate_hz: float = 200.0,
                     truth_rate_hz: float = 100.0, ir_distance=None) -> GarmentTruth:
    """Synthesise every garment sensor over the whole motion.

    displacement : None → sensors rigidly at their nominal mountings.
    ir_distance : callable(t_s (M,), R_world_joint (M, J, 3, 3), p_world_joint (M, J, 3),
        p_seg_ir_m (M, R, 3), dir_seg_ir (M, R, 3)) → ir_mm (M, R) float (NaN = nothing in
        range), e.g. an `IrRayCaster`; it is given each IR sensor's displaced place and look
        direction in its segment's frame (`ir_displacement`).  None → no IR readings (all NaN,
        invalid).
    Steps: mount the IMUs on the moving body, the clean readings, the noisy readings, and the
    truth on the truth_rate_hz grid.
    """
    if motion.duration_s < 1.0:
        raise InputError(f"motion too short to simulate ({motion.duration_s:.2f} s < 1 s)")
    imus = _mount_imus(motion, garment, displacement, rng, knot_rate_hz)
    clean, mag_at_update, held = _clean_samples(motion, garment, imus, site, dipole, ir_distance)
    samples, bias = _sensor_readings(clean, mag_at_update, held, noise, garment.rates_hz["gyr"], rng)

    # Step 4: truth on a coarser grid
    t_tr = np.arange(0.0, motion.duration_s, 1.0 / truth_rate_hz)
    root_tr, R_local_tr = motion.pose(t_tr)
    _, R_joint_tr = body_pose_world(motion.dims, root_tr, R_local_tr)
    R_wi_tr = imus.R_world_imu(t_tr)
    R_si_tr = np.swapaxes(R_joint_tr[:, imus.seg], -1, -2) @ R_wi_tr
    p_si_tr = CubicSpline(imus.t_knot, imus.p_seg_imu.reshape(len(imus.t_knot), -1), axis=0)(t_tr)
    R_ws = R_joint_tr[:, np.array([_IDX[s] for s in SEGMENTS])]
    return GarmentTruth(samples, clean, t_tr, _xyzw(R_ws), _xyzw(R_wi_tr), _xyzw(R_si_tr),
                        p_si_tr.reshape(len(t_tr), len(imus.seg), 3), _xyzw(paper_joint_rotations(R_ws, SEGMENTS)),
                        R_EARTH_BODY_TPOSE.copy(), bias, *imus.ir_mountings(t_tr))


def baseline_segment_orientations(truth: GarmentTruth, garment: Garment, *,
                                  calib_window_s: tuple[float, float] = (1.0, 2.5),
                                  imu_of_segment: dict[str, int] | None = None) -> np.ndarray:
    """The segment orientations R_world_seg (M, 13, 3, 3), SEGMENTS order, on truth.t_s, that the
    paper's baseline (T-pose calibration, one IMU per segment) gets from PERFECT orientation
    filters: R_world_imu(t) R_seg_imuᵀ with R_seg_imu = R_world_imu at the T-pose (mean over
    calib_window_s, every segment taken as world-aligned there).
    imu_of_segment : segment → IMU id; default: the first IMU with role "segment" on the segment.
    """
    if imu_of_segment is None:
        imu_of_segment = {s: next(m.id for m in garment.imus if m.segment == s and m.role == "segment")
                          for s in SEGMENTS}
    ids = [imu_of_segment[s] for s in SEGMENTS]
    R_wi = Rotation.from_quat(truth.q_world_imu[:, ids].reshape(-1, 4)).as_matrix().reshape(-1, len(ids), 3, 3)
    win = (truth.t_s >= calib_window_s[0]) & (truth.t_s <= calib_window_s[1])
    R_cal = np.array([Rotation.from_matrix(R_wi[win, k]).mean().as_matrix() for k in range(len(ids))])
    return R_wi @ np.swapaxes(R_cal, -1, -2)[None]


def segment_joint_errors(truth: GarmentTruth, R_world_seg: np.ndarray, *, after_s: float,
                         euler_order: str = "ZXY") -> dict:
    """Eq. 2's joint angles from segment orientations R_world_seg (M, 13, 3, 3) on truth.t_s
    against the true ones: {joint name: {"euler_norm_deg": mean ‖Euler(R_trueᵀ R_est)‖,
    "geodesic_deg": mean angle}} over the samples after after_s."""
    est = paper_joint_rotations(R_world_seg, SEGMENTS)
    true = Rotation.from_quat(truth.q_parent_child.reshape(-1, 4)).as_matrix().reshape(est.shape)
    after = truth.t_s > after_s
    err = Rotation.from_matrix((np.swapaxes(true, -1, -2) @ est)[after].reshape(-1, 3, 3))
    eul = np.linalg.norm(err.as_euler(euler_order, degrees=True), axis=-1).reshape(-1, len(PAPER_JOINTS))
    geo = np.degrees(err.magnitude()).reshape(-1, len(PAPER_JOINTS))
    return {j.name: {"euler_norm_deg": float(eul[:, i].mean()), "geodesic_deg": float(geo[:, i].mean())}
            for i, j in enumerate(PAPER_JOINTS)}


def baseline_joint_errors(truth: GarmentTruth, garment: Garment, *, calib_window_s: tuple[float, float] = (1.0, 2.5),
                          imu_of_segment: dict[str, int] | None = None, euler_order: str = "ZXY") -> dict:
    """The error the paper's baseline (T-pose calibration, one IMU per segment, Eq. 2) would make
    with PERFECT orientation filters (`baseline_segment_orientations`): it isolates the
    garment-displacement error.  Returns `segment_joint_errors` over the samples after the
    calibration window.
    """
    R_ws_est = baseline_segment_orientations(truth, garment, calib_window_s=calib_window_s,
                                             imu_of_segment=imu_of_segment)
    return segment_joint_errors(truth, R_ws_est, after_s=calib_window_s[1], euler_order=euler_order)
