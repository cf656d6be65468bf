"""Multipath compensation (calibration.multipath) against the simulator's own multipath."""

import numpy as np

from calibration.multipath import (MultipathCompensation, applies_to, bias_at_points, corrected_points,
                                   multipath_bias_from_depth)
from calibration.planes import oriented
from gtcapture.sim.kinect import DepthCamera, kinect_intrinsics, look_at, plane_mesh
from gtcapture.sim.sensor_effects import SensorEffects

V2 = kinect_intrinsics("v2")


def _floor_wall_camera(effects):
    """A v2 1.2 m above a floor, looking at a wall 3 m ahead and down at their junction."""
    floor = plane_mesh(oriented(np.array([0.0, 1.0, 0.0]), 0.0), [0.0, 0.0, 0.0])
    wall = plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 3.0), [0.0, 1.0, 3.0])
    T = look_at(np.array([0.0, 1.2, 0.0]), np.array([0.0, 0.3, 3.0]))
    return DepthCamera(V2, T, "v2", static_world=[floor, wall], effects=effects)


def test_predicted_multipath_removes_the_rendered_error_from_noisy_depth():
    cam = _floor_wall_camera(SensorEffects(multipath=True))
    clean = cam.render_clean([])
    measured = cam.render_m([], np.random.default_rng(0))
    ok = (measured > 0) & np.isfinite(clean)
    junction = ok & (np.abs(clean - 3.0) < 0.3)
    error = measured - clean
    corrected = measured - multipath_bias_from_depth(measured, V2)
    assert np.median(error[junction]) > 0.01  # centimetres too far at the floor–wall junction
    assert abs(np.median((corrected - clean)[junction])) < 0.1 * np.median(error[junction])
    # One fixed-point step leaves more of it than two (the measured geometry is displaced).
    one = measured - multipath_bias_from_depth(measured, V2, MultipathCompensation(iterations=1))
    assert np.sqrt(np.mean((corrected - clean)[junction] ** 2)) < np.sqrt(np.mean((one - clean)[junction] ** 2))


def test_a_lone_plane_is_left_alone_and_v1_is_not_compensated():
    wall = plane_mesh(oriented(np.array([0.0, 0.0, 1.0]), 2.5), [0.0, 0.0, 2.5])
    cam = DepthCamera(V2, np.eye(4), "v2", static_world=[wall], effects=SensorEffects())
    measured = cam.render_m([], np.random.default_rng(1))
    assert np.abs(multipath_bias_from_depth(measured, V2)).max() < 1e-4
    assert applies_to(V2) and not applies_to(kinect_intrinsics("v1"))


def test_corrected_points_move_along_their_rays():
    bias = np.full((V2.height, V2.width), 0.01, np.float32)
    p = np.array([[0.3, -0.2, 2.0], [0.0, 0.0, 1.0]])
    q = corrected_points(p, bias_at_points(p, bias, V2))
    np.testing.assert_allclose(q[:, 2], p[:, 2] - 0.01, atol=1e-9)
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], p[:, :2] / p[:, 2:], atol=1e-12)
