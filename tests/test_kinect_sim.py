"""Virtual Kinects (gtcapture.sim.kinect): intrinsics, placement, clocks, ray casting, realism."""

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from calibration.planes import oriented
from gtcapture.depth_formats import read_depth
from gtcapture.depth_model import axial_sigma_m, noise_model
from gtcapture.errors import InputError
from gtcapture.frames import check_transform, make_transform
from gtcapture.layout import Session
from gtcapture.sim.kinect import (
    CameraClock,
    DepthCamera,
    kinect_intrinsics,
    place_cameras,
    plane_mesh,
    plane_realism,
    record_stream,
    simulated_plane_noise,
)
from gtcapture.sim.sensor_effects import DeviceErrors, SensorEffects
from gtcapture.sim.studio import studio_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared reference data not found at {path} (only on the project's dev machines)")
    return path


def test_v2_intrinsics_match_real_devices():
    intr = kinect_intrinsics("v2")
    assert (intr.width, intr.height) == (512, 424)
    for device in ("196605135147", "299150235147"):
        fs = cv2.FileStorage(str(_need(DATA / "calibration" / "kinect_v2_iai" / "data" / device / "calib_ir.yaml")),
                             cv2.FILE_STORAGE_READ)
        K = fs.getNode("cameraMatrix").mat()
        fs.release()
        assert intr.fx == pytest.approx(K[0, 0], rel=0.01) and intr.fy == pytest.approx(K[1, 1], rel=0.01)
        assert abs(intr.cx - K[0, 2]) < 15 and abs(intr.cy - K[1, 2]) < 10
    # The spec's 70.6° horizontal field of view (within a degree).
    assert np.rad2deg(2 * np.arctan(intr.width / 2 / intr.fx)) == pytest.approx(70.6, abs=1.0)


def test_v1_intrinsics():
    intr = kinect_intrinsics("v1")
    assert (intr.width, intr.height) == (640, 480) and 525 <= intr.fx <= 580
    with pytest.raises(InputError):
        kinect_intrinsics("v3")


@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_place_cameras_look_at_target_within_ranges(seed):
    rng = None if seed is None else np.random.default_rng(seed)
    target = np.array([0.0, 1.0, 0.0])
    T = place_cameras(2, distance_m=(2.0, 3.5), separation_deg=(60, 90), height_m=(1.2, 2.0),
                      target_world=target, rng=rng)
    assert sorted(T) == ["cam0", "cam1"]
    horiz = []
    for cam in T.values():
        check_transform(cam)
        c, z = cam[:3, 3], cam[:3, 2]
        to_target = target - c
        assert np.allclose(np.cross(z, to_target / np.linalg.norm(to_target)), 0, atol=1e-9)
        assert z @ to_target > 0
        assert cam[1, 1] < 0  # image y points down in the world
        assert abs(cam[1, 0]) < 1e-12  # no roll: image x is horizontal
        d = np.hypot(*(c - target)[[0, 2]])
        assert 2.0 <= d <= 3.5 and 1.2 <= c[1] <= 2.0
        assert c[2] > 0  # in front of the subject (it faces +z)
        horiz.append((c - target)[[0, 2]] / d)
    sep = np.rad2deg(np.arccos(np.clip(horiz[0] @ horiz[1], -1, 1)))
    assert 60 <= sep <= 90


def test_render_clean_plane_depth_and_incidence():
    intr = kinect_intrinsics("v2")
    cam = DepthCamera(intr, np.eye(4), "v2", static_world=[])
    tilt = np.deg2rad(35.0)
    n = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    d = 2.0 * np.cos(tilt)  # passes through (0, 0, 2)
    depth = cam.render_clean([plane_mesh(oriented(n, -d), [0, 0, 2.0])])
    rays = intr.pixel_rays()
    expected = -d / (rays @ n)
    assert np.nanmax(np.abs(depth - expected)) < 1e-5
    theta = cam.incidence_clean([plane_mesh(oriented(n, -d), [0, 0, 2.0])])
    assert theta[intr.height // 2, int(intr.cx)] == pytest.approx(tilt, abs=2e-3)


def test_render_clean_sphere_against_analytic_depth():
    intr = kinect_intrinsics("v2")
    T_world_cam = make_transform(np.eye(3), [0.3, 1.2, -2.0])
    cam = DepthCamera(intr, T_world_cam, "v2", static_world=[])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    sphere.apply_translation([0.3, 1.2, 0.5])
    depth = cam.render_clean([sphere])
    assert depth[int(intr.cy), int(intr.cx)] == pytest.approx(2.5 - 0.3, abs=1e-3)
    assert np.isnan(depth[0, 0])
    # Silhouette radius in pixels: f · r / sqrt(D² − r²).
    hit = np.isfinite(depth)
    radius_px = np.sqrt(hit.sum() / np.pi)
    assert radius_px == pytest.approx(intr.fx * 0.3 / np.sqrt(2.5 ** 2 - 0.3 ** 2), rel=0.02)


def test_static_cache_and_roi_equal_a_full_cast():
    """The fast path (cached studio + ray-cast bounding rectangle) equals casting everything."""
    T = place_cameras(rng=np.random.default_rng(4))["cam1"]
    intr = kinect_intrinsics("v2")
    body = trimesh.creation.capsule(height=1.2, radius=0.25)
    body.apply_transform(make_transform(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), [0.2, 0.3, 0.1]))
    fast = DepthCamera(intr, T, "v2").render_clean([body])
    full = DepthCamera(intr, T, "v2", static_world=[]).render_clean(studio_scene() + [body])
    assert np.array_equal(np.isnan(fast), np.isnan(full))
    assert np.nanmax(np.abs(fast - full)) < 1e-9
    assert np.isfinite(fast).mean() > 0.5


def test_a_camera_draws_from_its_cache_the_frames_a_new_cast_draws():
    """While the meshes hold still a camera reuses their cast and noise terms and draws only the
    random parts, and when they move it recomputes the terms only where the image changed:
    every frame equals the one a camera casting the scene anew draws from the same random state
    (no frame's draws may leak into the cached terms of the next)."""
    T = place_cameras()
    device = DeviceErrors(depth_bias_m=0.003, depth_bias_per_m=0.001)

    def camera():
        return DepthCamera(kinect_intrinsics("v2"), T["cam0"], "v2", device=device, other_cameras=[T["cam1"]])

    def board_at(x_m):
        board = trimesh.creation.box(extents=(1.2, 0.9, 0.02))
        board.apply_translation((x_m, 1.0, 0.0))
        return [board]

    x_m = [0.0, 0.0, 0.0, 0.05, 0.1]  # held for three frames, then moving (motion artefacts on)
    before_m = [0.0, 0.0, 0.0, 0.03, 0.08]
    cached, rng_cached, rng_anew = camera(), np.random.default_rng(5), np.random.default_rng(5)
    frames = [cached.render(board_at(x), rng_cached, meshes_before=board_at(b)) for x, b in zip(x_m, before_m)]
    anew = [camera().render(board_at(x), rng_anew, meshes_before=board_at(b)) for x, b in zip(x_m, before_m)]
    assert all(np.array_equal(a, b) for a, b in zip(frames, anew))
    assert not np.array_equal(frames[0], frames[1])


def test_render_is_uint16_mm_and_seeded():
    cam = DepthCamera(kinect_intrinsics("v2"), place_cameras()["cam0"], "v2", effects=SensorEffects())
    a = cam.render([], np.random.default_rng(1))
    b = cam.render([], np.random.default_rng(1))
    assert a.dtype == np.uint16 and a.shape == (424, 512) and np.array_equal(a, b)
    clean = cam.render_clean([])
    ok = (a > 0) & np.isfinite(clean)
    assert np.median(np.abs(a[ok] / 1000.0 - clean[ok])) < 0.005
    assert a.max() <= 4500  # nothing beyond the v2 range


@pytest.mark.parametrize("model", ["v1", "v2"])
@pytest.mark.parametrize("z_m, tilt_deg", [(1.2, 0.0), (2.5, 30.0), (3.5, 55.0)])
def test_simulated_plane_noise_matches_the_model(model, z_m, tilt_deg):
    """Realism, part 1: a rendered plane's fitted residual has the model's σ_z at that depth and angle."""
    r = simulated_plane_noise(model, z_m, np.deg2rad(tilt_deg), np.random.default_rng(11))
    assert r["sim_sigma_m"] == pytest.approx(r["model_sigma_m"], rel=0.12)
    assert r["inlier_fraction"] > 0.97
    expected = axial_sigma_m(noise_model(model), z_m, np.deg2rad(tilt_deg))
    assert r["model_sigma_m"] == pytest.approx(float(expected), rel=0.15)  # the patch spans some depth


# Planar patches (rows v0:v1, columns u0:u1) in the real Kinect-v1 frames: floors and walls.
REAL_PLANES = [
    ("real_kinect_v1/TUM_depth.png", (420, 475, 180, 330)),  # floor between the chairs, ≈ 2.1 m
    ("real_kinect_v1/TUM_depth.png", (30, 120, 350, 550)),  # back wall, ≈ 2.6 m
    ("real_kinect_v1/NYU_depth.pgm", (400, 480, 150, 450)),  # floor, ≈ 2.6 m, 57°
    ("pcl/grabber_sequences/tiff/frame_20121214T142255.814212_depth.tiff", (300, 470, 20, 200)),  # floor, 0.76 m
    ("pcl/grabber_sequences/tiff/frame_20121214T142255.814212_depth.tiff", (350, 470, 400, 620)),  # floor, 0.78 m
]


@pytest.mark.parametrize("relpath, rect", REAL_PLANES)
def test_realism_against_real_kinect_planes(relpath, rect):
    """Realism, part 2: real plane residuals and the simulation of the same plane agree within ×2."""
    img = read_depth(_need(DATA / "depth" / relpath))
    r = plane_realism(img.depth_mm, img.intrinsics, rect, model="v1", rng=np.random.default_rng(0))
    assert r["inlier_fraction"] > 0.85
    assert 0.5 <= r["real_sigma_m"] / r["sim_sigma_m"] <= 2.0
    assert 0.5 <= r["real_sigma_m"] / r["model_sigma_m"] <= 2.0
    # Without the v1 corner distortion the simulated patch has the model's σ.
    r0 = plane_realism(img.depth_mm, img.intrinsics, rect, model="v1", rng=np.random.default_rng(0),
                       effects=SensorEffects())
    assert r0["sim_sigma_m"] == pytest.approx(r0["model_sigma_m"], rel=0.1)


def test_v1_projector_shadow_falls_left_of_objects():
    intr = kinect_intrinsics("v1")
    cam = DepthCamera(intr, np.eye(4), "v1", static_world=[plane_mesh(oriented(np.array([0, 0, 1.0]), 3.0), [0, 0, 3.0])])
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.1), transform=make_transform(np.eye(3), [0, 0, 1.5]))
    depth = cam.render_m([box], np.random.default_rng(0))
    clean = cam.render_clean([box])
    row = int(intr.cy)
    cols = np.flatnonzero(clean[row] < 2.0)
    left, right = cols.min(), cols.max()
    # Shadow width on the wall: b · f · (1/z_fg − 1/z_bg) ≈ 0.075 · 525 · (1/1.45 − 1/3) ≈ 14 px.
    assert np.mean(depth[row - 20:row + 20, left - 10:left - 3] == 0) > 0.9
    assert np.mean(depth[row - 20:row + 20, right + 3:right + 10] > 0) > 0.9


