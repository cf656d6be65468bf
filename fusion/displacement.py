"""Sensor-displacement quantification (Xiao & Zarar, Sec. IV-B, Eqs. 3–4, Fig. 11).

Re-arranging Eq. (2) gives, for a joint between segments i and j,

    R_seg_j_imu_j = R_ijᵀ R_seg_i_imu_i R_earth_imu_iᵀ R_earth_imu_j                 (Eq. 3)

with R_ij = R_parent_child the joint angle.  With ground-truth joint angles plugged in and
the hat assumed fixed on the head, R_seg_hat_imu_hat(t) ≈ R_seg_hat_imu_hat(T-pose) (Eq. 4),
the segment orientations follow down the kinematic chain from the head,

    R_earth_seg_head = R_earth_imu_hat R_seg_hat_imu_hatᵀ,   R_earth_seg_j = R_earth_seg_i R_ij,

and every sensor's mounting over time is R_seg_imu(t) = R_earth_seg(t)ᵀ R_earth_imu(t), for all
38 sensors (not only the one per segment the kinematics uses).  The hands are not in the
paper's 12 joints, so the glove sensors on LHand/RHand get NaN.

`displacement_summary` reports, per segment as in Fig. 11, the Euler angles (degrees, stated
order) of the displacement ΔR = R_seg_imu(t) R_seg_imu,refᵀ from the reference mounting
(by default the T-pose calibration): mean and standard deviation, and the mean geodesic angle.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.garment import Garment
from fusion.kinematics import EULER_ORDER, segment_imus, segment_orientations
from gtcapture.body import PAPER_JOINTS, SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

ANCHOR_SEGMENT = "Head"  # the hat (paper Eq. 4)


def _chain_from(anchor: str) -> list[tuple[int, int, int, bool]]:
    """Breadth-first walk of the 12 joints from `anchor`: (joint, from segment, to segment,
    forward) with forward True when 'from' is the joint's parent."""
    seg = {name: i for i, name in enumerate(SEGMENTS)}
    seen, order, frontier = {seg[anchor]}, [], [seg[anchor]]
    while frontier:
        nxt = []
        for a in frontier:
            for j, pj in enumerate(PAPER_JOINTS):
                p, c = seg[pj.parent], seg[pj.child]
                for src, dst, fwd in ((p, c, True), (c, p, False)):
                    if src == a and dst not in seen:
                        seen.add(dst)
                        order.append((j, src, dst, fwd))
                        nxt.append(dst)
        frontier = nxt
    return order


def segment_orientations_from_truth(q_earth_imu: np.ndarray, q_parent_child: np.ndarray, q_seg_imu_anchor: np.ndarray,
                                    garment: Garment, *, anchor_imu_choice: str | dict[str, int] = "first",
                                    anchor: str = ANCHOR_SEGMENT) -> np.ndarray:
    """Segment orientations in the filter's earth frame from the anchor sensor(s) and true joint angles.

    q_earth_imu : (N, I, 4) x,y,z,w filter output; q_parent_child : (N, 12, 4) x,y,z,w true
    joint angles on the same samples (PAPER_JOINTS order); q_seg_imu_anchor : (I, 4) x,y,z,w
    mountings of which the anchor's are used (Eq. 4, e.g. the T-pose calibration).
    anchor_imu_choice : which hat IMU(s) fix the head (see fusion.kinematics.segment_imus).
    Returns q_earth_seg (N, 13, 4) x,y,z,w in SEGMENTS order.
    """
    q_pc = np.asarray(q_parent_child, dtype=np.float64)
    if q_pc.ndim != 3 or q_pc.shape[1:] != (len(PAPER_JOINTS), 4) or len(q_pc) != len(q_earth_imu):
        raise InputError(f"q_parent_child must be (N={len(q_earth_imu)}, {len(PAPER_JOINTS)}, 4), got {q_pc.shape}")
    head = segment_orientations(q_earth_imu, q_seg_imu_anchor, garment, imu_choice=anchor_imu_choice)
    a = SEGMENTS.index(anchor)
    out = np.full(head.shape, np.nan)
    out[:, a] = head[:, a]
    for j, src, dst, forward in _chain_from(anchor):
        out[:, dst] = quat_multiply_xyzw(out[:, src], q_pc[:, j] if forward else quat_conjugate_xyzw(q_pc[:, j]))
    return out


