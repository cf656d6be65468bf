"""The free-space term of skeleton fit v2: a camera's depth image says where the body is *not*.

A pixel whose depth reading lies behind the background model's (`calibration.background.
foreground_mask` false, reading valid) saw the room through that line of sight: everything in
front of the reading along it is observed free space.  A model surface point that projects
onto such a pixel while the reading is clearly (FREE_MARGIN_M) behind the point is in free
space and is penalised — the projective term of Ganapathi, Plagemann, Koller and Thrun, "Real-time
human pose tracking from range data", ECCV 2012, §3: its residual is the image distance from
the projected point to the nearest pixel that is not free (the silhouette, or no reading),
from the distance transform of the free pixels, turned into metres at the point's depth
(r = DT(u, v) · z / f).  A limb seen sparsely by one camera, or hidden from it, is so held
inside both cameras' silhouettes.

A pixel *without* a reading is free space too when it belongs to the room's no-return region:
the background model has no reading there either (the room is beyond the sensor's range —
a Kinect v2 measures 0.5–4.5 m, Microsoft's specification; libfreenect2's depth processor
zeroes readings beyond its 4.5 m default too — or returns no light) and the pixel lies in a
no-reading region at least NO_RETURN_OPEN_PX view pixels across (a morphological opening of
the frame's no-reading pixels), so the small dropout holes a real Kinect v2 has on the body
itself (silhouette edges, dark fabric, grazing angles) stay unobserved.  Such a pixel says
that nothing within range lies along its ray: its depth is taken as infinite, so a model
point projecting onto it is in free space at any depth, penalised like one in front of a
reading (the same weight).  Without it a limb raised above the shoulders, where the simulated
studio's cameras see nothing but the out-of-range room, cost nothing wherever it went.

Model surface points are fixed samples on every capsule (`capsule_surface_samples`: rings
around the axis and the two end caps), carried rigidly by the capsule's bone.  The kernel
(`free_space_normal_equations`, numba) accumulates the residuals' Gauss–Newton normal equations
in the parameter order of `gtcapture.fit.capsule_kernel.normal_equations`; the distance
transform is interpolated bilinearly and its derivative is that interpolant's, so the
Jacobian is exact (tests check it against finite differences).  Lens distortion is ignored in
the projection (a Kinect's depth camera has < 1 px of it over the body's part of the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from gtcapture.fit.capsule_kernel import accumulate_residual, mirror

FREE_MARGIN_M = 0.05  # a reading this far behind a model point makes the point's pixel free space
# Samples lower than this (world y, m) are left out: within the foreground test's margin (5 cm)
# of the floor the soles' pixels are background whether or not a foot is there, and a toe 1 cm
# above the floor seen at 10° has the floor 6 cm behind it (walking: a 136 mm toe error)
MIN_HEIGHT_M = 0.10
# the views subsample the segmentation's (strided) image by this again: the distance transform
# of a 256×212 image cost ≈ 4–7 ms a camera on the shared machine, of a 128×106 one a quarter
VIEW_STEP = 2
# a no-reading region of the room counts as free space where it is at least this many view
# pixels across (an opening with a square of this side): at 3 m a view pixel is ≈ 3 cm, so
# dropout holes up to ≈ 6 cm on the body are not taken for the room
NO_RETURN_OPEN_PX = 3


@dataclass(frozen=True)
class FreeSpaceView:
    """One camera's free-space image, subsampled (by the segmentation's stride × VIEW_STEP).

    distance_px (h, w) float32: distance transform of the free pixels, in subsampled pixels, to
    the nearest pixel that is not free (0 there); depth_m (h, w) float32 the subsampled readings
    (0: none; inf: the room's no-return region, free along the whole ray); K (4,) fx, fy, cx, cy
    of the subsampled image (its pixel k is pixel step·k of the full one); T_cam_world (4, 4).
    """

    distance_px: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_cam_world: np.ndarray


def free_space_view(depth_m: np.ndarray, foreground: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                    stride: int, T_world_cam: np.ndarray, room_unseen: np.ndarray | None = None) -> FreeSpaceView:
    """The view of a strided depth image depth_m (h, w) metres (0: no reading) and its
    foreground mask (h, w) bool, for a camera with full-resolution intrinsics fx, fy, cx, cy (px)
    subsampled by `stride`, placed at T_world_cam (4, 4); subsampled again by VIEW_STEP.
    room_unseen (h, w) bool: where the background model has no reading (the room out of range);
    its pixels without a reading in regions NO_RETURN_OPEN_PX across are free space (module
    docstring); None: only readings behind the background are."""
    z = np.array(depth_m[::VIEW_STEP, ::VIEW_STEP], dtype=np.float32)  # a copy: no-return pixels are set in it
    free = (z > 0) & ~foreground[::VIEW_STEP, ::VIEW_STEP]
    if room_unseen is not None:
        no_return = ((z == 0) & room_unseen[::VIEW_STEP, ::VIEW_STEP]).view(np.uint8)
        no_return = cv2.morphologyEx(no_return, cv2.MORPH_OPEN, np.ones((NO_RETURN_OPEN_PX,) * 2, np.uint8)) > 0
        z[no_return] = np.inf
        free |= no_return
    distance = cv2.distanceTransform(free.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    step = stride * VIEW_STEP
    return FreeSpaceView(distance, z, np.array([fx / step, fy / step, cx / step, cy / step]),
                         np.linalg.inv(T_world_cam))


def capsule_surface_samples(a: np.ndarray, b: np.ndarray, r0: np.ndarray, r1: np.ndarray, *, n_rings: int = 3,
                            n_around: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of P capsules (axes a→b (P, 3) m, radii r0→r1 (P,) m): per capsule
    n_rings rings of n_around points at equal steps strictly inside the axis, and the two cap
    tips.  Returns points (P·(n_rings·n_around + 2), 3) m and the capsule of each (S,)."""
    pts, owner = [], []
    for p in range(len(a)):
        axis = b[p] - a[p]
        length = np.linalg.norm(axis)
        u = axis / length
        e = np.eye(3)[int(np.argmin(np.abs(u)))]
        v1 = np.cross(u, e)
        v1 /= np.linalg.norm(v1)
        v2 = np.cross(u, v1)
        for t in (np.arange(n_rings) + 0.5) / n_rings:
            r = r0[p] + t * (r1[p] - r0[p])
            ang = 2 * np.pi * np.arange(n_around) / n_around
            pts.append(a[p] + t * axis + r * (np.cos(ang)[:, None] * v1 + np.sin(ang)[:, None] * v2))
        pts.append(np.stack([a[p] - r0[p] * u, b[p] + r1[p] * u]))
        owner.append(np.full(n_rings * n_around + 2, p))
    return np.concatenate(pts), np.concatenate(owner)


@numba.njit(cache=True, nogil=True)
def _bilinear(img, u, v):
    """Bilinear value of img (h, w) at (u, v) px (column, row) and its derivatives; inside only."""
    i0 = int(np.floor(v))
    j0 = int(np.floor(u))
    fu, fv = u - j0, v - i0
    a00, a01 = img[i0, j0], img[i0, j0 + 1]
    a10, a11 = img[i0 + 1, j0], img[i0 + 1, j0 + 1]
    val = (1 - fv) * ((1 - fu) * a00 + fu * a01) + fv * ((1 - fu) * a10 + fu * a11)
    du = (1 - fv) * (a01 - a00) + fv * (a11 - a10)
    dv = (1 - fu) * (a10 - a00) + fu * (a11 - a01)
    return val, du, dv


@numba.njit(cache=True, nogil=True)
def free_space_normal_equations(samples, owner, moves, omega, pivot, distance_px, depth_m, K, T_cam_world,
                                margin_m, min_height_m, weight, huber_m):
    """Gauss–Newton normal equations (iteratively reweighted) of weight² Σ ρ(r_s), ρ Huber's
    loss of scale huber_m (½ r² within it, linear beyond: a limb far outside the silhouettes,
    a lost track, pulls with a bounded force instead of flinging the fit), r_s = DT(u_s, v_s) ·
    z_s / fx for the samples s at least min_height_m above the floor (world y) whose nearest
    pixel's reading is more than margin_m behind them.

    samples (S, 3) world m, posed; owner (S,) capsule of each; moves (P, D) bool; omega, pivot
    (D, 3) the rotational DOFs' world axes and pivots; distance_px, depth_m (h, w) and K (4,)
    and T_cam_world (4, 4) one camera's FreeSpaceView.  A sample moves with +δ under a root
    translation δ and with ω_d × (s − pivot_d) under DOF d.  Returns A (3+D, 3+D), g (3+D,),
    cost, and the number of samples in free space.
    """
    D = omega.shape[0]
    M = 3 + D
    A = np.zeros((M, M))
    g = np.zeros(M)
    cost = 0.0
    n_free = 0
    h, w = distance_px.shape
    fx, fy, cx, cy = K[0], K[1], K[2], K[3]
    R = T_cam_world[:3, :3]
    t = T_cam_world[:3, 3]
    row = np.empty(M)
    active = np.empty(M, np.int64)
    w2 = weight * weight
    for s in range(samples.shape[0]):
        sx, sy, sz = samples[s, 0], samples[s, 1], samples[s, 2]
        if sy < min_height_m:
            continue
        qx = R[0, 0] * sx + R[0, 1] * sy + R[0, 2] * sz + t[0]
        qy = R[1, 0] * sx + R[1, 1] * sy + R[1, 2] * sz + t[1]
        qz = R[2, 0] * sx + R[2, 1] * sy + R[2, 2] * sz + t[2]
        if qz <= 0.1:
            continue
        u = fx * qx / qz + cx
        v = fy * qy / qz + cy
        if not (0.0 <= u < w - 1 and 0.0 <= v < h - 1):
            continue  # outside the image: nothing observed
        z_read = depth_m[int(v + 0.5), int(u + 0.5)]
        if z_read <= qz + margin_m:
            continue  # no reading, or one not clearly behind the point
        dt, ddu, ddv = _bilinear(distance_px, u, v)
        if dt <= 0.0:
            continue
        n_free += 1
        r = dt * qz / fx
        if r <= huber_m:
            wr = w2
            cost += 0.5 * w2 * r * r
        else:
            wr = w2 * huber_m / r
            cost += w2 * huber_m * (r - 0.5 * huber_m)
        # dr/dq = (z/fx) (∂DT/∂u du/dq + ∂DT/∂v dv/dq) + DT/fx · ∂z/∂q
        c = qz / fx
        gx = c * ddu * fx / qz
        gy = c * ddv * fy / qz
        gz = c * (-ddu * fx * qx / (qz * qz) - ddv * fy * qy / (qz * qz)) + dt / fx
        # to world: dr/ds = Rᵀ dr/dq
        mx = R[0, 0] * gx + R[1, 0] * gy + R[2, 0] * gz
        my = R[0, 1] * gx + R[1, 1] * gy + R[2, 1] * gz
        mz = R[0, 2] * gx + R[1, 2] * gy + R[2, 2] * gz
        accumulate_residual(A, g, row, active, moves[owner[s]], omega, pivot, sx, sy, sz, mx, my, mz, wr, r)
    mirror(A)
    return A, g, cost, n_free