def test_camera_clock_drift_jitter_drops():
    rng = np.random.default_rng(3)
    clock = CameraClock(offset_s=100.0, drift_ppm=40.0, jitter_s=0.002, drop_prob=0.05, latency_s=0.03)
    s = clock.schedule(60.0, rng, host_offset_s=5.0)
    assert np.all(np.diff(s.frame) >= 1) and np.all(np.diff(s.t_host_s) >= 0)
    # The device clock runs fast by 40 ppm and its frames come every 1/30 s of device time.
    assert np.allclose(np.diff(s.t_device_s) / np.diff(s.frame), 1 / 30.0, atol=1e-12)
    assert np.allclose(s.t_device_s, 100.0 + (1 + 40e-6) * s.t_true_s)
    lag = s.t_host_s - s.t_true_s - 5.0
    assert lag.min() >= 0.03 - 1e-12 and np.median(lag) - 0.03 == pytest.approx(0.002 * 0.674, abs=5e-4)
    dropped = s.n_scheduled - len(s.frame)
    assert 0.03 < dropped / s.n_scheduled < 0.07
    assert s.t_true_s[0] < 1 / 30.0 and s.t_true_s[-1] < 60.0
    t_true, t_dev, t_host = clock.frames(1.0, np.random.default_rng(0))
    assert len(t_true) == len(t_dev) == len(t_host)
    with pytest.raises(InputError):
        CameraClock(drop_prob=1.0)


