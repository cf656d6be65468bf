import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.camera import CameraIntrinsics, depth_to_points, project_points
from gtcapture.errors import FormatError, InputError
from gtcapture.frames import make_transform
from gtcapture.layout import Session, extrinsics_to_json, read_extrinsics

CAM = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)


def make_session(tmp_path, n_frames=3):
    s = Session.create(tmp_path / "s", {"cam0": CAM, "cam1": CAM})
    trial = s.create_trial("t01", subject="A", motion="walking")
    for cam in s.camera_names:
        stream = trial.kinect(cam)
        for i in range(n_frames):
            stream.write_frame(i, np.full((48, 64), 1000 + i, np.uint16), i / 30, 100 + i / 30)
        stream.close()
    return s, trial


def test_session_round_trip(tmp_path):
    s, trial = make_session(tmp_path)
    s2 = Session.open(s.path)
    assert s2.camera_names == ["cam0", "cam1"]
    assert s2.intrinsics("cam1") == CAM
    assert s2.trial_ids() == ["t01"]
    frames = s2.trial("t01").kinect("cam0").validate()
    np.testing.assert_allclose(frames.t_host_s, 100 + np.arange(3) / 30)
    assert s2.trial("t01").kinect("cam0").read_frame(2)[0, 0] == 1002
    s2.validate()


def test_create_never_overwrites(tmp_path):
    s, trial = make_session(tmp_path)
    with pytest.raises(FileExistsError):
        Session.create(s.path, {"cam0": CAM})
    with pytest.raises(FileExistsError):
        s.create_trial("t01")
    with pytest.raises(FileExistsError):
        trial.kinect("cam0").write_frame(0, np.zeros((48, 64), np.uint16), 0, 0)


def test_missing_camera_and_frames_are_named(tmp_path):
    s, trial = make_session(tmp_path)
    (trial.path / "kinect" / "cam1" / "depth" / "000001.png").unlink()
    with pytest.raises(InputError, match="missing.*000001.png"):
        s.validate()
    import shutil
    shutil.rmtree(trial.path / "kinect" / "cam1")
    with pytest.raises(InputError, match="no recording for camera cam1"):
        trial.validate()
    with pytest.raises(InputError, match="no camera 'cam7'"):
        s.intrinsics("cam7")


def test_wrong_png_type_and_corrupt_png(tmp_path):
    s, trial = make_session(tmp_path)
    path = trial.path / "kinect" / "cam0" / "depth" / "000000.png"
    cv2.imwrite(str(path), np.zeros((48, 64), np.uint8))
    with pytest.raises(FormatError, match="16-bit"):
        trial.kinect("cam0").read_frame(0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(FormatError, match="corrupt"):
        trial.kinect("cam0").read_frame(0)
    with pytest.raises(InputError, match="uint16"):
        trial.kinect("cam0").write_frame(9, np.zeros((48, 64), np.float32), 0, 0)


def test_bad_frames_csv_names_line(tmp_path):
    s, trial = make_session(tmp_path)
    csv_path = trial.path / "kinect" / "cam0" / "frames.csv"
    csv_path.write_text("frame,t_device_s,t_host_s\n0,0.0,1.0\n1,zero,2.0\n")
    with pytest.raises(FormatError, match=r"frames.csv:3"):
        trial.kinect("cam0").frames()


def test_calibration_json_schema(tmp_path, rng):
    s, _ = make_session(tmp_path)
    T = {c: make_transform(Rotation.random(random_state=i), rng.normal(size=3)) for i, c in enumerate(s.camera_names)}
    (s.path / "calibration.json").write_text(json.dumps({"cameras": extrinsics_to_json(T), "qa": {}}))
    back = s.read_calibration()
    for c in T:
        np.testing.assert_allclose(back[c], T[c])
    bad = {"cameras": {"cam0": {"T_world_cam": np.eye(3).tolist()}}}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="bad.json"):
        read_extrinsics(tmp_path / "bad.json")


def test_backprojection_round_trip(rng):
    cam = CameraIntrinsics(40, 30, 35.0, 36.0, 19.2, 14.7)
    depth_mm = rng.integers(500, 4000, size=(30, 40)).astype(np.uint16)
    depth_mm[3, 5] = 0
    pts, idx = depth_to_points(depth_mm, cam)
    assert len(pts) == 40 * 30 - 1
    uv = project_points(pts, cam)
    np.testing.assert_allclose(uv[:, 0], idx % 40, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], idx // 40, atol=1e-9)
    np.testing.assert_allclose(pts[:, 2], depth_mm.reshape(-1)[idx] / 1000.0)


def test_closed_stream_is_never_rewritten(tmp_path):
    s, trial = make_session(tmp_path)
    before = (trial.path / "kinect" / "cam0" / "frames.csv").read_text()
    with pytest.raises(FileExistsError):
        trial.kinect("cam0").close()  # a fresh object knows no frames: it must not wipe the index
    assert (trial.path / "kinect" / "cam0" / "frames.csv").read_text() == before


def test_host_time_must_increase(tmp_path):
    s, trial = make_session(tmp_path)
    csv_path = trial.path / "kinect" / "cam0" / "frames.csv"
    csv_path.write_text("frame,t_device_s,t_host_s\n0,0.0,1.0\n1,0.1,0.9\n")
    with pytest.raises(FormatError, match=r"frames.csv:3.*t_host_s"):
        trial.kinect("cam0").frames()
    csv_path.write_text("frame,t_device_s,t_host_s\n0,0.0,nan\n")
    with pytest.raises(FormatError, match=r"frames.csv:2.*finite"):
        trial.kinect("cam0").frames()


def test_trial_open_from_inside(tmp_path, monkeypatch):
    s, trial = make_session(tmp_path)
    monkeypatch.chdir(trial.path)
    from gtcapture.layout import Trial
    assert Trial.open(".").trial_id == "t01"


def test_distorted_rays_reproject_to_their_pixels():
    cam = CameraIntrinsics(80, 60, 70.0, 71.0, 40.3, 29.8, distortion=(0.09, -0.27, 0.001, -0.002, 0.1))
    rays = cam.pixel_rays().reshape(-1, 3)
    uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    u, v = np.meshgrid(np.arange(80.0), np.arange(60.0))
    np.testing.assert_allclose(uv.reshape(-1, 2), np.c_[u.ravel(), v.ravel()], atol=1e-3)
    with pytest.raises(InputError, match="finite"):
        CameraIntrinsics(80, 60, np.nan, 70.0, 40.0, 30.0)
