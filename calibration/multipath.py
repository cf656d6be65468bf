"""Multipath compensation of time-of-flight depth before it is used for calibration.

A Kinect v2 reads concave scenes too far: the board above the floor, the floor near a wall
(`gtcapture.multipath`, one-bounce Lambertian model).  Following Fuchs ("Multipath interference
compensation in time-of-flight camera images", ICPR 2010), the error is predicted from the
measured depth image itself — its points and the normals of its surface, small holes filled and
smoothed without smoothing over depth steps — and
subtracted; the prediction is repeated on the corrected depth (a fixed-point iteration: the
measured geometry is itself displaced by the error).  Applied to the depth the calibration fits
planes to: each still board pose's points (one representative frame of the pose gives the
image) and the background the floor is found in.  Structured-light cameras (Kinect v1) have no
multipath of this kind and are left alone.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from calibration.planes import robust_plane
from calibration.poses import BoardPose
from gtcapture.camera import CameraIntrinsics, project_points, strided_pixel_rays
from gtcapture.multipath import DEFAULT_ALBEDO, multipath_bias_image

TIME_OF_FLIGHT_MODELS = ("kinect-v2",)
# Normals come from the depth smoothed edge-preservingly (a bilateral filter over NORMAL_WINDOW_PX
# pixels, spatial σ NORMAL_SMOOTHING_PX, depth σ NORMAL_DEPTH_SIGMA_M: a step of several cm is
# not smoothed over, and missing readings, 0, are far from every depth), by central differences
# over ±NORMAL_STEP_PX.  Where those differences straddle a depth step (second difference
# > EDGE_M) the pixel takes the normal of the neighbour within ±FILL_PX of the most similar
# depth: the surfaces meeting at a junction are where multipath comes from, so their edges
# must keep sending.
NORMAL_WINDOW_PX = 9
NORMAL_SMOOTHING_PX = 3.0
NORMAL_DEPTH_SIGMA_M = 0.03
NORMAL_STEP_PX = 2
EDGE_M = 0.02
FILL_PX = 4
# Single missing readings (random dropouts, interference holes, flying pixels dropped at edges)
# are filled from their valid neighbours first, up to HOLE_PX pixels in: a sender sampled on a
# missing pixel would otherwise drop its whole cell's light.  Larger gaps (beyond range) stay.
HOLE_PX = 4


@dataclasses.dataclass(frozen=True)
class MultipathCompensation:
    """albedo : the Lambertian albedo assumed for every surface; grid_px : receivers on every
    grid_px-th pixel (senders twice as fine); iterations : fixed-point steps; max_bias_m : board
    points whose predicted error exceeds this are left out rather than corrected (None = keep
    all): near junctions (the hands on the board, its lower edge above the floor) the
    prediction is least certain."""

    albedo: float = DEFAULT_ALBEDO
    grid_px: int = 24
    iterations: int = 2
    max_bias_m: float | None = None


def applies_to(intrinsics: CameraIntrinsics) -> bool:
    """Whether the camera measures by time of flight (its multipath is compensated)."""
    return intrinsics.model in TIME_OF_FLIGHT_MODELS


def filled_holes(z_m: np.ndarray) -> np.ndarray:
    """(H, W) float32 m: the depth z_m (0 or NaN = none) with gaps up to HOLE_PX pixels from a
    reading filled by the mean of the readings around them (3 × 3, grown one pixel at a time)."""
    z = np.where(np.isfinite(z_m) & (z_m > 0), z_m, 0.0).astype(np.float32)
    for _ in range(HOLE_PX):
        valid = (z > 0).astype(np.float32)
        total = cv2.blur(z, (3, 3))
        count = cv2.blur(valid, (3, 3))
        z = np.where((z == 0) & (count > 0), total / np.maximum(count, 1e-6), z).astype(np.float32)
    return z


def surface_normals(z_m: np.ndarray, dirs_cam: np.ndarray, needed: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The depth z_m (H, W) m (0 or NaN = none) smoothed (H, W) m, 0 = none, and its (H, W, 3)
    unit normals along the pixel rays dirs_cam (H, W, 3, z = 1) (see NORMAL_* above), NaN
    where there is no depth.  needed : (H, W) bool, the pixels whose normals are used (default
    all); only those next to a depth step are filled from a neighbour."""
    valid = np.isfinite(z_m) & (z_m > 0)
    z = np.where(valid, z_m, 0.0).astype(np.float32)
    smooth = cv2.bilateralFilter(z, NORMAL_WINDOW_PX, NORMAL_DEPTH_SIGMA_M, NORMAL_SMOOTHING_PX)
    smooth = np.where(valid, smooth, 0.0).astype(np.float32)
    points = dirs_cam * smooth[..., None]
    k = NORMAL_STEP_PX
    du, dv = np.zeros_like(points), np.zeros_like(points)
    du[:, k:-k] = points[:, 2 * k:] - points[:, :-2 * k]
    dv[k:-k] = points[2 * k:] - points[:-2 * k]
    normals = np.cross(du, dv)
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-12)
    good = valid.copy()
    good[:, :k] = good[:, -k:] = good[:k] = good[-k:] = False
    for axis in (0, 1):
        before, after = np.roll(smooth, k, axis), np.roll(smooth, -k, axis)
        good &= (np.abs(before + after - 2.0 * smooth) <= EDGE_M) & (before > 0) & (after > 0)
    out = np.where(good[..., None], normals, np.nan).astype(np.float32)
    # Fill the pixels next to a step from the neighbour of the most similar depth.
    todo = valid & ~good & (True if needed is None else needed)
    rows, cols = np.nonzero(todo)
    h, w = z.shape
    best = np.full(len(rows), np.inf, np.float32)
    for dr in range(-FILL_PX, FILL_PX + 1):
        for dc in range(-FILL_PX, FILL_PX + 1):
            r, c = np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)
            gap = np.where(good[r, c], np.abs(smooth[r, c] - smooth[rows, cols]), np.inf)
            take = (gap < best) & (gap <= EDGE_M)
            best[take] = gap[take]
            out[rows[take], cols[take]] = normals[r[take], c[take]]
    return smooth, out


