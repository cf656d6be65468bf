"""Rigid transforms, quaternion order at library boundaries, and input validation.

Conventions (docs/conventions.md):
- A transform is a 4×4 float64 homogeneous matrix named ``T_<to>_<from>``; it maps points
  expressed in frame ``<from>`` to frame ``<to>``: ``p_to = T_to_from @ p_from``, so chains read
  ``T_world_cam1 = T_world_cam0 @ T_cam0_cam1``.
- Points are (N, 3) float64 arrays named by their frame (``points_cam0``).
- Quaternions in arrays are (..., 4) scalar-last ``x, y, z, w`` (scipy, rerun), named
  ``q_<to>_<from>``.  Libraries that speak ``w, x, y, z`` (VQF, imufusion, BROAD) are converted
  once at their adapter with :func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz`.

In the spirit of pytransform3d: small pure functions over arrays, validation at the public
edge (`check_transform`), kernels that trust their inputs.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.errors import InputError

_ORTHONORMAL_TOL = 1e-6


def check_transform(T: np.ndarray, name: str = "T") -> np.ndarray:
    """Validate a rigid transform and return it as float64.

    T : (4, 4) or (N, 4, 4); rotation block orthonormal with det +1, last row [0, 0, 0, 1].
    Raises InputError naming `name` and what is wrong.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise InputError(f"{name} must have shape (4, 4) or (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} contains NaN or infinite values")
    if not np.allclose(T[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{name} last row must be [0, 0, 0, 1], got {T[..., 3, :].tolist()}")
    R = T[..., :3, :3]
    should_be_identity = np.swapaxes(R, -1, -2) @ R
    if not np.allclose(should_be_identity, np.eye(3), atol=_ORTHONORMAL_TOL):
        raise InputError(f"{name} rotation block is not orthonormal")
    if np.any(np.linalg.det(R) < 0):
        raise InputError(f"{name} rotation block is a reflection (det < 0)")
    return T


def make_transform(R: np.ndarray | Rotation, t: np.ndarray) -> np.ndarray:
    """Build T (…, 4, 4) from a rotation (…, 3, 3) or `Rotation` and a translation (…, 3)."""
    if isinstance(R, Rotation):
        R = R.as_matrix()
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T_b_a: np.ndarray) -> np.ndarray:
    """Return T_a_b for a rigid T_b_a (…, 4, 4), using Rᵀ instead of a general inverse."""
    R = T_b_a[..., :3, :3]
    t = T_b_a[..., :3, 3]
    R_inv = np.swapaxes(R, -1, -2)
    return make_transform(R_inv, -np.einsum("...ij,...j->...i", R_inv, t))


def apply_transform(T_b_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Map points (N, 3) in frame a to frame b with T_b_a (4, 4); returns (N, 3) float64."""
    return points_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]


def rotation_angle_rad(T_or_R: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) of the rotation block of T (…, 4, 4) or R (…, 3, 3)."""
    R = np.asarray(T_or_R)[..., :3, :3]
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """(…, 4) scalar-last → scalar-first, for libraries that speak w, x, y, z."""
    q_xyzw = np.asarray(q_xyzw)
    return np.concatenate([q_xyzw[..., 3:4], q_xyzw[..., :3]], axis=-1)


def wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """(…, 4) scalar-first → scalar-last (the project's order)."""
    q_wxyz = np.asarray(q_wxyz)
    return np.concatenate([q_wxyz[..., 1:4], q_wxyz[..., 0:1]], axis=-1)


def canonical_quaternion(q_xyzw: np.ndarray) -> np.ndarray:
    """Pick the representative with w ≥ 0 of q ≡ −q; (…, 4) xyzw in and out."""
    q_xyzw = np.asarray(q_xyzw, dtype=np.float64)
    return np.where(q_xyzw[..., 3:4] < 0.0, -q_xyzw, q_xyzw)


# The earth frame of the IMU side is ENU (x east, y north, z up), as BROAD and VQF use.
# The body's own T-pose frame follows BVH: x = subject's left, y = up, z = forward.  In the
# calibration pose the subject faces north (paper, Sec. III-C), so left = west.
R_EARTH_BODY_TPOSE = np.array(
    [
        [-1.0, 0.0, 0.0],  # east component of (left, up, forward)
        [0.0, 0.0, 1.0],  # north
        [0.0, 1.0, 0.0],  # up
    ]
)
# Classic Madgwick reports orientation in north-west-up; NWU → ENU is +90° about z.
R_ENU_NWU = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()


def quat_multiply_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of x,y,z,w quaternions (…, 4), broadcasting; NaN propagates.

    Hand-written because scipy 1.17's ``Rotation.__mul__`` measured ≈ 1.4 µs per composition
    here (80 ms for 57 000), which made a 75 s trial's 13 segments × 2 compositions take seconds;
    this is a few arithmetic passes over the arrays.
    """
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_conjugate_xyzw(q: np.ndarray) -> np.ndarray:
    """Inverse of unit x,y,z,w quaternions (…, 4)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def euler_deg_from_quat_xyzw(q_xyzw: np.ndarray, order: str) -> np.ndarray:
    """(…, 4) x,y,z,w → (…, 3) Euler angles in degrees in scipy's `order` (upper case: intrinsic);
    NaN quaternions give NaN angles."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    flat = q.reshape(-1, 4)
    out = np.full((len(flat), 3), np.nan)
    ok = np.all(np.isfinite(flat), axis=1)
    out[ok] = Rotation.from_quat(flat[ok]).as_euler(order, degrees=True)
    return out.reshape(q.shape[:-1] + (3,))
