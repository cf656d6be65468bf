"""The Kinect effects of gtcapture.sim.sensor_effects, alone and rendered by DepthCamera."""

import numpy as np
import pytest
import trimesh

from calibration.planes import oriented
from gtcapture.errors import InputError
from gtcapture.frames import make_transform
from gtcapture.multipath import multipath_bias_m
from gtcapture.sim.kinect import DepthCamera, kinect_intrinsics, look_at, plane_mesh
from gtcapture.sim.sensor_effects import (
    EDGE_NOISE_CORNER,
    EDGE_NOISE_RING,
    DeviceErrors,
    SensorEffects,
    default_effects,
    edge_noise_gain,
    fit_edge_noise_gain,
    motion_smear,
    normalised_radius,
)

V2 = kinect_intrinsics("v2")


def test_edge_noise_gain_reproduces_the_measured_ratios():
    a, p = fit_edge_noise_gain(V2)
    rho = normalised_radius(V2)
    gain = edge_noise_gain(rho, SensorEffects(edge_noise=True, edge_gain_a=a, edge_gain_p=p))
    ring = (rho >= EDGE_NOISE_RING[0]) & (rho < EDGE_NOISE_RING[1])
    assert gain[ring].mean() == pytest.approx(EDGE_NOISE_RING[2], rel=0.02)
    assert gain[rho >= EDGE_NOISE_CORNER[0]].mean() == pytest.approx(EDGE_NOISE_CORNER[1], rel=0.02)
    assert gain[rho < 0.2].max() < 1.05  # the centre keeps the published model


def _floor_and_wall(n_u=16, n_floor=12, n_wall=14):
    """Grid points (camera frame, y down) of a floor 1.2 m below the camera meeting a wall at z = 3 m."""
    P, N = [], []
    for u in np.linspace(-1.0, 1.0, n_u):
        P += [[u, 1.2, z] for z in np.linspace(1.5, 2.9, n_floor)]
        N += [[0.0, -1.0, 0.0]] * n_floor
        P += [[u, y, 3.0] for y in np.linspace(-0.8, 1.1, n_wall)]
        N += [[0.0, 0.0, -1.0]] * n_wall
    return np.array(P), np.array(N)


def test_multipath_reads_concave_corners_too_far_and_leaves_a_plane_alone():
    P, N = _floor_and_wall()
    bias = multipath_bias_m(P, N, P, N, 24, V2.fx)
    floor = P[:, 1] == 1.2
    near_wall, far = floor & (P[:, 2] > 2.6), floor & (P[:, 2] < 1.8)
    assert bias[near_wall].mean() > 0.01 and bias[near_wall].mean() > 3 * abs(bias[far].mean())
    wall = ~floor
    assert np.abs(multipath_bias_m(P[wall], N[wall], P[wall], N[wall], 24, V2.fx)).max() < 1e-9
    assert multipath_bias_m(P, N, P, N, 24, V2.fx, albedo=0.3)[near_wall].mean() < bias[near_wall].mean()


def _corner_camera(effects, **kw):
    """A v2 1.2 m above a floor, looking at a wall 3 m ahead and down at their junction."""
    floor = plane_mesh(oriented(np.array([0.0, 1.0, 0.0]), 0.0), [0.0, 0.0, 0.0])
    wall = plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 3.0), [0.0, 1.0, 3.0])
    T = look_at(np.array([0.0, 1.2, 0.0]), np.array([0.0, 0.3, 3.0]))
    return DepthCamera(V2, T, "v2", static_world=[floor, wall], effects=effects, **kw)


def test_rendered_multipath_bends_the_floor_near_the_wall():
    cam = _corner_camera(SensorEffects(multipath=True))
    clean = cam.render_clean([])
    noisy = cam.render_m([], np.random.default_rng(0))
    plain = _corner_camera(SensorEffects()).render_m([], np.random.default_rng(0))
    junction = np.abs(clean - 3.0) < 0.3  # the wall's foot and the floor just before it
    ok = junction & (noisy > 0) & (plain > 0)
    assert np.median(noisy[ok] - clean[ok]) > 0.005
    assert abs(np.median(plain[ok] - clean[ok])) < 0.001


