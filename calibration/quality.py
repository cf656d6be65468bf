"""Quality figures of a calibration and the pass/fail verdict.

Per pose (camera b's board points mapped into camera a against camera a's own plane of the
same pose): the signed offset (mm) and the angle between the normals (deg).  Leave-one-pose-
out: the extrinsics re-estimated without a pose predict it; the held-out offset and angle say
how well the calibration generalises.  Floor agreement: each camera's own floor mapped into the
reference camera against the reference camera's floor — an independent check, since the floor
is not used to estimate the extrinsics.  Coverage: where the board was in the world and how it
was tilted.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from calibration.extrinsics import closed_form, normal_spread, refine
from calibration.planes import Plane
from calibration.poses import BoardPose
from gtcapture.frames import apply_transform, invert_transform, rotation_angle_rad


@dataclass(frozen=True)
class QualityThresholds:
    """Pass/fail limits (stated in the report), at the accuracy the studio needs (2 mm, 0.1°
    between the cameras, 0.2° for the floor).  Good simulated recordings with Kinect v2 noise
    stay below 0.35 mm, 0.03° per pose and held-out pose and 0.2 mm, 0.04° between the floors
    (bench/bench_calibration.py), so the limits leave room for a real sensor's biases."""

    max_pose_offset_mm: float = 2.0
    max_pose_angle_deg: float = 0.1
    max_loo_offset_mm: float = 2.0
    max_loo_angle_deg: float = 0.15
    max_floor_angle_deg: float = 0.2
    max_floor_offset_mm: float = 5.0
    min_poses: int = 6
    # Coverage advice (warnings only).
    min_height_span_m: float = 0.3
    min_floor_area_m2: float = 0.25
    advised_tilt_deg: float = 10.0


def _angle_deg(n1: np.ndarray, n2: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(n1 @ n2, -1.0, 1.0))))


def pair_error(T_world_cam: dict[str, np.ndarray], T_world_cam_true: dict[str, np.ndarray], cam_a: str = "cam0",
               cam_b: str = "cam1") -> tuple[float, float]:
    """Rotation (deg) and translation (mm) of the calibrated T_a_b (from T_world_cam {cam: (4, 4)})
    against the true one (T_world_cam_true): the angle and length of T_a_b,trueᵀ·T_a_b."""
    def relative(T):
        return invert_transform(T[cam_a]) @ T[cam_b]

    delta = invert_transform(relative(T_world_cam_true)) @ relative(T_world_cam)
    return float(np.degrees(rotation_angle_rad(delta))), 1000.0 * float(np.linalg.norm(delta[:3, 3]))


def pose_error(T_a_b: np.ndarray, pose: BoardPose) -> tuple[float, float]:
    """(offset_mm, angle_deg) of pose's camera-b points mapped by T_a_b against plane_a."""
    mapped = apply_transform(T_a_b, pose.points_b)
    offset_mm = 1000.0 * float(np.median(pose.plane_a.distance_m(mapped)))
    return offset_mm, _angle_deg(pose.plane_a.normal, T_a_b[:3, :3] @ pose.plane_b.normal)


def estimate(poses: list[BoardPose], *, max_points: int = 1000) -> tuple[np.ndarray, float]:
    """T_a_b from poses: closed form, then refinement; returns (T_a_b, refined RMS m)."""
    T0 = closed_form([p.plane_a for p in poses], [p.plane_b for p in poses],
                     np.stack([p.center_a for p in poses]), np.stack([p.center_b for p in poses]))
    res = refine(T0, [p.points_a for p in poses], [p.points_b for p in poses], [p.plane_a for p in poses],
                 max_points=max_points)
    return res.T_a_b, res.rms_m


