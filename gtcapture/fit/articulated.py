"""Skeleton fit v2 (``--model capsules-v2``): the capsule body of gtcapture.fit.skeleton with
anatomical joints (gtcapture.fit.joints: hinge elbows and knees, soft ranges of motion), fitted
by Levenberg–Marquardt on the small normal equations that the numba kernel
(gtcapture.fit.capsule_kernel) accumulates point by point.

A frame's pose minimises the Huber sum of the signed point-to-capsule distances plus, as plain
least squares: a pull towards the constant-velocity prediction from the two previous frames (not
towards the previous frame, whose pull lags fast motion), a pull of the balls towards the
T-pose (it picks the twist a round capsule cannot see), the pelvis pulled upright (tilt only),
and the soft ranges of motion.  Prior weights are per 1500 points (`N_REF_POINTS`) and scale
with the frame's point count, as in v1.

Parameters x: root position (3, m), then every FITTED_JOINTS joint's parameters (a ball's
rotation vector, a hinge's angle, rad); the root's rotation is the Hip ball's.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gtcapture.body import JOINT_NAMES, PARENT_INDEX, BodyDimensions, is_descendant, tpose_offsets
from gtcapture.errors import InputError
from gtcapture.fit.capsule_kernel import (
    articulated_pose,
    normal_equations,
    rotation_and_left_jacobian,
    signed_distances,
)
from gtcapture.fit.free_space import (
    FREE_MARGIN_M,
    MIN_HEIGHT_M,
    FreeSpaceView,
    capsule_surface_samples,
    free_space_normal_equations,
)
from gtcapture.fit.joints import FITTED_JOINTS, FittedJoint, parameters_from_rotvecs
from gtcapture.fit.skeleton import GIRTH_REGIONS, CapsuleBody, _skew

_IDX = {n: i for i, n in enumerate(JOINT_NAMES)}
N_REF_POINTS = 1500
# LM stops when a step lowers the cost by less than STOP_RELATIVE of it or moves no parameter
# more than STOP_STEP (rad or m)
STOP_RELATIVE = 1e-3
STOP_STEP = 1e-3
# no step moves a parameter by more than MAX_STEP (rad or m): Gauss–Newton steps far outside
# the capsules' reach jump into wrong minima
MAX_STEP = 0.2
# The head (a near-sphere) and the feet show little of their rotation, and a straight arm none
# of its twist (which a hinge elbow would otherwise take up; measured on upper-arms: shoulder
# twist error 36° / 49° with the plain pull, 10° / 4° with ×4): stronger rest pulls.
_REST_WEAK = {"Head": 6.0, "LFoot": 6.0, "RFoot": 6.0, "LShoulder": 4.0, "RShoulder": 4.0}


@dataclass(frozen=True)
class FrameResult:
    """One frame's fit: x parameters, residual_m (N,) signed distances of the frame's points,
    nearest (N,) capsule index of each point, cost the final objective (priors included)."""

    x: np.ndarray
    residual_m: np.ndarray
    nearest: np.ndarray
    cost: float


@dataclass(frozen=True)
class CameraTimes:
    """When the cameras saw a frame fitted at one time: camera (N,) int each point's camera
    (indexing offset_s and the frame's views), offset_s (C,) s each camera's exposure time less
    the frame's, velocity (n,) the parameters' rate of change per second (the constant-velocity
    estimate).  Free-running cameras (Kinect v2 have no sync) see a moving limb up to half a
    frame period apart: 17 ms at 1.5 m/s is 2.5 cm."""

    camera: np.ndarray
    offset_s: np.ndarray
    velocity: np.ndarray


class ArticulatedFitter:
    """Levenberg–Marquardt fit of one frame of the capsule body with anatomical joints.

    dims : the subject's BodyDimensions; girth : multiplier on the capsule radii, one number or
    {GIRTH_REGIONS entry: multiplier} (a region left out: 1); clothing_m : added after it to
    the radius of every clothed capsule (CapsuleBody.clothed), m;
    joints : the fitted joints (FITTED_JOINTS, or joints.all_balls() for free 3-DOF elbows and
    knees); huber_m : Huber scale, m; predict_w, rest_w, upright_w, rom_w : prior weights (per
    rad or m, against point distances in m, per N_REF_POINTS points); free_space_w : weight of
    the free-space residuals (gtcapture.fit.free_space, Huber-robust at huber_m; per m, per
    N_REF_POINTS points), used when fit_frame is given camera views — 0.6 measured on 6 s
    two-Kinect trials (bench/bench_skeleton_fit.py): mean joint error upper-arms 19.5 mm, CMU
    131_01 33.4, 131_03 38.3, Bandai run 38.4 (without the term 19.6 / 33.1 / 48.9 / 38.0; at
    1.0 19.4 / 36.1 / 48.9 / 38.5 and without the Huber loss 19.4 / 46.2 / 57.9 / 37.6; at 0.3
    a sparsely seen arm is no longer held in the silhouettes, tests/test_free_space.py);
    iterations : LM steps.
    """

    def __init__(self, dims: BodyDimensions, *, girth: float | dict[str, float] = 1.0, clothing_m: float = 0.0, joints: tuple[FittedJoint, ...] = FITTED_JOINTS,
                 huber_m: float = 0.015, predict_w: float = 0.15, rest_w: float = 0.05, upright_w: float = 3.0,
                 rom_w: float = 3.0, free_space_w: float = 0.6, iterations: int = 8):
        if [j.name for j in joints] != [j.name for j in FITTED_JOINTS]:
            raise InputError(f"joints must be {[j.name for j in FITTED_JOINTS]} in that order")
        if isinstance(girth, dict) and set(girth) - set(GIRTH_REGIONS):
            raise InputError(f"unknown girth regions {sorted(set(girth) - set(GIRTH_REGIONS))}; known: {list(GIRTH_REGIONS)}")
        self.dims, self.girth, self.joints = dims, girth, joints
        self.body = CapsuleBody(dims)
        self.clothing_m = clothing_m
        clothed = clothing_m * self.body.clothed
        self.girth_by_region = (np.array([girth.get(r, 1.0) for r in GIRTH_REGIONS]) if isinstance(girth, dict)
                                else np.full(len(GIRTH_REGIONS), float(girth)))
        g = self.girth_by_region[self.body.region]
        self.r0, self.r1 = g * self.body.r0 + clothed, g * self.body.r1 + clothed
        self.huber_m, self.iterations = huber_m, iterations
        self.predict_w, self.rest_w, self.upright_w, self.rom_w = predict_w, rest_w, upright_w, rom_w
        self.free_space_w = free_space_w
        self._joint_index = np.array([_IDX[j.name] for j in joints])
        self._dof_joint = np.concatenate([[k] * j.n_dof for k, j in enumerate(joints)])  # (D,) joint of each DOF
        self._dof_start = np.cumsum([0] + [j.n_dof for j in joints])[:-1]
        self.n_params = 3 + len(self._dof_joint)
        self.moves = np.array([[is_descendant(int(b), int(self._joint_index[k])) for k in self._dof_joint]
                               for b in self.body.bone])
        rest = np.zeros(self.n_params)
        for k, j in enumerate(joints):
            if j.hinge_axis is None and k > 0:
                rest[3 + self._dof_start[k]:3 + self._dof_start[k] + 3] = _REST_WEAK.get(j.name, 1.0)
        self._rest_scale = rest  # per parameter: rest-pull multiplier (balls below the root only)
        self._offsets = tpose_offsets(dims)[0]
        self._is_hinge = np.array([j.hinge_axis is not None for j in joints])
        self._hinge_axes = np.array([j.hinge_axis or (0.0, 0.0, 0.0) for j in joints], dtype=np.float64)
        # rotvecs = (x[3 + _gather] · _coef) reshaped (K, 3)
        self._gather = np.concatenate([self._dof_start[k] + (np.zeros(3, int) if j.hinge_axis else np.arange(3))
                                       for k, j in enumerate(joints)])
        self._coef = np.concatenate([np.asarray(j.hinge_axis) if j.hinge_axis else np.ones(3) for j in joints])
        hinges = [k for k in range(1, len(joints)) if joints[k].hinge_axis is not None]
        balls = [k for k in range(1, len(joints)) if joints[k].hinge_axis is None]
        self._hinge_param = np.array([3 + self._dof_start[k] for k in hinges], dtype=int)
        self._hinge_lo = np.radians([joints[k].lo_deg for k in hinges])
        self._hinge_hi = np.radians([joints[k].hi_deg for k in hinges])
        self._ball_param = [3 + int(self._dof_start[k]) for k in balls]
        self._ball_hi = np.radians([joints[k].hi_deg for k in balls])

    @functools.cached_property
    def _samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The free-space term's surface samples: owner capsule (S,), bone (S,) and position in
        the bone's T-pose frame (S, 3) m (made when first needed: the shape fit makes many
        fitters that never use them)."""
        samples, owner = capsule_surface_samples(self.body.a_rest, self.body.b_rest, self.r0, self.r1)
        bone = self.body.bone[owner]
        return owner, bone, samples - self.body.rest[bone]

    @property
    def sample_owner(self) -> np.ndarray:
        """(S,) capsule index of each of the free-space term's surface samples."""
        return self._samples[0]

    # -- kinematics ---------------------------------------------------------------------------
    def rotvecs(self, x: np.ndarray) -> np.ndarray:
        """(K, 3) rotation vectors of the fitted joints."""
        return (x[3 + self._gather] * self._coef).reshape(-1, 3)

    def R_local(self, x: np.ndarray) -> np.ndarray:
        """(J, 3, 3) R_parent_joint: identity except the fitted joints'."""
        R = np.broadcast_to(np.eye(3), (len(JOINT_NAMES), 3, 3)).copy()
        R[self._joint_index] = Rotation.from_rotvec(self.rotvecs(x)).as_matrix()
        return R

    def kinematics(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """p_world_joint (J, 3) m, R_world_joint (J, 3, 3), and per DOF the world rotation axis
        omega (D, 3) per unit parameter change and its pivot (D, 3) m."""
        return articulated_pose(np.ascontiguousarray(x[:3]), self.rotvecs(x), self._joint_index, self._hinge_axes,
                                self._is_hinge, PARENT_INDEX, self._offsets)

    def pose(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_world_joint (J, 3) m and R_world_joint (J, 3, 3) of parameters x."""
        return self.kinematics(x)[:2]

    def capsules(self, p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World capsule axes a, b (P, 3) of a pose."""
        Rb, pb = R[self.body.bone], p[self.body.bone]
        return (np.einsum("pij,pj->pi", Rb, self.body._a_local) + pb,
                np.einsum("pij,pj->pi", Rb, self.body._b_local) + pb)

    def surface_samples(self, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """World surface samples (S, 3) m of the free-space term on a pose's capsules."""
        _, bone, local = self._samples
        return np.einsum("sij,sj->si", R[bone], local) + p[bone]

    def signed_distance(self, x: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N,) m of points (N, 3) to the posed surface and the nearest capsule (N,)."""
        a, b = self.capsules(*self.pose(x))
        return signed_distances(np.ascontiguousarray(points_world, dtype=np.float64), a, b, self.r0, self.r1)

    # -- objective ----------------------------------------------------------------------------
    def _priors(self, x: np.ndarray, x_pred: np.ndarray | None, scale: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The priors' normal equations: A (n, n), g (n,) and cost ½|r|² (weights per scale·N_REF_POINTS)."""
        diag = scale * self.rest_w**2 * self._rest_scale**2
        g = diag * x
        cost = 0.5 * float(g @ x)
        if x_pred is not None and self.predict_w > 0:
            wp = scale * self.predict_w**2
            diag = diag + wp
            g = g + wp * (x - x_pred)
            cost += 0.5 * wp * float((x - x_pred) @ (x - x_pred))
        A = np.diag(diag)
        # pelvis upright: r = w (R e_y)[x, z]; d(R e_y) = ω × (R e_y), ω = J_l(θ) δθ
        R0, Jl0 = rotation_and_left_jacobian(np.ascontiguousarray(x[3:6]))
        up = R0[:, 1]
        w_up = np.sqrt(scale) * self.upright_w
        r_up = w_up * up[[0, 2]]
        J_up = (-w_up * _skew(up) @ Jl0)[[0, 2]]
        A[3:6, 3:6] += J_up.T @ J_up
        g[3:6] += J_up.T @ r_up
        cost += 0.5 * float(r_up @ r_up)
        # soft ranges of motion
        w2 = scale * self.rom_w**2
        h = self._hinge_param
        excess = np.maximum(x[h] - self._hinge_hi, 0.0) + np.minimum(x[h] - self._hinge_lo, 0.0)
        A[h, h] += w2 * (excess != 0.0)
        g[h] += w2 * excess
        cost += 0.5 * w2 * float(excess @ excess)
        for i, hi in zip(self._ball_param, self._ball_hi):
            v = x[i:i + 3]
            angle = float(np.linalg.norm(v))
            if angle > hi:
                u = v / angle
                A[i:i + 3, i:i + 3] += w2 * np.outer(u, u)
                g[i:i + 3] += w2 * (angle - hi) * u
                cost += 0.5 * w2 * (angle - hi) ** 2
        return A, g, cost

    def pose_prior_residuals(self, x: np.ndarray, R_world_joint: np.ndarray, scale: float) -> np.ndarray:
        """The priors of fit_frame without a prediction, as residuals (n + 2,) for a least-squares
        problem over poses: the balls' pull towards the T-pose (one per parameter, zero for the
        root and the hinges) and the pelvis upright (the x and z of its up axis), weights per
        scale·N_REF_POINTS points; R_world_joint (J, 3, 3) the pose of x.  (The ranges of motion
        are left out: for standing frames.)"""
        w = np.sqrt(scale)
        return np.concatenate([w * self.rest_w * self._rest_scale * x, w * self.upright_w * R_world_joint[0][[0, 2], 1]])

    def free_space(self, x: np.ndarray, views, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, float, int]:
        """The free-space term of parameters x over camera views (FreeSpaceView, None for a
        camera left out): normal equations A (n, n), g (n,), cost and the number of (sample,
        camera) pairs in free space; weight free_space_w per scale·N_REF_POINTS points."""
        p, R, omega, pivot = self.kinematics(x)
        A = np.zeros((self.n_params, self.n_params))
        g = np.zeros(self.n_params)
        cost, n_free = 0.0, 0
        for view in views:
            if view is not None:
                Av, gv, cv, nv = self._free_space_view(self.surface_samples(p, R), omega, pivot, view, scale)
                A, g, cost, n_free = A + Av, g + gv, cost + cv, n_free + nv
        return A, g, cost, n_free

    def _free_space_view(self, samples, omega, pivot, view, scale):
        return free_space_normal_equations(samples, self.sample_owner, self.moves, omega, pivot, view.distance_px,
                                           view.depth_m, view.K, view.T_cam_world, FREE_MARGIN_M, MIN_HEIGHT_M,
                                           np.sqrt(scale) * self.free_space_w, self.huber_m)

    def _evaluate(self, x, pts, bounds, shifts, x_pred, scale, views):
        """Normal equations, cost, distances and nearest capsules of the points pts (N, 3),
        sorted by camera: camera c's are pts[bounds[c]:bounds[c + 1]], compared with the pose
        x + shifts[c] (its exposure time's; shifts (C, n)), as is its view views[c]."""
        A = np.zeros((self.n_params, self.n_params))
        g = np.zeros(self.n_params)
        cost = 0.0
        dist = np.empty(len(pts))
        nearest = np.empty(len(pts), np.int64)
        at_x = None  # the pose x's kinematics, for the cameras not moved on
        for c, shift in enumerate(shifts):
            view = views[c] if views and c < len(views) and self.free_space_w > 0 else None
            lo, hi = bounds[c], bounds[c + 1]
            if hi == lo and view is None:
                continue
            if shift.any():
                p, R, omega, pivot = self.kinematics(x + shift)
            else:
                at_x = self.kinematics(x) if at_x is None else at_x
                p, R, omega, pivot = at_x
            if hi > lo:
                a, b = self.capsules(p, R)
                # the kernel's columns: root translation, then the DOFs — the parameter order
                Ac, gc, cc, dist[lo:hi], nearest[lo:hi] = normal_equations(pts[lo:hi], a, b, self.r0, self.r1,
                                                                          self.moves, omega, pivot, self.huber_m)
                A, g, cost = A + Ac, g + gc, cost + cc
            if view is not None:
                Av, gv, cv, _ = self._free_space_view(self.surface_samples(p, R), omega, pivot, view, scale)
                A, g, cost = A + Av, g + gv, cost + cv
        Ap, gp, cp = self._priors(x, x_pred, scale)
        return A + Ap, g + gp, cost + cp, dist, nearest

    def fit_frame(self, points_world: np.ndarray, x_start: np.ndarray, x_pred: np.ndarray | None = None, *,
                  iterations: int | None = None, views: tuple[FreeSpaceView | None, ...] | None = None,
                  times: CameraTimes | None = None) -> FrameResult:
        """Fit points (N, 3) world metres from x_start, pulled towards x_pred (None: no pull);
        views: the frame's FreeSpaceView per camera (None entries for cameras left out) for the
        free-space term, None: without it; times: when each camera saw the frame (its points and
        its view are compared with the pose moved on to that time), None: all at the frame's time."""
        pts = np.ascontiguousarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be (N, 3) world metres, got {pts.shape}")
        scale = len(pts) / N_REF_POINTS
        n_cams = max(len(views) if views else 1, len(times.offset_s) if times is not None else 1)
        if times is None:
            order, bounds = np.arange(len(pts)), np.r_[0, np.full(n_cams, len(pts))]
            shifts = np.zeros((n_cams, self.n_params))
        else:
            if times.camera.shape != (len(pts),) or (len(pts) and not 0 <= times.camera.min() <= times.camera.max()
                                                     < len(times.offset_s)):
                raise InputError(f"times.camera must give each of the {len(pts)} points one of the "
                                 f"{len(times.offset_s)} cameras of times.offset_s, got {times.camera.shape} "
                                 f"{np.unique(times.camera)[:8]}")
            order = np.argsort(times.camera, kind="stable")
            bounds = np.searchsorted(times.camera[order], np.arange(n_cams + 1))
            offsets = np.zeros(n_cams)
            offsets[:len(times.offset_s)] = times.offset_s
            shifts = offsets[:, None] * times.velocity[None, :]
        pts = pts[order]
        x = np.array(x_start, dtype=np.float64)
        A, g, cost, dist, nearest = self._evaluate(x, pts, bounds, shifts, x_pred, scale, views)
        lam = 1e-2
        for _ in range(iterations or self.iterations):
            H = A + lam * np.diag(np.diag(A) + 1e-6 * np.trace(A) / len(x))
            dx = -np.linalg.solve(H, g)
            dx *= min(1.0, MAX_STEP / max(float(np.max(np.abs(dx))), 1e-12))
            x_new = x + dx
            A2, g2, cost2, dist2, nearest2 = self._evaluate(x_new, pts, bounds, shifts, x_pred, scale, views)
            if cost2 < cost:
                converged = cost - cost2 < STOP_RELATIVE * cost or np.max(np.abs(dx)) < STOP_STEP
                x, A, g, cost, dist, nearest = x_new, A2, g2, cost2, dist2, nearest2
                lam = max(lam / 3.0, 1e-7)
                if converged:
                    break
            else:
                lam *= 5.0
        back = np.empty_like(order)
        back[order] = np.arange(len(order))
        return FrameResult(x, dist[back], nearest[back], cost)

    # -- conversions --------------------------------------------------------------------------
    def to_rotvec_layout(self, x: np.ndarray) -> np.ndarray:
        """Parameters in the v1 layout (gtcapture.fit.skeleton: root position, then a rotation
        vector per FREE_JOINTS joint), (3 + 3K,)."""
        return np.concatenate([x[:3], self.rotvecs(x).reshape(-1)])

    def from_rotvec_layout(self, x_rotvec: np.ndarray) -> np.ndarray:
        """Inverse of to_rotvec_layout (hinges keep the on-axis part)."""
        return np.concatenate([x_rotvec[:3], parameters_from_rotvecs(self.joints, x_rotvec[3:].reshape(-1, 3))])
