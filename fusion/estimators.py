"""The joint-angle estimators `gtcapture fuse --method` chooses from, over the same inputs:
the filtered sensor orientations, the T-pose mountings and the gyroscopes (docs/fusion.md).

- "paper": Xiao & Zarar's baseline — one IMU per segment, T-pose mounting, Eq. (2)
  (fusion/kinematics.py);
- "constraints": the paper's, with the sensors on both sides of the elbows and knees re-aligned
  online from the hinge axis identified in their gyroscopes, and the knees made hinges by
  turning both adjacent segments (fusion/hinge.py);
- "redundancy": all IMUs of each segment, drifted ones down-weighted (fusion/redundancy.py);
- "learned": the "elbow_twist" estimate (`correction_inputs`), corrected
  by a trained ridge model (fusion/learned.py), which also reads the IR distances if it was
  trained with them (`gtcapture train --ir`);
- "heading": the paper's, with the heading of every segment tied to its parent's through the
  joint centre's acceleration instead of the magnetometers (fusion/heading.py);
- "elbow_twist": all IMUs (redundancy) with the knees made hinges, and each arm's sleeve twist
  read off its elbow — a hinge has no turn about the humerus — and taken out of the upper arm
  and forearm (fusion/elbow_twist.py).
None reads the simulator's truth or its displacement parameters.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.elbow_twist import elbow_twist_segments
from fusion.garment import Garment
from fusion.heading import joint_heading_offsets, joint_heading_segments
from fusion.hinge import HINGES, axis_correction, constrain_joints, track_hinge_axes
from fusion.kinematics import joint_angles, joint_rotations, segment_imus, segment_orientations
from fusion.learned import CorrectionModel, joint_ir_m
from fusion.redundancy import redundant_segment_orientations
from gtcapture.body import SEGMENTS
from gtcapture.errors import InputError
from gtcapture.frames import quat_conjugate_xyzw, quat_multiply_xyzw

METHODS = ("paper", "constraints", "redundancy", "learned", "heading", "elbow_twist")


def hinge_mountings(t_s: np.ndarray, gyr_radps: np.ndarray, q_seg_imu: np.ndarray, garment: Garment) -> np.ndarray:
    """Time-varying mountings q_seg_imu (N, I, 4) x,y,z,w: the T-pose ones, with the paper's IMU
    on each side of every hinge (fusion.hinge.HINGES) re-aligned to the tracked axis.  A window's
    correction applies from its end until the next (causal).  t_s (N,) s; gyr_radps (N, I, 3)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    gyr = np.asarray(gyr_radps, dtype=np.float64)
    chosen = segment_imus(garment, "first")
    out = np.repeat(np.asarray(q_seg_imu, dtype=np.float64)[None], len(t_s), axis=0)
    for parent, child, j_seg in HINGES:
        i1, i2 = chosen[parent][0], chosen[child][0]
        if not (np.isfinite(q_seg_imu[i1]).all() and np.isfinite(q_seg_imu[i2]).all()):
            continue
        track = track_hinge_axes(t_s, gyr[:, i1], gyr[:, i2])
        at = np.searchsorted(track.t_s, t_s, side="right") - 1  # the last window ended by t
        for i, j_imu in ((i1, track.j1), (i2, track.j2)):
            R0 = Rotation.from_quat(q_seg_imu[i]).as_matrix()
            C = axis_correction(R0, j_imu, j_seg)  # (W, 3, 3)
            q_w = Rotation.from_matrix(C @ R0).as_quat()
            out[at >= 0, i] = q_w[at[at >= 0]]
    return out


def _constrained_segments(q_earth_imu: np.ndarray, q_seg_imu_t: np.ndarray, garment: Garment) -> np.ndarray:
    chosen = segment_imus(garment, "first")
    ids = np.array([chosen[seg][0] for seg in SEGMENTS])
    return quat_multiply_xyzw(q_earth_imu[:, ids], quat_conjugate_xyzw(q_seg_imu_t[:, ids]))