def leave_one_out(T_a_b: np.ndarray, poses: list[BoardPose], *, max_points: int = 400) -> dict:
    """Held-out errors: for each pose, re-estimate without it and predict it."""
    held, shifts = [], []
    for k in range(len(poses)):
        T_k, _ = estimate(poses[:k] + poses[k + 1:], max_points=max_points)
        held.append(pose_error(T_k, poses[k]))
        d = invert_transform(T_a_b) @ T_k
        shifts.append((float(np.degrees(rotation_angle_rad(d))), 1000.0 * float(np.linalg.norm(d[:3, 3]))))
    held, shifts = np.array(held), np.array(shifts)
    return {"held_out_offset_mm": held[:, 0].round(3).tolist(), "held_out_angle_deg": held[:, 1].round(4).tolist(),
            "max_offset_mm": float(np.abs(held[:, 0]).max()), "rms_offset_mm": float(np.sqrt(np.mean(held[:, 0] ** 2))),
            "max_angle_deg": float(held[:, 1].max()),
            "max_rotation_change_deg": float(shifts[:, 0].max()), "max_translation_change_mm": float(shifts[:, 1].max())}


def floor_agreement(T_a_b: np.ndarray, floor_a: Plane, floor_b: Plane, at_a: np.ndarray) -> dict:
    """Camera b's floor mapped into a against a's floor: angle (deg) and offset (mm) at point at_a (3,)."""
    mapped = floor_b.transformed(T_a_b)
    return {"angle_deg": _angle_deg(floor_a.normal, mapped.normal),
            "offset_mm": 1000.0 * float(mapped.distance_m(at_a[None])[0] - floor_a.distance_m(at_a[None])[0])}


def coverage(centers_world: np.ndarray, normals_ref: np.ndarray) -> dict:
    """Where the board was (world, m) and how its normal spread (deg, in the reference camera)."""
    lo, hi = centers_world.min(axis=0), centers_world.max(axis=0)
    spread, _ = normal_spread(normals_ref)
    floor_xz = centers_world[:, [0, 2]]
    area = 0.0
    if len(floor_xz) >= 3:
        try:
            area = float(ConvexHull(floor_xz).volume)  # a 2-D hull's "volume" is its area
        except QhullError:
            area = 0.0
    return {"x_range_m": [float(lo[0]), float(hi[0])], "height_range_m": [float(lo[1]), float(hi[1])],
            "z_range_m": [float(lo[2]), float(hi[2])], "floor_area_m2": area,
            "tilt_spread_deg": spread.round(2).tolist()}


def coverage_warnings(cov: dict, thresholds: QualityThresholds) -> list[str]:
    """Advice (not failures) when the board poses cover the capture volume poorly."""
    t, out = thresholds, []
    height = cov["height_range_m"][1] - cov["height_range_m"][0]
    if height < t.min_height_span_m:
        out.append(f"the board centres span only {height:.2f} m in height (advised ≥ {t.min_height_span_m} m): "
                   "hold it higher and lower too")
    if cov["floor_area_m2"] < t.min_floor_area_m2:
        out.append(f"the board centres cover only {cov['floor_area_m2']:.2f} m² of floor (advised ≥ "
                   f"{t.min_floor_area_m2} m²): use more of the capture volume, nearer and farther, left and right")
    if min(cov["tilt_spread_deg"]) < t.advised_tilt_deg:
        out.append(f"the board was tilted by only ±{min(cov['tilt_spread_deg']):.0f}° about one axis (advised "
                   f"±{t.advised_tilt_deg:.0f}°)")
    return out


def verdict(pair_qa: dict, thresholds: QualityThresholds) -> list[str]:
    """The failed checks (empty = pass) of one camera pair's QA dict."""
    t, fails = thresholds, []
    if pair_qa["n_poses"] < t.min_poses:
        fails.append(f"only {pair_qa['n_poses']} poses (need ≥ {t.min_poses})")
    worst_offset = max(abs(p["offset_mm"]) for p in pair_qa["poses"])
    worst_angle = max(p["angle_deg"] for p in pair_qa["poses"])
    if worst_offset > t.max_pose_offset_mm:
        fails.append(f"a pose is off by {worst_offset:.2f} mm (limit {t.max_pose_offset_mm} mm)")
    if worst_angle > t.max_pose_angle_deg:
        fails.append(f"a pose's normals disagree by {worst_angle:.3f}° (limit {t.max_pose_angle_deg}°)")
    loo = pair_qa["leave_one_out"]
    if loo["max_offset_mm"] > t.max_loo_offset_mm:
        fails.append(f"leave-one-out offset {loo['max_offset_mm']:.2f} mm (limit {t.max_loo_offset_mm} mm)")
    if loo["max_angle_deg"] > t.max_loo_angle_deg:
        fails.append(f"leave-one-out angle {loo['max_angle_deg']:.3f}° (limit {t.max_loo_angle_deg}°)")
    floor = pair_qa.get("floor_agreement")
    if floor is not None:
        if floor["angle_deg"] > t.max_floor_angle_deg:
            fails.append(f"the cameras' floors disagree by {floor['angle_deg']:.2f}° (limit {t.max_floor_angle_deg}°)")
        if abs(floor["offset_mm"]) > t.max_floor_offset_mm:
            fails.append(f"the cameras' floors disagree by {floor['offset_mm']:.1f} mm (limit {t.max_floor_offset_mm} mm)")
    return fails