def quantify_displacement(q_earth_imu: np.ndarray, q_parent_child: np.ndarray, q_seg_imu_anchor: np.ndarray,
                          garment: Garment, *, anchor_imu_choice: str | dict[str, int] = "first",
                          anchor: str = ANCHOR_SEGMENT) -> np.ndarray:
    """Every sensor's mounting over time, Eqs. (3)–(4).

    Arguments as in `segment_orientations_from_truth`.
    Returns q_seg_imu (N, I, 4) x,y,z,w: each IMU's orientation in its own segment's frame
    (NaN for IMUs on segments outside the 13, i.e. the hands, and where inputs are NaN).
    """
    q_earth_imu = np.asarray(q_earth_imu, dtype=np.float64)
    q_es = segment_orientations_from_truth(q_earth_imu, q_parent_child, q_seg_imu_anchor, garment,
                                           anchor_imu_choice=anchor_imu_choice, anchor=anchor)
    on_model = [m.id for m in garment.imus if m.segment in SEGMENTS]
    seg_of = [SEGMENTS.index(garment.imus[i].segment) for i in on_model]
    out = np.full(q_earth_imu.shape, np.nan)
    out[:, on_model] = quat_multiply_xyzw(quat_conjugate_xyzw(q_es[:, seg_of]), q_earth_imu[:, on_model])
    return out


def displacement_summary(q_seg_imu: np.ndarray, q_seg_imu_ref: np.ndarray, garment: Garment, *,
                         imu_choice: str | dict[str, int] = "first", mask: np.ndarray | None = None,
                         euler_order: str = EULER_ORDER) -> dict:
    """Fig. 11: displacement of the sensors from their reference mounting, per segment.

    q_seg_imu : (N, I, 4) x,y,z,w recovered mountings (`quantify_displacement`);
    q_seg_imu_ref : (I, 4) x,y,z,w reference (T-pose calibration, or the garment's nominal);
    imu_choice : which IMUs of a segment are pooled (see fusion.kinematics.segment_imus);
    mask : (N,) bool samples to include (default all).
    Returns {"euler_order", "segments": {segment: {"imus", "euler_mean_deg" [3],
    "euler_std_deg" [3], "geodesic_mean_deg", "geodesic_max_deg", "samples"}},
    "imus": {id: {... same per sensor}}} (segments without data are omitted).
    """
    q = np.asarray(q_seg_imu, dtype=np.float64)
    ref = np.asarray(q_seg_imu_ref, dtype=np.float64)
    n_imus = len(garment.imus)
    if q.ndim != 3 or q.shape[1:] != (n_imus, 4) or ref.shape != (n_imus, 4):
        raise InputError(f"q_seg_imu must be (N, {n_imus}, 4) and q_seg_imu_ref ({n_imus}, 4), "
                         f"got {q.shape} and {ref.shape}")
    if mask is None:
        mask = np.ones(len(q), bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (len(q),):
        raise InputError(f"mask must be (N,) = ({len(q)},), got {mask.shape}")

    def stats(delta: Rotation) -> dict:
        eul = delta.as_euler(euler_order, degrees=True)
        ang = np.degrees(delta.magnitude())
        return {"euler_mean_deg": eul.mean(axis=0).tolist(), "euler_std_deg": eul.std(axis=0).tolist(),
                "geodesic_mean_deg": float(ang.mean()), "geodesic_max_deg": float(ang.max()), "samples": int(len(ang))}

    deltas = {}
    for m in garment.imus:
        rows = q[mask, m.id]
        rows = rows[np.all(np.isfinite(rows), axis=1)]
        if len(rows):
            deltas[m.id] = Rotation.from_quat(rows) * Rotation.from_quat(ref[m.id]).inv()
    per_imu = {i: {"segment": garment.imus[i].segment, **stats(d)} for i, d in deltas.items()}
    per_seg = {}
    for seg, ids in segment_imus(garment, imu_choice).items():
        ids = [i for i in ids if i in deltas]
        if ids:
            per_seg[seg] = {"imus": ids, **stats(Rotation.concatenate([deltas[i] for i in ids]))}
    return {"euler_order": euler_order, "segments": per_seg, "imus": per_imu}
