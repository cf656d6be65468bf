"""Relative pose of two depth cameras from board planes seen by both.

Closed form (the plane-correspondence solution of Unnikrishnan & Hebert, "Fast extrinsic
calibration of a laser rangefinder to a camera", CMU-RI-TR-05-09, 2005):
- rotation from the normals, ``n_a = R_a_b n_b``, by the SVD (Kabsch) solution
  (scipy `Rotation.align_vectors`);
- translation by least squares on the offsets, ``n_a · t_a_b = d_a − d_b``, plus the outline
  centres, ``c_a = R c_b + t``, with a weight that reflects their larger error, so the in-plane
  directions are fixed even when the normals span them weakly.
Then a robust refinement over all board points: each pose's plane (in frame a) and the
transform are adjusted together so that the points of both cameras lie on it (point-to-plane,
Huber loss, Gauss–Newton on the block-arrow normal equations).

The normals must spread about two independent axes; `check_pose_set` says what the operator
should do when they do not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.planes import WEIGHT_NOISE_MODEL, Plane, plane_basis
from gtcapture.depth_model import axial_sigma_m
from gtcapture.errors import InputError
from gtcapture.frames import make_transform


class DegenerateCalibration(InputError):
    """The board poses do not determine the extrinsics; the message says what to record."""


@dataclass(frozen=True)
class PoseSetGates:
    """min_poses : board poses seen by both cameras; min_tilt_deg : spread (RMS angle) of the
    board normals about each of two independent axes."""

    min_poses: int = 6
    min_tilt_deg: float = 5.0


def normal_spread(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS tilt (deg) of unit normals (K, 3) about their mean, along the two principal
    directions: returns spread_deg (2,) largest first and directions (2, 3) (the normal varies
    along these)."""
    mean = normals.mean(axis=0)
    mean /= np.linalg.norm(mean)
    basis = plane_basis(mean)
    tangent = normals @ basis.T
    vals, vecs = np.linalg.eigh(tangent.T @ tangent / len(normals))
    order = np.argsort(vals)[::-1]
    spread_deg = np.degrees(np.arcsin(np.sqrt(np.clip(vals[order], 0.0, 1.0))))
    return spread_deg, (vecs[:, order].T @ basis)


def _direction_words(direction_cam: np.ndarray) -> str:
    return "left-right" if abs(direction_cam[0]) >= abs(direction_cam[1]) else "up-down"


def check_pose_set(normals_a: np.ndarray, gates: PoseSetGates = PoseSetGates(), camera: str = "cam0") -> np.ndarray:
    """Raise DegenerateCalibration unless the board normals (K, 3) in camera a determine the
    extrinsics; returns the tilt spread (2,) in degrees."""
    k = len(normals_a)
    if k < gates.min_poses:
        raise DegenerateCalibration(
            f"only {k} board poses were seen still by both cameras (need ≥ {gates.min_poses}): hold the board "
            f"still for about a second in each of at least {gates.min_poses} poses where both cameras see all of it")
    spread, directions = normal_spread(normals_a)
    if spread[0] < gates.min_tilt_deg:
        raise DegenerateCalibration(
            f"the board was never tilted (normal spread {spread[0]:.1f}° < {gates.min_tilt_deg:.0f}°): "
            f"turn it left-right and tilt it forward-back by about ±20° between poses")
    if spread[1] < gates.min_tilt_deg:
        done = _direction_words(directions[0])
        todo = "forward-back (about a horizontal axis)" if done == "left-right" else "left-right (about a vertical axis)"
        raise DegenerateCalibration(
            f"the board was tilted about one axis only: its normal swung {spread[0]:.1f}° {done} as seen by "
            f"{camera} but only {spread[1]:.1f}° the other way (need ≥ {gates.min_tilt_deg:.0f}°); "
            f"also tilt it {todo} by about ±20°")
    return spread


def closed_form(planes_a: list[Plane], planes_b: list[Plane], centers_a: np.ndarray, centers_b: np.ndarray, *,
                offset_sigma_m: float = 0.001, center_sigma_m: float = 0.03) -> np.ndarray:
    """T_a_b (4, 4) from K ≥ 3 plane correspondences and outline centres (K, 3) in each frame."""
    if len(planes_a) < 3 or len(planes_b) != len(planes_a) or len(centers_a) != len(planes_a) \
            or len(centers_b) != len(planes_a):
        raise InputError(f"need ≥ 3 matching plane and centre correspondences, got {len(planes_a)} planes in a, "
                         f"{len(planes_b)} in b, {len(centers_a)} and {len(centers_b)} centres")
    normals_a = np.stack([p.normal for p in planes_a])
    normals_b = np.stack([p.normal for p in planes_b])
    rotation, _ = Rotation.align_vectors(normals_a, normals_b)
    R = rotation.as_matrix()
    offsets = np.array([pa.offset_m - pb.offset_m for pa, pb in zip(planes_a, planes_b)])
    A = np.vstack([normals_a / offset_sigma_m, np.tile(np.eye(3), (len(centers_a), 1)) / center_sigma_m])
    y = np.concatenate([offsets / offset_sigma_m, ((centers_a - centers_b @ R.T) / center_sigma_m).reshape(-1)])
    t, *_ = np.linalg.lstsq(A, y, rcond=None)
    return make_transform(R, t)