def test_device_bias_and_residual_distortion():
    device = DeviceErrors((0.0, 0.0, 0.0, 0.0, 0.0), depth_bias_m=0.004, depth_bias_per_m=0.002)
    wall = [plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 3.0), [0.0, 0.0, 3.0])]
    cam = DepthCamera(V2, np.eye(4), "v2", static_world=wall, effects=SensorEffects(device_errors=True),
                      device=device)
    depth = cam.render_m([], np.random.default_rng(1))
    assert np.median(depth[depth > 0]) - 3.0 == pytest.approx(0.004 + 0.002 * 1.0, abs=0.0007)
    drawn = DeviceErrors.random(SensorEffects(device_errors=True, distortion_residual_px=1.0), V2,
                                np.random.default_rng(4))
    bent = DepthCamera(V2, np.eye(4), "v2", static_world=wall, effects=SensorEffects(), device=drawn)
    straight = DepthCamera(V2, np.eye(4), "v2", static_world=wall, effects=SensorEffects())
    # A frontal wall reads z = 3 everywhere either way, but the rays (hence the points) differ at the corners.
    shift_px = np.abs(bent._dirs_cam[0, 0] - straight._dirs_cam[0, 0]) * V2.fx
    assert 0.05 < shift_px < 5.0
    assert DeviceErrors.random(SensorEffects(), V2, np.random.default_rng(4)) == DeviceErrors()


def test_interference_where_the_other_camera_lights_the_wall():
    wall = [plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 3.0), [0.0, 0.0, 3.0])]
    other = make_transform(np.eye(3), (1.5, 0.0, 0.0))  # looks at the right part of the same wall
    effects = SensorEffects(interference=True, interference_hole_prob=0.2)
    cam = DepthCamera(V2, np.eye(4), "v2", static_world=wall, effects=effects, other_cameras=[other])
    depth = cam.render_m([], np.random.default_rng(2))
    w = V2.width
    left, right = depth[:, : w // 5], depth[:, -w // 5:]  # x < −0.7 m is outside the other's view; x > 0.7 m inside
    assert np.mean(left == 0) < 0.01 and 0.15 < np.mean(right == 0) < 0.25
    # Both illuminators light the right part about equally: σ × √(1 + r) ≈ √2, stripes on top.
    assert np.std(right[right > 0]) > 1.3 * np.std(left[left > 0])
    alone = DepthCamera(V2, np.eye(4), "v2", static_world=wall, effects=effects).render_m([], np.random.default_rng(2))
    assert np.mean(alone == 0) < 0.01


def test_motion_smear_mixes_or_drops_the_pixels_an_edge_crossed():
    z = np.full((10, 10), 3.0)
    z[:, :5] = 1.0  # a hand on the left
    before = np.full((10, 10), 3.0)
    before[:, :3] = 1.0  # two columns ago
    out = motion_smear(z, before, SensorEffects(motion_artefacts=True), np.random.default_rng(0))
    crossed = out[:, 3:5]
    assert np.array_equal(out[:, :3], z[:, :3]) and np.array_equal(out[:, 5:], z[:, 5:])
    mixed = np.isfinite(crossed) & (crossed > 1.0) & (crossed < 3.0)
    assert mixed.any() and np.isnan(crossed).any()


def test_v1_corner_distortion_reads_the_corners_farther():
    intr = kinect_intrinsics("v1")
    wall = [plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 2.5), [0.0, 0.0, 2.5])]
    cam = DepthCamera(intr, np.eye(4), "v1", static_world=wall)  # default: corner distortion on
    depth = np.stack([cam.render_m([], np.random.default_rng(k)) for k in range(3)])
    depth[depth == 0] = np.nan
    centre = np.nanmedian(depth[:, 200:280, 280:360])
    corner = np.nanmedian(depth[:, :40, :40])
    step = 2.5 ** 2 / 351.3  # one disparity step
    assert corner - centre > step and abs(centre - 2.5) < step


def test_default_effects_and_switches():
    v2, v1 = default_effects("v2", V2), default_effects("v1", kinect_intrinsics("v1"))
    # Multipath is modelled but off by default (it breaks the calibration's bounds for now).
    assert set(v2.enabled) == {"edge_noise", "interference", "device_errors", "motion_artefacts"}
    assert v1.enabled == ("corner_distortion",)
    assert v2.without("device_errors", "interference").enabled == ("edge_noise", "motion_artefacts")
    assert v2.with_on("multipath").without("edge_noise").enabled == (
        "multipath", "interference", "device_errors", "motion_artefacts")
    for switch in (v2.without, v2.with_on):
        with pytest.raises(InputError, match="unknown effects"):
            switch("sunlight")
    with pytest.raises(InputError):
        default_effects("v3", V2)


def test_still_meshes_reuse_the_geometry_and_moving_ones_do_not():
    cam = _corner_camera(SensorEffects(multipath=True))
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.3), transform=make_transform(np.eye(3), (0.0, 0.6, 2.0)))
    cam.render([box], np.random.default_rng(0))
    first = cam._last[1]
    cam.render([box.copy()], np.random.default_rng(1))
    assert cam._last[1] is first
    cam.render([box.copy().apply_translation([0.05, 0.0, 0.0])], np.random.default_rng(1))
    assert cam._last[1] is not first