def sampled_pixels(shape: tuple[int, int], grid_px: int) -> np.ndarray:
    """(H, W) bool: the pixels `gtcapture.multipath.multipath_bias_image` samples on a grid of
    grid_px (receivers) and of half that (senders)."""
    mask = np.zeros(shape, bool)
    for step in (grid_px, max(grid_px // 2, 1)):
        mask[step // 2::step, step // 2::step] = True
    return mask


def multipath_bias_from_depth(z_m: np.ndarray, intrinsics: CameraIntrinsics,
                              compensation: MultipathCompensation = MultipathCompensation()) -> np.ndarray:
    """The predicted multipath error (H, W) float32 m (along the optical axis) of a measured
    depth image z_m (H, W) m (0 = none): the one-bounce model on the image corrected by the
    previous prediction, `compensation.iterations` times."""
    dirs = strided_pixel_rays(intrinsics)
    valid = np.isfinite(z_m) & (z_m > 0)
    measured = filled_holes(z_m)
    needed = sampled_pixels(z_m.shape, compensation.grid_px)
    bias = np.zeros(z_m.shape, np.float32)
    for _ in range(compensation.iterations):
        smooth, normals = surface_normals(np.where(measured > 0, measured - bias, 0.0), dirs, needed)
        bias = multipath_bias_image(np.where(smooth > 0, smooth, np.nan), normals, dirs, intrinsics.fx,
                                    grid_px=compensation.grid_px, albedo=compensation.albedo)
    return np.where(valid, bias, 0.0).astype(np.float32)


def bias_at_points(points_cam: np.ndarray, bias_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """The depth error image bias_m (H, W) m at the pixels (nearest) of points (N, 3) m: (N,) m."""
    uv = np.rint(project_points(np.asarray(points_cam, dtype=np.float64), intrinsics)).astype(int)
    u = np.clip(uv[:, 0], 0, intrinsics.width - 1)
    v = np.clip(uv[:, 1], 0, intrinsics.height - 1)
    return bias_m[v, u].astype(np.float64)


def corrected_points(points_cam: np.ndarray, bias_points_m: np.ndarray) -> np.ndarray:
    """Points (N, 3) m moved along their rays by minus their depth errors bias_points_m (N,) m
    (`bias_at_points`)."""
    p = np.asarray(points_cam, dtype=np.float64)
    return p * ((p[:, 2] - bias_points_m) / p[:, 2])[:, None]


def compensated_pose(pose: BoardPose, bias_a_m: np.ndarray, bias_b_m: np.ndarray, intrinsics_a: CameraIntrinsics,
                     intrinsics_b: CameraIntrinsics, compensation: MultipathCompensation = MultipathCompensation()
                     ) -> BoardPose:
    """The pose with each camera's board points corrected by its predicted error image
    (bias_a_m, bias_b_m (H, W) m, None = leave that camera alone), those predicted beyond
    compensation.max_bias_m left out (unless that would leave fewer than half), and the planes
    and centres refitted to them."""
    changes = {}
    for side, bias, intr in (("a", bias_a_m, intrinsics_a), ("b", bias_b_m, intrinsics_b)):
        if bias is None:
            continue
        points = getattr(pose, f"points_{side}")
        bias_points = bias_at_points(points, bias, intr)
        if compensation.max_bias_m is not None:
            small = np.abs(bias_points) <= compensation.max_bias_m
            if small.mean() >= 0.5:
                points, bias_points = points[small], bias_points[small]
        points = corrected_points(points, bias_points)
        plane, _ = robust_plane(points, getattr(pose, f"plane_{side}"))
        center = getattr(pose, f"center_{side}")
        changes.update({f"points_{side}": points, f"plane_{side}": plane,
                        f"center_{side}": center - plane.distance_m(center[None])[0] * plane.normal})
    return dataclasses.replace(pose, **changes)