def test_record_stream_writes_a_valid_layout_stream(tmp_path):
    intr = kinect_intrinsics("v2")
    session = Session.create(tmp_path / "s", {"cam0": intr})
    cam = DepthCamera(intr, place_cameras()["cam0"], "v2")
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    clock = CameraClock(offset_s=7.0, drift_ppm=-20.0, drop_prob=0.2, rate_hz=10.0)
    calls = []

    def scene_at(t_s):
        calls.append(t_s)
        return [ball.copy().apply_translation([0.5 * t_s, 1.0, 0.0])]

    written = []
    truth = record_stream(session.background("cam0"), cam, clock, scene_at, 2.0, np.random.default_rng(2),
                          host_offset_s=3.0, progress=written.append)
    assert sum(written) == truth["n_frames"]  # once per frame on disk (written on the writer thread)
    # Motion artefacts (on for v2): each frame's scene, and the scene one capture span earlier.
    span = cam.effects.capture_span_s
    assert np.allclose(calls[0::2], np.maximum(np.array(truth["t_true_s"]) - span, 0.0))
    calls = calls[1::2]
    stream = session.background("cam0")
    table = stream.validate()
    assert list(table.frame) == truth["frame"] and truth["n_frames"] == len(table)
    assert truth["n_frames"] + truth["n_dropped"] == 20
    assert np.allclose(table.t_device_s, 7.0 + (1 - 20e-6) * np.array(truth["t_true_s"]))
    assert np.allclose(table.t_host_s, np.array(truth["t_true_s"]) + 3.0)
    assert np.allclose(calls, truth["t_true_s"])
    # The ball moves right in the image of the first and the last frame.
    first, last = stream.read_frame(int(table.frame[0])), stream.read_frame(int(table.frame[-1]))
    assert first.dtype == np.uint16 and not np.array_equal(first, last)
    with pytest.raises(FileExistsError):  # never overwrite a recording
        record_stream(session.background("cam0"), cam, clock, scene_at, 0.5, np.random.default_rng(2))


