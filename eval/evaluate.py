"""Evaluate one trial: ground-truth skeleton against the garment's joint angles.

Pure core: `GroundTruth.from_bvh` (forward kinematics → the paper's 12 joint rotations),
`compare` (time alignment, resampling onto the ground truth's frames, errors) and
`estimate_skeleton` (the garment's joint angles driving the ground truth's skeleton, for the
overlay).  `evaluate_trial` is the I/O edge: it reads the trial, writes eval/ and trial.rrd.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from eval.alignment import estimate_lag_s, resample_rotations
from eval.metrics import mean_joint_speed_dps
from eval.report import TrialErrors
from fusion.displacement import quantify_displacement
from fusion.garment import Garment
from gtcapture.body import PAPER_JOINTS, paper_joint_rotations
from gtcapture.bvh import Bvh, forward_kinematics
from gtcapture.errors import InputError


@dataclass
class GroundTruth:
    """Ground-truth skeleton on the trial clock.

    t_s : (F,) s.  q_joints : (F, 12, 4) xyzw, PAPER_JOINTS order.  positions_m : (F, J, 3) world.
    bvh : the source motion (body-model joint names), metres.
    """

    t_s: np.ndarray
    q_joints: np.ndarray
    positions_m: np.ndarray
    bvh: Bvh

    @classmethod
    def from_bvh(cls, bvh: Bvh, t0_s: float, unit_m: float = 1.0) -> "GroundTruth":
        """Frame i of `bvh` is at t0_s + i · frame_time_s on the trial clock; unit_m: metres per file unit."""
        positions, R_world = forward_kinematics(bvh)
        R_joints = paper_joint_rotations(R_world, bvh.skeleton.names)
        q = Rotation.from_matrix(R_joints.reshape(-1, 3, 3)).as_quat().reshape(R_joints.shape[0], -1, 4)
        t_s = t0_s + np.arange(bvh.n_frames) * bvh.frame_time_s
        return cls(t_s, q, positions * unit_m, bvh)


def compare(gt: GroundTruth, t_est_s: np.ndarray, q_est: np.ndarray, valid_est: np.ndarray | None = None, *,
            motion: str = "", max_lag_s: float = 0.5) -> TrialErrors:
    """Align the estimate (N, 12, 4) on t_est_s (N,) to the ground truth and compute errors.

    The lag is estimated from the mean joint speed profiles; the estimate is then shifted by it
    and slerped onto the ground-truth frame times (NaN where it has no data).
    """
    if q_est.shape[1:] != (len(PAPER_JOINTS), 4):
        raise InputError(f"estimate must be (N, {len(PAPER_JOINTS)}, 4) joint quaternions, got {q_est.shape}")
    speed_gt = mean_joint_speed_dps(gt.t_s, gt.q_joints)
    speed_est = mean_joint_speed_dps(t_est_s, q_est)
    lag_s, corr = estimate_lag_s(gt.t_s, speed_gt, t_est_s, speed_est, max_lag_s=max_lag_s)
    q_on_gt = resample_rotations(t_est_s - lag_s, q_est, gt.t_s, valid_est)
    return TrialErrors(gt.t_s, gt.q_joints, q_on_gt, lag_s, corr, motion)


def estimate_skeleton(gt: GroundTruth, q_est_on_gt: np.ndarray, unit_m: float = 1.0) -> np.ndarray:
    """World joint positions (F, J, 3) m of the ground truth's skeleton driven by the estimated joints.

    The root (position and orientation) is the ground truth's, each paper joint's rotation is
    put on its child joint, and the joints the paper does not track (spine links, clavicles,
    neck, hands, toes) are held at the rest pose — the overlay shows what the garment measures.
    """
    sk = gt.bvh.skeleton
    F = gt.bvh.n_frames
    R_local = np.broadcast_to(np.eye(3), (F, sk.n_joints, 3, 3)).copy()
    root = int(np.flatnonzero(sk.parents < 0)[0])
    R_local[:, root] = gt.bvh.local_rotations()[:, root]
    ok = np.all(np.isfinite(q_est_on_gt), axis=(1, 2))
    safe = np.where(ok[:, None, None], q_est_on_gt, [0.0, 0.0, 0.0, 1.0])
    for k, joint in enumerate(PAPER_JOINTS):
        R_local[:, sk.index(joint.child)] = Rotation.from_quat(safe[:, k]).as_matrix()
    root_position = gt.bvh.joint_translations()[:, root]
    driven = Bvh.from_pose(sk.names, sk.parents, sk.offsets, sk.end_sites, root_position, R_local, gt.bvh.frame_time_s)
    positions, _ = forward_kinematics(driven)
    positions = positions * unit_m
    positions[~ok] = np.nan
    return positions


def displacement_series(gt: GroundTruth, lag_s: float, t_imu_s: np.ndarray, q_earth_imu: np.ndarray,
                        q_seg_imu_calib: np.ndarray, garment: Garment, *, rate_hz: float = 30.0
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Every sensor's mounting over the trial (paper Eqs. 3–4, Fig. 11).

    Ground-truth joint angles (shifted by the estimated lag) are plugged into Eqs. (3)–(4) with
    the hat as anchor.  t_imu_s (N,), q_earth_imu (N, I, 4) xyzw filter output, q_seg_imu_calib
    (I, 4) the T-pose calibration; evaluated at ≈ rate_hz.  Returns t_s (M,) s on the IMU (trial)
    clock and q_seg_imu (M, I, 4) xyzw, NaN where unknown.
    """
    step = max(1, int(round(1.0 / (np.median(np.diff(t_imu_s)) * rate_hz))))
    t = t_imu_s[::step]
    q_gt = resample_rotations(gt.t_s, gt.q_joints, t - lag_s)
    return t, quantify_displacement(q_earth_imu[::step], q_gt, q_seg_imu_calib, garment)