def _redundant_hinged_knees(t_s: np.ndarray, q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment
                            ) -> np.ndarray:
    """Segment orientations q_earth_seg (N, 13, 4) from all IMUs of each segment (redundancy)
    with the knees made hinges (fusion.hinge.constrain_joints)."""
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    return constrain_joints(redundant_segment_orientations(q_earth_imu, q_seg_imu, garment, rate_hz)[0], SEGMENTS)


def correction_inputs(t_s: np.ndarray, q_earth_imu: np.ndarray, q_seg_imu: np.ndarray, garment: Garment
                      ) -> tuple[np.ndarray, np.ndarray]:
    """What the learned correction starts from: the paper's segment orientations q_earth_seg
    (N, 13, 4) and the base joint rotations (N, 12, 4) it corrects — all IMUs of each segment
    (redundancy) with the knees made hinges (fusion.hinge.constrain_joints) and the arms' sleeve
    twist taken out at the elbows (fusion.elbow_twist): the "elbow_twist" method's estimate."""
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    return (segment_orientations(q_earth_imu, q_seg_imu, garment, imu_choice="first"),
            joint_rotations(elbow_twist_segments(_redundant_hinged_knees(t_s, q_earth_imu, q_seg_imu, garment),
                                                 rate_hz)))


def estimate_joint_angles(method: str, t_s: np.ndarray, gyr_radps: np.ndarray, q_earth_imu: np.ndarray,
                          q_seg_imu: np.ndarray, garment: Garment, *, imu_choice: str = "first",
                          model: CorrectionModel | None = None, acc_mps2: np.ndarray | None = None,
                          mag_uT: np.ndarray | None = None, ir_mm: np.ndarray | None = None) -> np.ndarray:
    """Joint rotations q_parent_child (N, 12, 4) x,y,z,w, PAPER_JOINTS order, by `method`.

    t_s (N,) s uniform; gyr_radps (N, I, 3) rad/s; q_earth_imu (N, I, 4) filter output;
    q_seg_imu (I, 4) T-pose mountings.  imu_choice: the paper method's (kinematics.segment_imus).
    model: the trained correction, required by "learned".
    acc_mps2: (N, I, 3) m/s² accelerometers, frame imu<k>, required by "heading"; mag_uT: (N, I, 3) µT
    the magnetometers the filter used (None: the 6-axis filter), for "heading" to tell where the
    field is disturbed (fusion.heading.field_disturbed).
    ir_mm: (N, R) mm the IR distances at t_s (NaN = nothing in range; GarmentSamples.ir_mm_at),
    required by "learned" with a model that reads them (CorrectionModel.uses_ir).
    """
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    t_s = np.asarray(t_s, dtype=np.float64)
    if len(t_s) < 2:
        raise InputError("need ≥ 2 samples")
    if method == "paper":
        return joint_angles(q_earth_imu, q_seg_imu, garment, imu_choice=imu_choice)
    if method == "constraints":
        q_seg = _constrained_segments(q_earth_imu, hinge_mountings(t_s, gyr_radps, q_seg_imu, garment), garment)
        return joint_rotations(constrain_joints(q_seg, SEGMENTS))
    if method == "heading":
        if acc_mps2 is None:
            raise InputError('method "heading" needs the accelerometers (acc_mps2)')
        delta = joint_heading_offsets(t_s, acc_mps2, gyr_radps, q_earth_imu, q_seg_imu, garment, mag_uT=mag_uT)
        q_seg = segment_orientations(q_earth_imu, q_seg_imu, garment, imu_choice="first")
        return joint_rotations(joint_heading_segments(q_seg, delta))
    if method == "elbow_twist":
        return correction_inputs(t_s, q_earth_imu, q_seg_imu, garment)[1]
    if method == "redundancy":
        rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
        return joint_rotations(redundant_segment_orientations(q_earth_imu, q_seg_imu, garment, rate_hz)[0])
    if model is None:
        raise InputError('method "learned" needs a model (train one with `gtcapture train`)')
    q_seg_paper, q_base = correction_inputs(t_s, q_earth_imu, q_seg_imu, garment)
    return model.apply(t_s, q_seg_paper, q_base,
                       joint_ir_m(ir_mm, garment) if model.uses_ir and ir_mm is not None else None)