def test_depth_camera_rejects_bad_input():
    with pytest.raises(InputError):
        DepthCamera(kinect_intrinsics("v2"), np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="distortion"):
        DepthCamera(replace(kinect_intrinsics("v2"), distortion=(0.1, 0, 0, 0, 0)), np.eye(4))
    with pytest.raises(InputError):
        DepthCamera(kinect_intrinsics("v2"), np.eye(4), "v3")


def test_studio_floor_at_zero_and_room_bounds():
    meshes = studio_scene()
    floor = meshes[0]
    assert floor.bounds[1, 1] == pytest.approx(0.0)
    both = trimesh.util.concatenate(meshes)
    assert both.bounds[0, 1] < 0 and both.bounds[1, 1] == pytest.approx(3.0)
    # A camera on the floor's centre line looking down sees the floor at its height.
    cam = DepthCamera(kinect_intrinsics("v2"), make_transform(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]),
                                                              [0.0, 1.5, 0.0]), "v2")
    assert cam.render_clean([])[212, 256] == pytest.approx(1.5, abs=1e-4)
    with pytest.raises(InputError):
        studio_scene(room_min_xz_m=(1.0, -1.0))


def test_place_three_cameras_fan_out_in_front():
    T = place_cameras(3, distance_m=2.5, separation_deg=50.0, height_m=1.5)
    az = [np.rad2deg(np.arctan2(t[0, 3], t[2, 3])) for t in (T["cam0"], T["cam1"], T["cam2"])]
    assert np.allclose(az, [-50.0, 0.0, 50.0])
    with pytest.raises(InputError):
        place_cameras(0)
    with pytest.raises(InputError):
        place_cameras(2, distance_m=(3.0, 2.0), rng=np.random.default_rng(0))
