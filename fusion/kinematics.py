"""Joint angles from sensor orientations (Xiao & Zarar, Eq. 2).

With the mountings R_seg_imu from the T-pose calibration (fusion/tpose.py), each segment's
orientation is R_earth_seg = R_earth_imu R_seg_imuᵀ, and the joint angle between a parent
segment i and a child segment j is

    R_parent_child = R_seg_i_imu_i R_earth_imu_iᵀ R_earth_imu_j R_seg_j_imu_jᵀ      (Eq. 2)
                   = R_earth_segᵢᵀ R_earth_segⱼ,

which maps child-segment coordinates to parent-segment coordinates (the body model's
convention, gtcapture.body: joint angle = R_world_seg(parent)ᵀ R_world_seg(child)).  The 12
joints are gtcapture.body.PAPER_JOINTS, segments gtcapture.body.SEGMENTS.

Which IMU represents a segment: the paper uses one (``imu_choice="first"``: the first IMU with
role "segment" on it in fusion/garment.json), or a mapping segment → IMU id; as an option
``imu_choice="robust"`` combines every IMU on the segment (both roles) with the chordal L1
(geometric-median) mean of their segment-orientation estimates, by Weiszfeld's iteration in
the quaternion chordal metric (Hartley, Trumpf, Dai, Li, "Rotation averaging", IJCV 103, 2013):
one slipped sensor then moves the estimate far less than it would move an L2 mean.

Euler angles are given in BVH's usual intrinsic Z-X-Y order (scipy "ZXY"), in degrees, only
for tables as in the paper; the rotations are the data.
"""

from __future__ import annotations

import numpy as np

from fusion.garment import Garment
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

EULER_ORDER = "ZXY"  # intrinsic rotations about z, then x, then y (BVH "Zrotation Xrotation Yrotation")
_SEG_INDEX = {name: i for i, name in enumerate(SEGMENTS)}
_PARENT = np.array([_SEG_INDEX[j.parent] for j in PAPER_JOINTS])
_CHILD = np.array([_SEG_INDEX[j.child] for j in PAPER_JOINTS])


def segment_imus(garment: Garment, imu_choice: str | dict[str, int] = "first") -> dict[str, list[int]]:
    """IMU ids representing each of the 13 SEGMENTS.

    imu_choice : "first" → [the first role-"segment" IMU on the segment]; "robust" → every IMU
    on the segment; a dict segment → IMU id overrides "first" for the segments it names.
    """
    out = {}
    for seg in SEGMENTS:
        on_seg = garment.imus_on_segment(seg)
        if not on_seg:
            raise InputError(f"the garment has no IMU on segment {seg}")
        if imu_choice == "robust":
            out[seg] = [m.id for m in on_seg]
        elif imu_choice == "first" or isinstance(imu_choice, dict):
            chosen = imu_choice.get(seg) if isinstance(imu_choice, dict) else None
            if chosen is None:
                chosen = next((m.id for m in on_seg if m.role == "segment"), on_seg[0].id)
            elif chosen not in {m.id for m in on_seg}:
                raise InputError(f"IMU {chosen} is not on segment {seg} (its IMUs: {[m.id for m in on_seg]})")
            out[seg] = [int(chosen)]
        else:
            raise InputError(f'imu_choice must be "first", "robust" or a dict segment → IMU id, got {imu_choice!r}')
    return out