def thresholds_dict(thresholds: QualityThresholds) -> dict:
    return asdict(thresholds)


def summary_text(qa: dict) -> str:
    """A readable report of calibration.json's "qa" object."""
    lines = [f"calibration {'PASSED' if qa['passed'] else 'FAILED'}  (reference camera {qa['reference']})"]
    for cam, cam_qa in qa["cameras"].items():
        lines.append(f"  {cam}: board accepted in {cam_qa['frames_with_board']} of {cam_qa['frames']} frames read "
                     f"({cam_qa['frames_recorded']} recorded; background: {cam_qa['background']})")
        for reason, count in sorted(cam_qa["rejected"].items(), key=lambda kv: -kv[1])[:3]:
            lines.append(f"      rejected {count}×: {reason}")
        if "height_m" in cam_qa:
            lines.append(f"      camera height above the floor {cam_qa['height_m']:.3f} m")
    for name, pair in qa["pairs"].items():
        lines.append(f"  {name}: {pair['n_poses']} poses seen still by both cameras")
        lines.append("      pose  offset_mm  angle_deg  held-out_mm  held-out_deg")
        loo = pair["leave_one_out"]
        for i, p in enumerate(pair["poses"]):
            lines.append(f"      {i:4d}  {p['offset_mm']:9.2f}  {p['angle_deg']:9.3f}  "
                         f"{loo['held_out_offset_mm'][i]:11.2f}  {loo['held_out_angle_deg'][i]:12.3f}")
        lines.append(f"      leave-one-out: max {loo['max_offset_mm']:.2f} mm, {loo['max_angle_deg']:.3f}°; the "
                     f"extrinsics move by ≤ {loo['max_rotation_change_deg']:.3f}° / {loo['max_translation_change_mm']:.2f} mm")
        if "floor_agreement" in pair:
            f = pair["floor_agreement"]
            lines.append(f"      floors agree within {f['angle_deg']:.3f}° and {f['offset_mm']:.1f} mm")
    c = qa["coverage"]
    lines.append(f"  coverage: x {c['x_range_m'][0]:.2f}..{c['x_range_m'][1]:.2f} m, height "
                 f"{c['height_range_m'][0]:.2f}..{c['height_range_m'][1]:.2f} m, z {c['z_range_m'][0]:.2f}.."
                 f"{c['z_range_m'][1]:.2f} m, {c['floor_area_m2']:.2f} m² of floor; tilts ±{c['tilt_spread_deg'][0]:.0f}° "
                 f"and ±{c['tilt_spread_deg'][1]:.0f}°")
    t = qa["thresholds"]
    lines.append(f"  thresholds: pose ≤ {t['max_pose_offset_mm']} mm / {t['max_pose_angle_deg']}°, leave-one-out ≤ "
                 f"{t['max_loo_offset_mm']} mm / {t['max_loo_angle_deg']}°, floors ≤ {t['max_floor_offset_mm']} mm / "
                 f"{t['max_floor_angle_deg']}°, ≥ {t['min_poses']} poses")
    for w in qa.get("warnings", []):
        lines.append(f"  advice: {w}")
    for f in qa["failures"]:
        lines.append(f"  FAIL: {f}")
    return "\n".join(lines)
