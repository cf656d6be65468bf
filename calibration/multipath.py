"""Multipath compensation of time-of-flight depth before it is used for calibration.

A Kinect v2 reads concave scenes too far: the board above the floor, the floor near a wall
(`gtcapture.multipath`, one-bounce Lambertian model).  Following Fuchs ("Multipath interference
compensation in time-of-flight camera images", ICPR 2010), the error is predicted from the
measured depth image itself — its points and the normals of its smoothed surface — and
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
from gtcapture.camera import CameraIntrinsics
from gtcapture.multipath import DEFAULT_ALBEDO, multipath_bias_image

TIME_OF_FLIGHT_MODELS = ("kinect-v2",)
# Normals come from the depth smoothed by a Gaussian of this σ (px) over valid pixels; a pixel
# whose depth differs from the smoothed one by more than EDGE_M sits at a depth step (its
# normal mixes two surfaces) and is left out of the prediction.
NORMAL_SMOOTHING_PX = 3.0
EDGE_M = 0.03


@dataclasses.dataclass(frozen=True)
class MultipathCompensation:
    """albedo : the Lambertian albedo assumed for every surface; grid_px : receivers on every
    grid_px-th pixel (senders twice as fine); iterations : fixed-point steps."""

    albedo: float = DEFAULT_ALBEDO
    grid_px: int = 24
    iterations: int = 2


def applies_to(intrinsics: CameraIntrinsics) -> bool:
    """Whether the camera measures by time of flight (its multipath is compensated)."""
    return intrinsics.model in TIME_OF_FLIGHT_MODELS


def surface_normals(z_m: np.ndarray, dirs_cam: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals of the depth image z_m (H, W) m (0 or NaN = none) along the
    pixel rays dirs_cam (H, W, 3, z = 1), from the depth smoothed over valid pixels; NaN
    where there is no depth or at a depth step."""
    valid = np.isfinite(z_m) & (z_m > 0)
    z = np.where(valid, z_m, 0.0).astype(np.float32)
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), NORMAL_SMOOTHING_PX)
    smooth = cv2.GaussianBlur(z, (0, 0), NORMAL_SMOOTHING_PX) / np.maximum(weight, 1e-6)
    points = dirs_cam * smooth[..., None]
    normals = np.cross(np.gradient(points, axis=1), np.gradient(points, axis=0))
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-12)
    bad = ~valid | (np.abs(z - smooth) > EDGE_M) | (weight < 0.5)
    normals[bad] = np.nan
    return normals


def multipath_bias_from_depth(z_m: np.ndarray, intrinsics: CameraIntrinsics,
                              compensation: MultipathCompensation = MultipathCompensation()) -> np.ndarray:
    """The predicted multipath error (H, W) float32 m (along the optical axis) of a measured
    depth image z_m (H, W) m (0 = none): the one-bounce model on the image corrected by the
    previous prediction, `compensation.iterations` times."""
    dirs = intrinsics.pixel_rays().reshape(intrinsics.height, intrinsics.width, 3)
    valid = np.isfinite(z_m) & (z_m > 0)
    measured = np.where(valid, z_m, np.nan).astype(np.float32)
    bias = np.zeros(z_m.shape, np.float32)
    for _ in range(compensation.iterations):
        corrected = measured - bias
        bias = multipath_bias_image(corrected, surface_normals(corrected, dirs), dirs, intrinsics.fx,
                                    grid_px=compensation.grid_px, albedo=compensation.albedo)
    return np.where(valid, bias, 0.0).astype(np.float32)


def corrected_points(points_cam: np.ndarray, bias_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Points (N, 3) m moved along their rays by minus the depth error bias_m (H, W) m at
    their pixels (the nearest pixel)."""
    p = np.asarray(points_cam, dtype=np.float64)
    u = np.clip(np.rint(intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx), 0, intrinsics.width - 1).astype(int)
    v = np.clip(np.rint(intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy), 0, intrinsics.height - 1).astype(int)
    z = p[:, 2]
    return p * ((z - bias_m[v, u]) / z)[:, None]


def compensated_pose(pose: BoardPose, bias_a_m: np.ndarray, bias_b_m: np.ndarray, intrinsics_a: CameraIntrinsics,
                     intrinsics_b: CameraIntrinsics) -> BoardPose:
    """The pose with each camera's board points corrected by its predicted error image
    (bias_a_m, bias_b_m (H, W) m, None = leave that camera alone) and the planes and centres
    refitted to them."""
    changes = {}
    for side, bias, intr in (("a", bias_a_m, intrinsics_a), ("b", bias_b_m, intrinsics_b)):
        if bias is None:
            continue
        points = corrected_points(getattr(pose, f"points_{side}"), bias, intr)
        plane, _ = robust_plane(points, getattr(pose, f"plane_{side}"))
        center = getattr(pose, f"center_{side}")
        changes.update({f"points_{side}": points, f"plane_{side}": plane,
                        f"center_{side}": center - plane.distance_m(center[None])[0] * plane.normal})
    return dataclasses.replace(pose, **changes)