@dataclass(frozen=True)
class Refinement:
    """T_a_b (4, 4); planes_a : per pose, in frame a; rms_m : RMS point residual (m, clipped
    at 3 Huber scales); n_points : residuals used; iterations : Gauss–Newton steps taken."""

    T_a_b: np.ndarray
    planes_a: list[Plane]
    rms_m: float
    n_points: int
    iterations: int


def refine(T_a_b: np.ndarray, points_a: list[np.ndarray], points_b: list[np.ndarray], planes_a: list[Plane], *,
           huber_m: float = 0.003, max_points: int = 1000, max_iterations: int = 20, seed: int = 0) -> Refinement:
    """Jointly refine T_a_b and each pose's plane (frame a) so that board points of camera a
    (K lists of (M, 3)) and camera b (mapped by T_a_b) lie on it; residuals are weighted by the
    depth noise model (1/σ(z), relative to σ at 2 m) under a Huber loss of scale `huber_m`.

    Gauss–Newton with iteratively reweighted (Huber) normal equations, written out because the
    problem is block-arrow shaped: 6 shared unknowns (a rotation about the centroid of the
    board points, which decouples it from the translation, and the translation) and 3 per pose
    (the normal moves in its tangent plane, the offset along it).  Its 6 + 3K normal equations
    cost microseconds, whereas scipy's `least_squares` factorises the whole 48k × 78 Jacobian
    densely (≈ 0.5 s per step here) or, with LSMR, did not converge in 30 steps.
    """
    rng = np.random.default_rng(seed)

    def subset(p):
        p = np.asarray(p, np.float64)
        return p if len(p) <= max_points else p[rng.choice(len(p), max_points, replace=False)]

    pa = [subset(p) for p in points_a]
    pb = [subset(p) for p in points_b]
    sigma_ref = axial_sigma_m(WEIGHT_NOISE_MODEL, 2.0)
    wa = [sigma_ref / axial_sigma_m(WEIGHT_NOISE_MODEL, p[:, 2]) for p in pa]
    wb = [sigma_ref / axial_sigma_m(WEIGHT_NOISE_MODEL, p[:, 2]) for p in pb]
    R, t = T_a_b[:3, :3].copy(), T_a_b[:3, 3].copy()
    normals = [p.normal.copy() for p in planes_a]
    offsets = [float(p.offset_m) for p in planes_a]
    pivot = np.concatenate(pa).mean(axis=0)
    k = len(planes_a)
    for iteration in range(1, max_iterations + 1):
        H = np.zeros((6 + 3 * k, 6 + 3 * k))
        g = np.zeros(6 + 3 * k)
        bases = []
        for i in range(k):
            basis = plane_basis(normals[i])
            bases.append(basis)
            mapped = pb[i] @ R.T + t
            r = np.concatenate([(pa[i] @ normals[i] - offsets[i]) * wa[i], (mapped @ normals[i] - offsets[i]) * wb[i]])
            J = np.zeros((len(r), 9))
            na = len(pa[i])
            J[na:, :3] = np.cross(mapped - pivot, normals[i]) * wb[i][:, None]
            J[na:, 3:6] = normals[i][None, :] * wb[i][:, None]
            pts = np.concatenate([pa[i], mapped])
            w = np.concatenate([wa[i], wb[i]])
            J[:, 6:8] = (pts @ basis.T) * w[:, None]
            J[:, 8] = -w
            huber = np.minimum(1.0, huber_m / np.maximum(np.abs(r), 1e-15))
            A = J * huber[:, None]
            idx = np.r_[0:6, 6 + 3 * i: 9 + 3 * i]
            H[np.ix_(idx, idx)] += J.T @ A
            g[idx] += A.T @ r
        step = np.linalg.solve(H + 1e-9 * np.diag(np.diag(H)), -g)
        dR = Rotation.from_rotvec(step[:3]).as_matrix()
        R, t = dR @ R, dR @ (t - pivot) + pivot + step[3:6]
        for i in range(k):
            n = normals[i] + step[6 + 3 * i] * bases[i][0] + step[7 + 3 * i] * bases[i][1]
            normals[i] = n / np.linalg.norm(n)
            offsets[i] += step[8 + 3 * i]
        if np.linalg.norm(step[:3]) < 1e-9 and np.linalg.norm(step[3:6]) < 1e-8:
            break
    planes = [Plane(n, d) for n, d in zip(normals, offsets)]
    mapped_b = [p @ R.T + t for p in pb]
    r = np.concatenate([pl.distance_m(p) * w for pl, p, w in zip(planes, pa, wa)]
                       + [pl.distance_m(p) * w for pl, p, w in zip(planes, mapped_b, wb)])
    rms = float(np.sqrt(np.mean(np.minimum(r ** 2, (3 * huber_m) ** 2))))
    return Refinement(make_transform(R, t), planes, rms, int(len(r)), iteration)
