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
the chordal metric (Hartley, Trumpf, Dai, Li, "Rotation averaging", IJCV 103, 2013, Sec. 6):
one slipped sensor then moves the estimate far less than it would move an L2 mean.

Euler angles are given in BVH's usual intrinsic Z-X-Y order (scipy "ZXY"), in degrees, only
for tables as in the paper; the rotations are the data.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import InputError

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


def chordal_l1_mean(R: np.ndarray, *, iterations: int = 20, eps: float = 1e-9) -> np.ndarray:
    """Geometric median in the chordal metric of K rotations, for each of N sets.

    R : (N, K, 3, 3), NaN entries ignored (a set with none gives NaN).  Returns (N, 3, 3).
    Weiszfeld: start from the chordal L2 mean (SVD projection of the arithmetic mean), then
    repeat M = Σ w_k R_k / Σ w_k with w_k = 1 / ‖R − R_k‖_F, projected back onto SO(3).
    """
    R = np.asarray(R, dtype=np.float64)
    ok = np.all(np.isfinite(R), axis=(-2, -1))  # (N, K)
    Rz = np.where(ok[..., None, None], R, 0.0)
    w = ok.astype(np.float64)
    est = _project_so3(np.einsum("nk,nkij->nij", w, Rz))
    for _ in range(iterations):
        d = np.linalg.norm(Rz - est[:, None], axis=(-2, -1))
        w = ok / np.maximum(d, eps)
        est = _project_so3(np.einsum("nk,nkij->nij", w, Rz))
    est[~ok.any(axis=1)] = np.nan
    return est


def _project_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to each M (N, 3, 3): U diag(1, 1, det(U Vᵀ)) Vᵀ."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    return U @ (np.concatenate([np.ones(M.shape[:-2] + (2,)), d[..., None]], axis=-1)[..., None] * Vt)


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
    n = len(q_earth_imu)
    out = np.full((n, len(SEGMENTS), 4), np.nan)
    for s, seg in enumerate(SEGMENTS):
        ids = chosen[seg]
        if len(ids) == 1:
            out[:, s] = _compose_masked(q_earth_imu[:, ids[0]], Rotation.from_quat(q_seg_imu[ids[0]]).inv())
        else:
            R = np.stack([_as_matrix_masked(_compose_masked(q_earth_imu[:, k], Rotation.from_quat(q_seg_imu[k]).inv()))
                          for k in ids], axis=1)
            out[:, s] = _as_quat_masked(chordal_l1_mean(R))
    return out


def joint_rotations(q_earth_seg: np.ndarray) -> np.ndarray:
    """Paper joint angles from segment orientations.

    q_earth_seg : (N, 13, 4) x,y,z,w in SEGMENTS order (any common reference frame).
    Returns q_parent_child (N, 12, 4) x,y,z,w in PAPER_JOINTS order, R_parentᵀ R_child (Eq. 2).
    """
    q = np.asarray(q_earth_seg, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (len(SEGMENTS), 4):
        raise InputError(f"q_earth_seg must be (N, {len(SEGMENTS)}, 4), got {q.shape}")
    qp, qc = q[:, _PARENT].reshape(-1, 4), q[:, _CHILD].reshape(-1, 4)
    out = np.full(qp.shape, np.nan)
    ok = np.all(np.isfinite(qp), axis=1) & np.all(np.isfinite(qc), axis=1)
    out[ok] = (Rotation.from_quat(qp[ok]).inv() * Rotation.from_quat(qc[ok])).as_quat()
    return out.reshape(len(q), len(PAPER_JOINTS), 4)


def joint_angles(q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment, *,
                 imu_choice: str | dict[str, int] = "first") -> np.ndarray:
    """Eq. (2) for the paper's 12 joints, every sample.

    q_earth_imu : (N, I, 4) x,y,z,w sensor orientations (filter output);
    q_seg_imu : (I, 4) x,y,z,w mountings from the T-pose (`fusion.tpose.calibrate_segments`);
    imu_choice : see `segment_imus`.
    Returns q_parent_child (N, 12, 4) x,y,z,w in PAPER_JOINTS order.
    """
    return joint_rotations(segment_orientations(q_earth_imu, q_seg_imu, garment, imu_choice=imu_choice))


def euler_angles_deg(q: np.ndarray, order: str = EULER_ORDER) -> np.ndarray:
    """(…, 4) x,y,z,w → (…, 3) Euler angles in degrees, scipy `order` (default intrinsic ZXY);
    NaN stays NaN."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    out = np.full((len(flat), 3), np.nan)
    ok = np.all(np.isfinite(flat), axis=1)
    out[ok] = Rotation.from_quat(flat[ok]).as_euler(order, degrees=True)
    return out.reshape(q.shape[:-1] + (3,))


def _compose_masked(q_a: np.ndarray, rot_b: Rotation) -> np.ndarray:
    """(N, 4) x,y,z,w ⊗ a fixed rotation, NaN rows kept NaN."""
    out = np.full(q_a.shape, np.nan)
    ok = np.all(np.isfinite(q_a), axis=1)
    out[ok] = (Rotation.from_quat(q_a[ok]) * rot_b).as_quat()
    return out


def _as_matrix_masked(q: np.ndarray) -> np.ndarray:
    out = np.full(q.shape[:-1] + (3, 3), np.nan)
    ok = np.all(np.isfinite(q), axis=-1)
    out[ok] = Rotation.from_quat(q[ok]).as_matrix()
    return out


def _as_quat_masked(R: np.ndarray) -> np.ndarray:
    out = np.full(R.shape[:-2] + (4,), np.nan)
    ok = np.all(np.isfinite(R), axis=(-2, -1))
    out[ok] = Rotation.from_matrix(R[ok]).as_quat()
    return out


def resample_rotations(t_src_s: np.ndarray, q_src: np.ndarray, t_dst_s: np.ndarray) -> np.ndarray:
    """Slerp each column of q_src (N, K, 4) x,y,z,w from t_src_s (N,) to t_dst_s (M,) → (M, K, 4).

    Times outside t_src_s, and intervals touching a NaN sample, give NaN.
    """
    from scipy.spatial.transform import Slerp

    t_src_s = np.asarray(t_src_s, dtype=np.float64)
    t_dst_s = np.asarray(t_dst_s, dtype=np.float64)
    q_src = np.asarray(q_src, dtype=np.float64)
    if q_src.ndim != 3 or q_src.shape[0] != len(t_src_s) or q_src.shape[2] != 4:
        raise InputError(f"q_src must be (N={len(t_src_s)}, K, 4), got {q_src.shape}")
    out = np.full((len(t_dst_s), q_src.shape[1], 4), np.nan)
    inside = (t_dst_s >= t_src_s[0]) & (t_dst_s <= t_src_s[-1])
    left = np.clip(np.searchsorted(t_src_s, t_dst_s, side="right") - 1, 0, len(t_src_s) - 1)
    right = np.clip(left + 1, 0, len(t_src_s) - 1)
    for k in range(q_src.shape[1]):
        ok = np.all(np.isfinite(q_src[:, k]), axis=1)
        if ok.sum() < 2:
            continue
        idx = np.flatnonzero(ok)
        slerp = Slerp(t_src_s[idx], Rotation.from_quat(q_src[idx, k]))
        use = inside & ok[left] & ok[right]
        out[use, k] = slerp(t_dst_s[use]).as_quat()
    return out
