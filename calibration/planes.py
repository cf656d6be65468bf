"""Planes in a camera frame: RANSAC (open3d) and a robust weighted-PCA refit.

A plane is ``{p : normal · p = offset_m}`` with a unit normal pointing *away* from the camera
centre, so ``offset_m`` > 0 is the camera's distance to the plane.  Seen from two cameras, the
same surface then has normals that map onto each other by the cameras' relative rotation
(``normal_cam0 = R_cam0_cam1 @ normal_cam1``) and offsets related by
``offset_cam0 = offset_cam1 + normal_cam0 · t_cam0_cam1``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from gtcapture.depth_model import axial_sigma_m, noise_model

_O3D_RANDOM = threading.Lock()
# Points are weighted by the depth noise of a Kinect v2 (Fankhauser 2015) at normal incidence:
# only the relative weights over depth matter, and v1's grow the same way.
WEIGHT_NOISE_MODEL = noise_model("v2")


@dataclass(frozen=True)
class Plane:
    """normal : (3,) unit, pointing away from the camera; offset_m : camera-to-plane distance, m."""

    normal: np.ndarray
    offset_m: float

    def distance_m(self, points: np.ndarray) -> np.ndarray:
        """Signed distances (N,) m of points (N, 3) in the plane's frame; > 0 behind the plane."""
        return points @ self.normal - self.offset_m

    def transformed(self, T_b_a: np.ndarray) -> "Plane":
        """The same plane expressed in frame b, given T_b_a (4, 4)."""
        normal = T_b_a[:3, :3] @ self.normal
        return Plane(normal, float(self.offset_m + normal @ T_b_a[:3, 3]))


def oriented(normal: np.ndarray, offset_m: float) -> Plane:
    """Normalise (normal, offset) and flip both so the normal points away from the origin."""
    norm = np.linalg.norm(normal)
    normal, offset_m = np.asarray(normal, dtype=np.float64) / norm, float(offset_m) / norm
    if offset_m < 0.0:
        normal, offset_m = -normal, -offset_m
    return Plane(normal, offset_m)


def segment_plane(points: np.ndarray, threshold_m: float, *, iterations: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """open3d RANSAC plane of points (N, 3): coefficients (a, b, c, d) of a·x + b·y + c·z + d = 0
    and the inlier indices (M,).  Seeded, and safe to call from several threads."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    with _O3D_RANDOM:  # open3d's generator is global: seeding and sampling must not interleave across threads
        o3d.utility.random.seed(seed)
        coeffs, inliers = cloud.segment_plane(distance_threshold=threshold_m, ransac_n=3, num_iterations=iterations)
    return np.asarray(coeffs, dtype=np.float64), np.asarray(inliers, dtype=np.int64)


def ransac_plane(points: np.ndarray, threshold_m: float, *, iterations: int = 200,
                 max_points: int = 4000, seed: int = 0) -> Plane:
    """RANSAC plane of points (N, 3) (`segment_plane`) fitted to a random subset of at most
    `max_points` (a board-sized crop fits in about a millisecond)."""
    rng = np.random.default_rng(seed)
    sample = points if len(points) <= max_points else points[rng.choice(len(points), max_points, replace=False)]
    (a, b, c, d), _ = segment_plane(sample, threshold_m, iterations=iterations, seed=seed)
    return oriented(np.array([a, b, c]), -d)


def weighted_pca_plane(points: np.ndarray, weights: np.ndarray | None = None) -> Plane:
    """Least-squares plane of points (N, 3) with per-point weights (N,): the weighted centroid
    and the eigenvector of the smallest eigenvalue of the weighted scatter matrix."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=np.float64)
    centroid = (w @ points) / w.sum()
    centred = points - centroid
    scatter = (centred * w[:, None]).T @ centred
    _, vecs = np.linalg.eigh(scatter)
    normal = vecs[:, 0]
    return oriented(normal, normal @ centroid)


def robust_plane(points: np.ndarray, initial: Plane, *, huber_m: float = 0.004, iterations: int = 3) -> tuple[Plane, np.ndarray]:
    """Refit a plane by iteratively reweighted weighted PCA (Huber weights on the residual,
    times 1/σ² of the Kinect v2 depth noise model at normal incidence, gtcapture.depth_model).  Returns the plane and the residuals (N,) m.

    Hand-written because it is a few lines of numpy; open3d offers no weighted plane fit.
    """
    base = 1.0 / axial_sigma_m(WEIGHT_NOISE_MODEL, points[:, 2]) ** 2
    plane = initial
    for _ in range(iterations):
        r = np.abs(plane.distance_m(points))
        huber = np.where(r <= huber_m, 1.0, huber_m / np.maximum(r, 1e-12))
        plane = weighted_pca_plane(points, base * huber)
    return plane, plane.distance_m(points)


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes u, v with u × v = normal; u is as close to the camera's
    x axis as the plane allows, so in-plane coordinates read like the image."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - (ref @ normal) * normal
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(normal, u)])
