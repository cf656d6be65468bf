"""Numba kernels of the capsule body: point-to-surface distances and the Gauss–Newton normal
equations of their robust (Huber) sum, accumulated point by point without forming the Jacobian.

The readable reference is `gtcapture.fit.skeleton.CapsuleBody.distance_and_jacobian` (numpy, the
whole (N, P) distance table and the (N, D) Jacobian); tests check these kernels against it.

A rotational degree of freedom d turns the capsules below its joint about the world axis
omega[d] (3,) through the point pivot[d] (3,); relative to the capsule the point p then moves by
−ω_d × (p − pivot_d), and a root translation δ moves it by −δ.  The distance r to the nearest
capsule changes with that relative motion u by m · u, m = n − (r1 − r0)/|ab|² · ab: n the unit
direction from the nearest axis point to the point, the second term the taper (the radius
changes as the nearest axis point slides along the axis; zero at the rounded ends).  Unlike the
reference, which neglects the taper, these are the exact derivatives.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _nearest(px, py, pz, a, b, r0, r1):
    """Index, signed distance, offset (3) from the nearest axis point, its length, and the
    taper term k (3) = (r1 − r0)/|ab|² · ab where the nearest axis point is inside the segment
    (the radius there moves with the point along the axis), else 0."""
    best = -1
    best_d = 1e300
    bo0 = bo1 = bo2 = 0.0
    best_len = 0.0
    k0 = k1 = k2 = 0.0
    for p in range(a.shape[0]):
        abx, aby, abz = b[p, 0] - a[p, 0], b[p, 1] - a[p, 1], b[p, 2] - a[p, 2]
        dx, dy, dz = px - a[p, 0], py - a[p, 1], pz - a[p, 2]
        ll = abx * abx + aby * aby + abz * abz
        t_free = (dx * abx + dy * aby + dz * abz) / ll
        t = min(max(t_free, 0.0), 1.0)
        ox, oy, oz = dx - t * abx, dy - t * aby, dz - t * abz
        length = np.sqrt(ox * ox + oy * oy + oz * oz)
        d = length - (r0[p] + t * (r1[p] - r0[p]))
        if d < best_d:
            best, best_d, bo0, bo1, bo2, best_len = p, d, ox, oy, oz, length
            kk = (r1[p] - r0[p]) / ll if 0.0 < t_free < 1.0 else 0.0
            k0, k1, k2 = kk * abx, kk * aby, kk * abz
    return best, best_d, bo0, bo1, bo2, best_len, k0, k1, k2


@numba.njit(cache=True, nogil=True)
def signed_distances(points, a, b, r0, r1):
    """Signed distances (N,) metres of points (N, 3) to the nearest of P capsules (axis a→b (P, 3),
    radii r0→r1 (P,)), and the index (N,) of that capsule."""
    n = points.shape[0]
    dist = np.empty(n)
    nearest = np.empty(n, np.int64)
    for i in range(n):
        p, d, _, _, _, _, _, _, _ = _nearest(points[i, 0], points[i, 1], points[i, 2], a, b, r0, r1)
        dist[i] = d
        nearest[i] = p
    return dist, nearest


@numba.njit(cache=True, nogil=True)
def accumulate_residual(A, g, row, active, moves_p, omega, pivot, px, py, pz, mx, my, mz, w, r):
    """Add one residual r, weighted w (IRLS), to the Gauss–Newton normal equations A (M, M)
    (upper triangle; `mirror` fills the rest) and g (M,).  Its gradient with respect to the
    world position (px, py, pz) of the point it belongs to is (mx, my, mz); the point moves
    with +δ under a root translation δ and with ω_d × (p − pivot_d) under each DOF d it is
    carried by (moves_p (D,) bool).  row (M,) and active (M,) int are scratch."""
    row[0], row[1], row[2] = mx, my, mz
    active[0], active[1], active[2] = 0, 1, 2
    k = 3
    for d in range(omega.shape[0]):
        if moves_p[d]:
            vx, vy, vz = px - pivot[d, 0], py - pivot[d, 1], pz - pivot[d, 2]
            # m · (ω × v) = ω · (v × m)
            row[3 + d] = (omega[d, 0] * (vy * mz - vz * my) + omega[d, 1] * (vz * mx - vx * mz)
                          + omega[d, 2] * (vx * my - vy * mx))
            active[k] = 3 + d
            k += 1
    for u in range(k):
        iu = active[u]
        wu = w * row[iu]
        g[iu] += wu * r
        for v in range(u, k):
            A[iu, active[v]] += wu * row[active[v]]


@numba.njit(cache=True, nogil=True)
def mirror(A):
    """Copy the upper triangle of A (M, M) into its lower one, in place."""
    for u in range(A.shape[0]):
        for v in range(u):
            A[u, v] = A[v, u]


@numba.njit(cache=True, nogil=True)
def normal_equations(points, a, b, r0, r1, moves, omega, pivot, huber_m):
    """Gauss–Newton normal equations of Σ ρ(r_i), ρ the Huber function of scale huber_m.

    points (N, 3) world metres; capsules a, b (P, 3), r0, r1 (P,); moves (P, D) bool: capsule p
    moves with rotational DOF d; omega, pivot (D, 3) world axes and pivots of the D rotational
    DOFs.  Parameters are ordered: root translation (3), then the D rotational DOFs.
    Returns JtWJ (3+D, 3+D), JtWr (3+D,) (IRLS weights w = ρ'(r)/r), the robust cost Σ ρ(r),
    the signed distances (N,) and the nearest capsule (N,).
    """
    n = points.shape[0]
    D = omega.shape[0]
    M = 3 + D
    A = np.zeros((M, M))
    g = np.zeros(M)
    cost = 0.0
    dist = np.empty(n)
    nearest = np.empty(n, np.int64)
    row = np.empty(M)
    active = np.empty(M, np.int64)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        p, r, ox, oy, oz, length, k0, k1, k2 = _nearest(px, py, pz, a, b, r0, r1)
        dist[i] = r
        nearest[i] = p
        inv = 1.0 / max(length, 1e-9)
        # m = n − k: the distance's gradient with respect to the point relative to the capsule
        nx, ny, nz = ox * inv - k0, oy * inv - k1, oz * inv - k2
        ar = abs(r)
        if ar <= huber_m:
            w = 1.0
            cost += 0.5 * r * r
        else:
            w = huber_m / ar
            cost += huber_m * (ar - 0.5 * huber_m)
        accumulate_residual(A, g, row, active, moves[p], omega, pivot, px, py, pz, -nx, -ny, -nz, w, r)
    mirror(A)
    return A, g, cost, dist, nearest


@numba.njit(cache=True, nogil=True)
def rotation_and_left_jacobian(rv):
    """R = exp([θ]×) (3, 3) and the left Jacobian J_l(θ) (3, 3) of SO(3) (Barfoot, *State
    Estimation for Robotics*, 2017, eqs. 7.14 and 7.77a) of a rotation vector θ (3,)."""
    phi = np.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2])
    K = np.zeros((3, 3))
    K[0, 1], K[0, 2], K[1, 2] = -rv[2], rv[1], -rv[0]
    K[1, 0], K[2, 0], K[2, 1] = rv[2], -rv[1], rv[0]
    KK = K @ K
    if phi < 1e-6:
        s, c1, c2 = 1.0, 0.5, 1.0 / 6.0
    else:
        s, c1, c2 = np.sin(phi) / phi, (1.0 - np.cos(phi)) / phi**2, (phi - np.sin(phi)) / phi**3
    R = np.eye(3) + s * K + c1 * KK
    J = np.eye(3) + c1 * K + c2 * KK
    return R, J


@numba.njit(cache=True, nogil=True)
def articulated_pose(root_m, rotvecs, joint_index, hinge_axes, is_hinge, parent, offsets):
    """Forward kinematics of the body with K fitted joints, and the world axes of their DOFs.

    root_m (3,) world metres; rotvecs (K, 3) rotation vectors of the fitted joints (index
    joint_index (K,) into the J body joints; the others keep the T-pose); hinge_axes (K, 3) and
    is_hinge (K,) bool; parent (J,) parent indices (−1 root); offsets (J, 3) T-pose offsets, m.
    Returns p (J, 3) m, R (J, 3, 3) world, omega (D, 3) and pivot (D, 3): a ball contributes the
    columns of R_world_parent J_l(θ), a hinge R_world_parent · axis (D = Σ 3 or 1).
    """
    J = parent.shape[0]
    R_local = np.zeros((J, 3, 3))
    for j in range(J):
        R_local[j] = np.eye(3)
    Jl = np.zeros((rotvecs.shape[0], 3, 3))
    for k in range(rotvecs.shape[0]):
        R_local[joint_index[k]], Jl[k] = rotation_and_left_jacobian(rotvecs[k])
    p = np.zeros((J, 3))
    R = np.zeros((J, 3, 3))
    for j in range(J):
        if parent[j] < 0:
            p[j] = root_m
            R[j] = R_local[j]
        else:
            p[j] = p[parent[j]] + R[parent[j]] @ offsets[j]
            R[j] = R[parent[j]] @ R_local[j]
    D = 0
    for k in range(rotvecs.shape[0]):
        D += 1 if is_hinge[k] else 3
    omega = np.zeros((D, 3))
    pivot = np.zeros((D, 3))
    d = 0
    for k in range(rotvecs.shape[0]):
        j = joint_index[k]
        Rp = np.eye(3) if parent[j] < 0 else R[parent[j]]
        if is_hinge[k]:
            omega[d] = Rp @ hinge_axes[k]
            pivot[d] = p[j]
            d += 1
        else:
            M = Rp @ Jl[k]
            for c in range(3):
                omega[d] = M[:, c]
                pivot[d] = p[j]
                d += 1
    return p, R, omega, pivot
