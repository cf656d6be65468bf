"""Calibration geometry on synthetic point sets: random board planes seen from two cameras
related by a known transform (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.board import BoardDetection
from calibration.extrinsics import DegenerateCalibration, check_pose_set, closed_form, normal_spread, refine
from calibration.planes import Plane, oriented, ransac_plane, robust_plane, weighted_pca_plane
from calibration.poses import StreamDetections, pair_poses
from calibration.quality import QualityThresholds, coverage_warnings, pair_error, verdict
from gtcapture.errors import InputError
from gtcapture.frames import apply_transform, invert_transform, make_transform, rotation_angle_rad


def _random_transform(rng) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(rng.normal(size=3) * 0.8), rng.uniform(-2.0, 2.0, 3))


def _board_points(center, normal, rng, n=800, size=(1.2, 0.9), noise_m=0.0):
    """Points of a rectangle of `size` at `center` with `normal` (both in the output frame)."""
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    st = rng.uniform(-0.5, 0.5, (n, 2)) * size
    return center + st[:, :1] * u + st[:, 1:] * v + noise_m * rng.normal(size=(n, 1)) * normal


def _poses(rng, T_a_b, k=8, tilt_deg=(25.0, 25.0), noise_m=0.0):
    """K board poses in front of camera a: (points_a, points_b, planes_a, planes_b, centers)."""
    T_b_a = invert_transform(T_a_b)
    out = {"pa": [], "pb": [], "planes_a": [], "planes_b": [], "ca": [], "cb": []}
    for _ in range(k):
        center_a = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(2.0, 3.5)])
        tilt = Rotation.from_euler("yx", rng.uniform(-1, 1, 2) * tilt_deg, degrees=True)
        normal_a = tilt.apply([0.0, 0.0, 1.0])
        pa = _board_points(center_a, normal_a, rng, noise_m=noise_m)
        pb = apply_transform(T_b_a, _board_points(center_a, normal_a, rng, noise_m=noise_m))
        plane_a = oriented(normal_a, normal_a @ center_a)
        out["pa"].append(pa)
        out["pb"].append(pb)
        out["planes_a"].append(plane_a)
        out["planes_b"].append(plane_a.transformed(T_b_a))
        out["ca"].append(center_a)
        out["cb"].append(apply_transform(T_b_a, center_a[None])[0])
    out["ca"], out["cb"] = np.array(out["ca"]), np.array(out["cb"])
    return out


def _errors(T_est, T_true):
    d = invert_transform(T_true) @ T_est
    return np.degrees(rotation_angle_rad(d)), np.linalg.norm(d[:3, 3])


def test_plane_transformed_round_trip_and_orientation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = _random_transform(rng)
        plane = oriented(rng.normal(size=3), rng.uniform(-3, 3))
        assert plane.offset_m >= 0.0
        back = plane.transformed(T).transformed(invert_transform(T))
        np.testing.assert_allclose(back.normal, plane.normal, atol=1e-12)
        assert back.offset_m == pytest.approx(plane.offset_m, abs=1e-12)
        p = rng.normal(size=(5, 3))
        np.testing.assert_allclose(plane.transformed(T).distance_m(apply_transform(T, p)), plane.distance_m(p), atol=1e-12)


def test_plane_fits_recover_a_noisy_plane_with_outliers():
    rng = np.random.default_rng(1)
    normal = np.array([0.2, -0.3, 0.93])
    normal /= np.linalg.norm(normal)
    pts = _board_points(normal * 2.5, normal, rng, n=3000, noise_m=0.002)
    pts[:300] += rng.uniform(0.05, 0.5, (300, 1)) * normal  # a clutter in front of the board
    ransac = ransac_plane(pts, 0.01)
    robust, resid = robust_plane(pts, ransac)
    plain = weighted_pca_plane(pts)
    assert np.degrees(np.arccos(robust.normal @ normal)) < 0.1
    assert abs(robust.offset_m - 2.5) < 0.001
    assert np.degrees(np.arccos(abs(plain.normal @ normal))) > np.degrees(np.arccos(robust.normal @ normal))
    assert resid.shape == (3000,)


def test_closed_form_is_exact_on_noise_free_planes():
    rng = np.random.default_rng(2)
    for _ in range(10):
        T = _random_transform(rng)
        s = _poses(rng, T, k=6)
        T_est = closed_form(s["planes_a"], s["planes_b"], s["ca"], s["cb"])
        rot, trans = _errors(T_est, T)
        assert rot < 1e-5 and trans < 1e-9
    with pytest.raises(InputError, match="≥ 3"):
        closed_form(s["planes_a"][:2], s["planes_b"][:2], s["ca"][:2], s["cb"][:2])


def test_refine_improves_a_perturbed_start_on_noisy_points():
    rng = np.random.default_rng(3)
    T = _random_transform(rng)
    s = _poses(rng, T, k=10, noise_m=0.003)
    T_start = make_transform(Rotation.from_rotvec([0.01, -0.01, 0.005]).as_matrix() @ T[:3, :3], T[:3, 3] + 0.02)
    planes_start = [Plane(p.normal, p.offset_m + 0.005) for p in s["planes_a"]]
    res = refine(T_start, s["pa"], s["pb"], planes_start)
    rot, trans = _errors(res.T_a_b, T)
    assert rot < 0.05 and trans < 0.001
    assert 0.0005 < res.rms_m < 0.003  # noise-weighted residual (σ relative to 2 m)


def test_degenerate_pose_sets_are_explained():
    rng = np.random.default_rng(4)
    T = _random_transform(rng)
    good = _poses(rng, T, k=8)
    spread = check_pose_set(np.stack([p.normal for p in good["planes_a"]]))
    assert np.all(spread > 5.0)
    with pytest.raises(DegenerateCalibration, match="only 4 board poses"):
        check_pose_set(np.stack([p.normal for p in good["planes_a"][:4]]))
    for tilt, word in (((25.0, 0.0), "forward-back"), ((0.0, 25.0), "left-right")):
        one_axis = _poses(rng, T, k=8, tilt_deg=tilt)
        normals = np.stack([p.normal for p in one_axis["planes_a"]])
        assert normal_spread(normals)[0][1] < 1e-6
        with pytest.raises(DegenerateCalibration, match=f"one axis only.*also tilt it {word}"):
            check_pose_set(normals)
    flat = _poses(rng, T, k=8, tilt_deg=(0.0, 0.0))
    with pytest.raises(DegenerateCalibration, match="never tilted"):
        check_pose_set(np.stack([p.normal for p in flat["planes_a"]]))


def _detection(plane: Plane, center: np.ndarray, rng) -> BoardDetection:
    pts = _board_points(center, plane.normal, rng, n=2000, noise_m=0.001)
    return BoardDetection(plane, center, np.zeros((4, 3)), pts.mean(axis=0), np.array([1.2, 0.9]), np.zeros(2),
                          len(pts), 0.001, 1.0, pts.astype(np.float32))


def test_pairing_uses_only_frames_where_the_board_is_still_in_both_streams():
    """Six held poses (1 s still, 1 s moving); two free-running 30 Hz cameras with different
    phases and host latencies; every paired frame must be inside a hold in true time."""
    rng = np.random.default_rng(5)
    holds = [(2.0 * k, 2.0 * k + 1.0) for k in range(6)]
    tilts = rng.uniform(-20, 20, (6, 2))

    def pose_at(t):
        k = min(int(t // 2.0), 5)
        s = 0.0 if t - 2.0 * k <= 1.0 or k == 5 else (t - 2.0 * k - 1.0)
        tilt = (1 - s) * tilts[k] + s * tilts[min(k + 1, 5)]
        n = Rotation.from_euler("yx", tilt, degrees=True).apply([0.0, 0.0, 1.0])
        center = np.array([0.1 * k * (1 - s) + 0.1 * (k + 1) * s, 0.0, 2.5])
        return oriented(n, n @ center), center

    streams = {}
    for cam, phase, latency in (("cam0", 0.004, 0.021), ("cam1", 0.019, 0.038)):
        t_true = np.arange(phase, 11.0, 1 / 30.0)
        dets = [_detection(*pose_at(t), rng) for t in t_true]
        streams[cam] = (StreamDetections(cam, np.arange(len(t_true)), t_true + latency, dets, len(t_true)), t_true)
    poses = pair_poses(streams["cam0"][0], streams["cam1"][0])
    assert len(poses) == 6
    for pose in poses:
        for cam, frames in (("cam0", pose.frames_a), ("cam1", pose.frames_b)):
            t = streams[cam][1][frames]
            assert any(lo <= t.min() and t.max() <= hi for lo, hi in holds), (cam, t.min(), t.max())
        assert np.degrees(np.arccos(pose.plane_a.normal @ pose.plane_b.normal)) < 0.05  # same frame here


def test_verdict_and_coverage_advice_name_the_failed_check():
    t = QualityThresholds()
    good = {"n_poses": 8, "poses": [{"offset_mm": 0.2, "angle_deg": 0.01}] * 8,
            "leave_one_out": {"max_offset_mm": 0.3, "max_angle_deg": 0.02},
            "floor_agreement": {"angle_deg": 0.02, "offset_mm": 0.5}}
    assert verdict(good, t) == []
    bad = dict(good, poses=good["poses"][:7] + [{"offset_mm": -2.5, "angle_deg": 0.01}],
               floor_agreement={"angle_deg": 0.3, "offset_mm": 0.5})
    fails = verdict(bad, t)
    assert len(fails) == 2 and "2.50 mm" in fails[0] and "floors disagree by 0.30°" in fails[1]
    cov = {"height_range_m": [1.0, 1.1], "floor_area_m2": 0.1, "tilt_spread_deg": [20.0, 4.0]}
    advice = coverage_warnings(cov, t)
    assert len(advice) == 3 and "higher and lower" in advice[0]
    assert coverage_warnings({"height_range_m": [0.9, 1.5], "floor_area_m2": 0.5, "tilt_spread_deg": [20.0, 15.0]},
                             t) == []


def test_refine_agrees_with_scipy_least_squares_on_the_same_objective():
    """The block Gauss–Newton of `refine` against scipy's least_squares (dense, Huber) on the
    same residuals: weighted point-to-plane distances of both cameras' points to each pose's
    plane, planes parameterised by (normal, offset) in frame a."""
    from scipy.optimize import least_squares

    from calibration.planes import WEIGHT_NOISE_MODEL
    from gtcapture.depth_model import axial_sigma_m

    def depth_sigma_m(z_m):
        return axial_sigma_m(WEIGHT_NOISE_MODEL, z_m)

    rng = np.random.default_rng(7)
    T = _random_transform(rng)
    s = _poses(rng, T, k=5, noise_m=0.003)
    pa = [p[:150] for p in s["pa"]]
    pb = [p[:150] for p in s["pb"]]
    pb[0][:10] += 0.05  # a few outliers for the Huber loss to matter
    huber = 0.003
    T_start = make_transform(Rotation.from_rotvec([0.004, -0.003, 0.002]).as_matrix() @ T[:3, :3], T[:3, 3] + 0.01)
    ours = refine(T_start, pa, pb, s["planes_a"], huber_m=huber, max_points=1000)

    w_ref = depth_sigma_m(2.0)

    def residuals(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ T_start[:3, :3]
        t = T_start[:3, 3] + x[3:6]
        out = []
        for i in range(len(pa)):
            n = x[6 + 4 * i: 9 + 4 * i]
            n = n / np.linalg.norm(n)
            d = x[9 + 4 * i]
            out.append((pa[i] @ n - d) * w_ref / depth_sigma_m(pa[i][:, 2]))
            out.append(((pb[i] @ R.T + t) @ n - d) * w_ref / depth_sigma_m(pb[i][:, 2]))
        return np.concatenate(out)

    x0 = np.concatenate([np.zeros(6)] + [np.r_[p.normal, p.offset_m] for p in s["planes_a"]])
    ref = least_squares(residuals, x0, loss="huber", f_scale=huber, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    T_ref = make_transform(Rotation.from_rotvec(ref.x[:3]).as_matrix() @ T_start[:3, :3], T_start[:3, 3] + ref.x[3:6])
    rot, trans = _errors(ours.T_a_b, T_ref)
    assert rot < 1e-4 and trans < 1e-6


def test_pair_error_is_the_relative_transforms_angle_and_offset():
    T_world_cam0 = make_transform(Rotation.from_euler("y", 30, degrees=True), [0.5, 1.2, -2.0])
    T_cam0_cam1 = make_transform(Rotation.from_euler("x", 80, degrees=True), [2.0, 0.1, 1.0])
    true = {"cam0": T_world_cam0, "cam1": T_world_cam0 @ T_cam0_cam1}
    off = make_transform(Rotation.from_euler("z", 0.25, degrees=True), [0.003, -0.004, 0.0])  # in cam1's frame
    # the whole rig moved (a different world frame) changes nothing; cam1 off by 0.25° and 5 mm
    moved = make_transform(Rotation.from_euler("y", 7, degrees=True), [1.0, 0.0, 0.3])
    est = {"cam0": moved @ true["cam0"], "cam1": moved @ true["cam1"] @ off}
    deg, mm = pair_error(est, true)
    assert deg == pytest.approx(0.25, abs=1e-9) and mm == pytest.approx(5.0, abs=1e-9)
    assert pair_error(true, true) == pytest.approx((0.0, 0.0), abs=1e-5)  # arccos near 1: ~1e-6°