def chordal_l1_mean(q_xyzw: np.ndarray, *, iterations: int = 30, eps: float = 1e-12) -> np.ndarray:
    """Geometric median of K rotations in the quaternion chordal metric, for each of N sets.

    q_xyzw : (N, K, 4) x,y,z,w; NaN members are ignored (a set with none gives NaN).  Returns (N, 4).
    d(q, q_k) = min ‖q ∓ q_k‖ (Hartley et al. 2013, d_quat = 2 sin(θ/4)): start from the
    sign-aligned normalised mean, then Weiszfeld's iteration q ← normalise(Σ w_k s_k q_k),
    w_k = 1 / d(q, q_k), with s_k = sign(q · q_k) re-chosen every step, until no component
    moves by 1e-10 or `iterations` steps.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    ok = np.all(np.isfinite(q), axis=-1)  # (N, K)
    qz = np.where(ok[..., None], q, 0.0)
    first = qz[np.arange(len(q)), np.argmax(ok, axis=1)]  # a valid member per set (zeros if none)
    w = ok.astype(np.float64)
    est = first
    for _ in range(iterations + 1):
        sign = np.where((qz * est[:, None]).sum(axis=-1) < 0.0, -1.0, 1.0)
        aligned = qz * sign[..., None]
        m = (w[..., None] * aligned).sum(axis=1)
        new = m / np.maximum(np.linalg.norm(m, axis=-1, keepdims=True), eps)
        converged = np.max(np.abs(new - est)) < 1e-10
        est = new
        if converged:
            break
        d = np.linalg.norm(aligned - est[:, None], axis=-1)
        w = ok / np.maximum(d, 1e-9)
    est[~ok.any(axis=1)] = np.nan
    return est


def segment_orientations(q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment, *,
                         imu_choice: str | dict[str, int] = "first") -> np.ndarray:
    """Orientation of every segment: R_earth_seg = R_earth_imu R_seg_imuᵀ.

    q_earth_imu : (N, I, 4) x,y,z,w; q_seg_imu : (I, 4) x,y,z,w mountings (calibration).
    Returns q_earth_seg (N, 13, 4) x,y,z,w in SEGMENTS order (NaN where the IMU(s) have none).
    """
    q_earth_imu = np.asarray(q_earth_imu, dtype=np.float64)
    q_seg_imu = np.asarray(q_seg_imu, dtype=np.float64)
    n_imus = len(garment.imus)
    if q_earth_imu.ndim != 3 or q_earth_imu.shape[1:] != (n_imus, 4):
        raise InputError(f"q_earth_imu must be (N, {n_imus}, 4), got {q_earth_imu.shape}")
    if q_seg_imu.shape != (n_imus, 4):
        raise InputError(f"q_seg_imu must be ({n_imus}, 4), got {q_seg_imu.shape}")
    chosen = segment_imus(garment, imu_choice)
    q_imu_seg = quat_conjugate_xyzw(q_seg_imu)
    out = np.empty((len(q_earth_imu), len(SEGMENTS), 4))
    for s, seg in enumerate(SEGMENTS):
        ids = chosen[seg]
        estimates = quat_multiply_xyzw(q_earth_imu[:, ids], q_imu_seg[ids])  # (N, K, 4), NaN stays NaN
        out[:, s] = estimates[:, 0] if len(ids) == 1 else chordal_l1_mean(estimates)
    return out


def joint_rotations(q_earth_seg: np.ndarray) -> np.ndarray:
    """Paper joint angles from segment orientations.

    q_earth_seg : (N, 13, 4) x,y,z,w in SEGMENTS order (any common reference frame).
    Returns q_parent_child (N, 12, 4) x,y,z,w in PAPER_JOINTS order, R_parentᵀ R_child (Eq. 2).
    """
    q = np.asarray(q_earth_seg, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (len(SEGMENTS), 4):
        raise InputError(f"q_earth_seg must be (N, {len(SEGMENTS)}, 4), got {q.shape}")
    return quat_multiply_xyzw(quat_conjugate_xyzw(q[:, _PARENT]), q[:, _CHILD])


def joint_angles(q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment, *,
                 imu_choice: str | dict[str, int] = "first") -> np.ndarray:
    """Eq. (2) for the paper's 12 joints, every sample.

    q_earth_imu : (N, I, 4) x,y,z,w sensor orientations (filter output);
    q_seg_imu : (I, 4) x,y,z,w mountings from the T-pose (`fusion.tpose.calibrate_segments`);
    imu_choice : see `segment_imus`.
    Returns q_parent_child (N, 12, 4) x,y,z,w in PAPER_JOINTS order.
    """
    return joint_rotations(segment_orientations(q_earth_imu, q_seg_imu, garment, imu_choice=imu_choice))
