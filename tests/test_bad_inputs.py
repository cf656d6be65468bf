"""The bad-input catalogue of docs/formats.md: every malformed case tried on each file the toolkit
reads, and the error it gives (naming the file, and the line where there is one).

    .venv/bin/python -m tests.test_bad_inputs   prints the catalogue's table from a fresh run
"""

from __future__ import annotations

import io
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion import capture_log, ingest
from fusion.garment import load_garment
from fusion.samples import GarmentSamples
from gtcapture.bvh_parse import read_bvh
from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import InputError
from gtcapture.layout import DepthStream, read_depth_png, read_extrinsics

INTR = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
BVH_OK = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 90 0 0 0 0 0 0 0
0 90 1 0 0 0 0 0 0
"""


def _text(name, text):
    def make(d: Path) -> Path:
        (d / name).write_text(text)
        return d / name
    return make


def _bvh(old, new):
    assert old in BVH_OK
    return _text("clip.bvh", BVH_OK.replace(old, new))


def _png(img=None, raw=None):
    def make(d: Path) -> Path:
        p = d / "000000.png"
        if raw is not None:
            p.write_bytes(raw(_png_bytes()))
        else:
            cv2.imwrite(str(p), img)
        return p
    return make


def _png_bytes() -> bytes:
    return cv2.imencode(".png", np.full((48, 64), 1500, np.uint16))[1].tobytes()


def _frames_csv(text):
    def make(d: Path) -> Path:
        (d / "depth").mkdir()
        (d / "frames.csv").write_text(text)
        return d
    return make


def _npz(**override):
    def make(d: Path) -> Path:
        n, i = 4, 2
        arrays = dict(t_s=np.arange(n) * 0.01, acc_mps2=np.zeros((n, i, 3)), gyr_radps=np.zeros((n, i, 3)),
                      mag_uT=np.zeros((n, i, 3)), valid=np.ones((n, i), bool), ir_t_s=np.arange(2) * 0.004,
                      ir_mm=np.zeros((2, 1)), ir_valid=np.ones((2, 1), bool))
        arrays.update(override)
        arrays = {k: v for k, v in arrays.items() if v is not None}
        np.savez(d / "imu.npz", **arrays)
        return d / "imu.npz"
    return make


def _capture(data: bytes):
    def make(d: Path) -> Path:
        (d / "packets.bin").write_bytes(data)
        return d / "packets.bin"
    return make


def _joint_angles(transform):
    def make(d: Path) -> Path:
        from gtcapture.stage_files import write_joint_angles_csv

        q = np.zeros((3, 12, 4))
        q[..., 3] = 1.0
        path = write_joint_angles_csv(d / "joint_angles.csv", np.array([0.0, 0.01, 0.02]), q)
        path.write_text(transform(path.read_text()))
        return path
    return make


def _read_frames(d: Path):
    return DepthStream(d, INTR).frames()


def _read_joint_angles(p: Path):
    from gtcapture.stage_files import read_joint_angles_csv

    return read_joint_angles_csv(p)


def _ingest(p: Path):
    return ingest.ingest(capture_log.read_capture_log(p), load_garment())


HEADER = capture_log.file_header()
RECORD = capture_log.RECORD_HEADER
CASES = [  # (file, case, make input in a directory → path, read it, a fragment of the expected message)
    ("BVH", "empty file", _text("clip.bvh", ""), read_bvh, "unexpected end of file, expected HIERARCHY"),
    ("BVH", "no HIERARCHY line", _bvh("HIERARCHY\n", "HIERARCHIE\n"), read_bvh, "expected HIERARCHY"),
    ("BVH", "a '}' missing", _bvh("    }\n  }\n}\n", "    }\n  }\n"), read_bvh, "unbalanced braces"),
    ("BVH", "CHANNELS count wrong", _bvh("CHANNELS 3 Z", "CHANNELS 4 Z"), read_bvh, "says 4 but lists 3"),
    ("BVH", "unknown channel", _bvh("3 Zrotation Xrotation Yrotation", "3 Zrotation Xrotation Wrotation"),
     read_bvh, "unknown channel 'Wrotation'"),
    ("BVH", "joint without OFFSET", _bvh("    OFFSET 0 10 0\n    CHANNELS", "    CHANNELS"), read_bvh,
     "has no OFFSET"),
    ("BVH", "fewer frame lines than Frames:", _bvh("0 90 1 0 0 0 0 0 0\n", ""), read_bvh, "truncated MOTION"),
    ("BVH", "a frame line too short", _bvh("0 90 1 0 0 0 0 0 0", "0 90 1 0 0 0 0 0"), read_bvh,
     "frame 1 has 8 values, the hierarchy has 9"),
    ("BVH", "a value not a number", _bvh("0 90 1 0 0", "0 90 x 0 0"), read_bvh, "'x' is not a number"),
    ("BVH", "NaN in a frame", _bvh("0 90 1 0 0", "0 90 nan 0 0"), read_bvh, "NaN or infinite"),
    ("BVH", "Frame Time not positive", _bvh("Frame Time: 0.0333333", "Frame Time: 0"), read_bvh,
     "Frame Time must be one positive number"),
    ("depth PNG", "missing", lambda d: d / "000000.png", read_depth_png, "missing depth frame"),
    ("depth PNG", "truncated", _png(raw=lambda b: b[:len(b) // 2]), read_depth_png, "not a readable image"),
    ("depth PNG", "not an image", _png(raw=lambda b: b"hello"), read_depth_png, "not a readable image"),
    ("depth PNG", "8-bit", _png(np.zeros((48, 64), np.uint8)), read_depth_png,
     "expected a single-channel 16-bit PNG in mm, got uint8"),
    ("depth PNG", "16-bit colour", _png(np.zeros((48, 64, 3), np.uint16)), read_depth_png,
     "expected a single-channel 16-bit PNG in mm, got uint16 with shape (48, 64, 3)"),
    ("depth PNG", "size differs from the camera", _png(np.zeros((40, 64), np.uint16)),
     lambda p: read_depth_png(p, INTR), "image is 64×40, camera is 64×48"),
    ("frames.csv", "missing", lambda d: d, _read_frames, "missing frames.csv"),
    ("frames.csv", "wrong header", _frames_csv("frame,t_s\n0,1.0\n"), _read_frames,
     "header must be frame,t_device_s,t_host_s"),
    ("frames.csv", "a row too short", _frames_csv("frame,t_device_s,t_host_s\n0,1.0\n"), _read_frames,
     "bad row ['0', '1.0']"),
    ("frames.csv", "a time not a number", _frames_csv("frame,t_device_s,t_host_s\n0,1.0,abc\n"), _read_frames,
     "expected frame,t_device_s,t_host_s"),
    ("frames.csv", "NaN time", _frames_csv("frame,t_device_s,t_host_s\n0,1.0,2.0\n1,nan,2.1\n"), _read_frames,
     "timestamps must be finite seconds"),
    ("frames.csv", "frame index repeated", _frames_csv("frame,t_device_s,t_host_s\n0,1.0,2.0\n0,1.1,2.1\n"),
     _read_frames, "frame indices must be strictly increasing"),
    ("frames.csv", "host time going back", _frames_csv("frame,t_device_s,t_host_s\n0,1.0,2.0\n1,1.1,1.9\n"),
     _read_frames, "t_host_s must be strictly increasing"),
    ("calibration.json", "missing", lambda d: d / "calibration.json", read_extrinsics, "calibration"),
    ("calibration.json", "not JSON", _text("calibration.json", "{cameras"), read_extrinsics, "JSON"),
    ("calibration.json", "no cameras object", _text("calibration.json", '{"qa": {}}'), read_extrinsics,
     'expected a "cameras" object'),
    ("calibration.json", "a camera asked for is absent", _text("calibration.json", '{"cameras": {}}'),
     lambda p: read_extrinsics(p, ["cam0"]), "no extrinsics for camera cam0"),
    ("calibration.json", "T_world_cam not 4×4", _text("calibration.json", '{"cameras": {"cam0": {"T_world_cam": '
                                                                          '[[1, 0], [0, 1]]}}}'),
     read_extrinsics, "T_world_cam must be a 4×4 rigid transform"),
    ("calibration.json", "T_world_cam not rigid", _text("calibration.json", json.dumps(
        {"cameras": {"cam0": {"T_world_cam": (2 * np.eye(4)).tolist()}}})), read_extrinsics,
     "T_world_cam must be a 4×4 rigid transform"),
    ("packets.bin", "missing", lambda d: d / "packets.bin", capture_log.read_capture_log, "missing"),
    ("packets.bin", "shorter than its header", _capture(HEADER[:5]), capture_log.read_capture_log,
     "shorter than the"),
    ("packets.bin", "not a capture log", _capture(b"PK\x03\x04" + bytes(60)), capture_log.read_capture_log,
     "not a capture log"),
    ("packets.bin", "a newer format version", _capture(capture_log.FILE_HEADER.pack(capture_log.FILE_MAGIC, 99, 16, 0)),
     capture_log.read_capture_log, "is not supported"),
    ("packets.bin", "no datagram of this garment", _capture(HEADER + RECORD.pack(3, 1.0) + b"abc"), _ingest,
     "the capture holds no valid packet of this garment"),
    ("imu.npz", "missing", lambda d: d / "imu.npz", GarmentSamples.load, "missing garment samples file"),
    ("imu.npz", "not an npz", _text("imu.npz", "hello"), GarmentSamples.load, "not a .npz archive"),
    ("imu.npz", "an array missing", _npz(gyr_radps=None), GarmentSamples.load, "missing arrays ['gyr_radps']"),
    ("imu.npz", "shapes disagree", _npz(gyr_radps=np.zeros((3, 2, 3))), GarmentSamples.load,
     "gyr_radps must be (N=4, I, 3), got (3, 2, 3)"),
    ("imu.npz", "time going back", _npz(t_s=np.array([0.0, 0.02, 0.01, 0.03])), GarmentSamples.load,
     "t_s must be strictly increasing"),
    ("joint_angles.csv", "missing", lambda d: d / "joint_angles.csv", _read_joint_angles, "missing joint angles"),
    ("joint_angles.csv", "no t_s column", _joint_angles(lambda t: "time" + t[3:]), _read_joint_angles,
     "header lacks the columns ['t_s']"),
    ("joint_angles.csv", "a joint's column missing", _joint_angles(lambda t: t.replace("_qw", "_w", 1)),
     _read_joint_angles, "header lacks the columns ['MiddleSpine_qw']"),
    ("joint_angles.csv", "a row cut short", _joint_angles(lambda t: t.rstrip("\n").rsplit(",", 3)[0] + "\n"),
     _read_joint_angles, "82 cells under a header of 85 columns"),
    ("joint_angles.csv", "time going back", _joint_angles(lambda t: t.replace("\n0.010000000,", "\n-0.01,")),
     _read_joint_angles, "t_s must be ≥ 2 finite, strictly increasing times"),
]


def run_case(make, read, d: Path) -> tuple[Path, InputError]:
    path = make(d)
    with pytest.raises(InputError) as e:
        read(path)
    return path, e.value


@pytest.mark.parametrize("kind, case, make, read, fragment", CASES, ids=[f"{k}: {c}" for k, c, *_ in CASES])
def test_a_malformed_file_gives_an_error_naming_it(tmp_path, kind, case, make, read, fragment):
    path, err = run_case(make, read, tmp_path)
    assert fragment in str(err)
    assert str(path) in str(err)  # the file is named


def catalogue() -> str:
    """The markdown table of docs/formats.md's bad-input catalogue, from a fresh run of CASES."""
    out = io.StringIO()
    out.write("| file | malformed case | error (FILE = the file's path) |\n|---|---|---|\n")
    for kind, case, make, read, _ in CASES:
        with tempfile.TemporaryDirectory() as d:
            path, err = run_case(make, read, Path(d))
            msg = " ".join(str(err).replace(str(path), "FILE").replace("|", "\\|").split())
            out.write(f"| {kind} | {case} | {type(err).__name__}: {msg} |\n")
    return out.getvalue()


if __name__ == "__main__":
    sys.stdout.write(catalogue())
