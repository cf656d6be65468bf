"""Board detection and background models on analytically rendered depth frames (a rectangle
in front of a wall, pinhole ray–plane intersection; no simulator), and the floor detector on
real Kinect-class frames from ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.background import background_from_frames, foreground_mask
from calibration.board import BoardNotFound, detect_board
from calibration.world import FloorNotFound, detect_floor
from gtcapture.camera import CameraIntrinsics

INTR = CameraIntrinsics(512, 424, 365.0, 365.0, 255.5, 211.5)
BOARD = (1.2, 0.9)
WALL_M = 4.5


def _render(center, R, rng, *, noise_m=0.002, occluder=None, size=BOARD):
    """(H, W) uint16 mm: a board (axes R, centre) in front of a wall at WALL_M; `occluder` is a
    (u0, v0, u1, v1) pixel box of a nearer object (0.5 m in front of the board)."""
    rays = INTR.pixel_rays()
    n = R[:, 2]
    t = (n @ center) / (rays @ n)
    local = (rays * t[..., None] - center) @ R
    inside = (np.abs(local[..., 0]) <= size[0] / 2) & (np.abs(local[..., 1]) <= size[1] / 2) & (t > 0)
    z = np.where(inside, t, WALL_M)
    if occluder is not None:
        u0, v0, u1, v1 = occluder
        z[v0:v1, u0:u1] = np.where(inside[v0:v1, u0:u1], t[v0:v1, u0:u1] - 0.5, z[v0:v1, u0:u1])
    return np.round((z + rng.normal(0, noise_m, z.shape)) * 1000).astype(np.uint16)


def _wall_background(rng, k=8, noise_m=0.002):
    frames = np.stack([_render(np.array([0, 0, 50.0]), np.eye(3), rng, noise_m=noise_m) for _ in range(k)])
    frames[:, :5, :5] = 0  # a corner that never reads
    return background_from_frames(frames, INTR, "empty-room")


def test_background_model_median_mad_and_unknown_pixels():
    rng = np.random.default_rng(0)
    bg = _wall_background(rng, k=15, noise_m=0.01)  # well above the 1 mm quantisation of the MAD
    assert bg.depth_m[100, 100] == pytest.approx(WALL_M, abs=0.01)
    np.testing.assert_array_equal(bg.depth_m, bg.median_m)
    assert np.median(bg.sigma_m[bg.depth_m > 0]) == pytest.approx(0.01, rel=0.25)
    assert np.all(bg.depth_m[:5, :5] == 0)
    # A recording with something moving in front: the farthest reading is the room, even
    # behind what stood in front in 8 of 10 frames (the median is not); a pixel without reading
    # in 3 of 10 frames has no background (what it sees sometimes is in front of nothing).
    frames = np.stack([_render(np.array([0, 0, 50.0]), np.eye(3), rng) for _ in range(10)])
    frames[:8, 200:220, 200:220] = 1500
    frames[:3, 300:310, 300:310] = 0
    bg2 = background_from_frames(frames, INTR, "temporal-far", moving=True)
    assert bg2.depth_m[210, 210] == pytest.approx(WALL_M, abs=0.01)
    assert bg2.median_m[210, 210] == pytest.approx(1.5)
    assert bg2.depth_m[305, 305] == 0 and bg2.median_m[305, 305] == pytest.approx(WALL_M, abs=0.005)
    fg = foreground_mask(frames[5].astype(np.float32) / 1000, bg2)
    assert fg[200:220, 200:220].all() and fg.sum() == 400 + 100


@pytest.mark.parametrize("stride", [1, 2])
def test_detects_a_tilted_board_plane_and_outline(stride):
    rng = np.random.default_rng(1)
    bg = _wall_background(rng)
    R = Rotation.from_euler("yx", [25, -15], degrees=True).as_matrix()
    center = np.array([0.2, 0.1, 2.6])
    det = detect_board(_render(center, R, rng), INTR, bg, BOARD, stride=stride)
    assert np.degrees(np.arccos(det.plane.normal @ R[:, 2])) < 0.1
    assert det.plane.offset_m == pytest.approx(R[:, 2] @ center, abs=0.001)
    assert np.linalg.norm(det.center_cam - center) < 0.02
    assert np.all(np.abs(det.size_error) < 0.06)
    assert det.rms_m == pytest.approx(0.002, rel=0.3) and det.fill > 0.9
    # Corners of the known size around the centre, along the outline's axes.
    sides = np.linalg.norm(np.diff(det.corners_cam[[0, 1, 2, 3, 0]], axis=0), axis=1)
    np.testing.assert_allclose(sorted(sides), sorted([*BOARD, *BOARD]), atol=1e-9)
    assert len(det.points_cam) <= 1500


def test_rejects_partial_occluded_and_missing_boards():
    rng = np.random.default_rng(2)
    bg = _wall_background(rng)
    R = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    with pytest.raises(BoardNotFound, match="image border"):
        detect_board(_render(np.array([1.3, 0.0, 2.5]), R, rng), INTR, bg, BOARD, stride=2)
    with pytest.raises(BoardNotFound, match="occluded"):  # a person in front of its middle
        detect_board(_render(np.array([0.0, 0.0, 2.5]), R, rng, occluder=(200, 150, 300, 260)), INTR, bg, BOARD,
                     stride=2)
    with pytest.raises(BoardNotFound, match="partial or occluded"):  # a board half the size
        detect_board(_render(np.array([0.0, 0.0, 2.5]), R, rng, size=(0.6, 0.45)), INTR, bg, BOARD, stride=2)
    with pytest.raises(BoardNotFound, match="too large"):
        detect_board(_render(np.array([0.0, 0.0, 2.5]), R, rng, size=(1.6, 1.1)), INTR, bg, BOARD, stride=2)
    with pytest.raises(BoardNotFound, match="nothing in front"):
        detect_board(_render(np.array([0, 0, 50.0]), np.eye(3), rng), INTR, bg, BOARD, stride=2)


SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_floor_of_a_real_kinect_recording():
    """PCL's grabber frames (a laptop and a box on a floor, Kinect-class sensor, camera pitched
    about 45° down): the floor is the dominant, lowest plane with Kinect-sized residuals."""
    from gtcapture.depth_formats import read_depth

    files = sorted((SHARED / "depth" / "pcl" / "grabber_sequences" / "tiff").glob("*_depth.tiff"))
    if not files:
        pytest.skip(f"real depth frames not found under {SHARED} (../shared/data is not part of the repository)")
    frames = [read_depth(f) for f in files]
    intr = frames[0].intrinsics
    bg = background_from_frames(np.stack([f.depth_mm for f in frames]), intr, "empty-room")
    floor = detect_floor(bg, intr, down_cam=(0.0, 1.0, 1.0))
    n_valid = int((bg.median_m[::2, ::2] > 0).sum())
    assert len(floor.points_cam) > 0.1 * n_valid
    assert floor.rms_m < 0.005
    angle_to_axis = np.degrees(np.arccos(floor.plane.normal[2]))
    assert 30.0 < angle_to_axis < 60.0
    # The other planes in view (box, laptop) are nearer to the camera than the floor.
    with pytest.raises(FloorNotFound):
        detect_floor(bg, intr, down_cam=(0.0, 1.0, 1.0), min_height_m=floor.plane.offset_m + 0.05)


def test_local_noise_follows_the_depth_noise_and_ignores_steps():
    """Kinect v2 depth is several times noisier in the image corners: the detector's edge and
    inlier bands follow the local noise (calibration.board.local_noise_m, blob_noise_m)."""
    from calibration.board import blob_noise_m, local_noise_m

    rng = np.random.default_rng(3)
    h, w = 120, 160
    plane = 2.0 + 0.004 * np.arange(w)[None, :] + 0.002 * np.arange(h)[:, None]  # tilted
    sigma = np.where(np.arange(w)[None, :] < w // 2, 0.002, 0.008) * np.ones((h, 1))
    z = (plane + rng.standard_normal((h, w)) * sigma).astype(np.float32)
    z[:, 100:] += 0.5  # a step
    noise = local_noise_m(z, z > 0)
    assert np.median(noise[:, 10:60]) == pytest.approx(0.002, rel=0.15)
    assert np.median(noise[:, 110:150]) == pytest.approx(0.008, rel=0.15)
    blob = np.zeros((h, w), bool)
    blob[10:110, 90:150] = True  # straddles the step: the MAD ignores it
    assert blob_noise_m(blob, z) == pytest.approx(0.008, rel=0.15)
