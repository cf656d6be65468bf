"""The cameras' own recording formats, written by the formats' libraries here (PyAV for Matroska,
rosbags for ROS1 bags, OpenCV PNGs for Kinect v2 dumps) from simulated depth frames, read back
through the importers and compared frame by frame."""

from __future__ import annotations

import json
import shutil
import struct
from fractions import Fraction

import cv2
import numpy as np
import pytest

from gtcapture.camera import CameraIntrinsics, depth_to_points
from gtcapture.cli import main
from gtcapture.errors import FormatError, InputError
from gtcapture.k4a_recording import depth_intrinsics, read_k4a_recording
from gtcapture.kinect_v2_dump import read_kinect_v2_dump
from gtcapture.layout import Session
from gtcapture.realsense_bag import read_realsense_bag

# A real Azure Kinect's depth calibration (raw, unitized) and the NFOV_UNBINNED intrinsics the SDK
# printed for it (github.com/panispani/3DReconstruct, pointCloudGen/calib.md): cx, cy, fx, fy,
# k1…k6, codx, cody, p2, p1.
K4A_DEPTH_PARAMS = [0.5122697949409485, 0.49451231956481934, 0.4921168386936188, 0.4921667277812958,
                    3.1305770874023438, 2.324939012527466, 0.1304156482219696, 3.458651542663574, 3.350114583969116,
                    0.6629416346549988, 0.0, 0.0, -0.0000511557373101823, 0.00008132171933539212]
K4A_SDK_NFOV_UNBINNED = {"cx": 332.064270, "cy": 325.880615, "fx": 503.927643, "fy": 503.978729}


def _k4a_calibration() -> dict:
    return {"CalibrationInformation": {"Cameras": [
        {"Location": "CALIBRATION_CameraLocationD0", "Purpose": "CALIBRATION_CameraPurposeDepth",
         "Intrinsics": {"ModelType": "CALIBRATION_LensDistortionModelBrownConrady", "ModelParameterCount": 14,
                        "ModelParameters": K4A_DEPTH_PARAMS},
         "MetricRadius": 1.74, "SensorWidth": 1024, "SensorHeight": 1024,
         "Rt": {"Rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "Translation": [0, 0, 0]}}]}}


def sim_frames(width: int, height: int, n: int, seed: int = 0) -> list[np.ndarray]:
    """n noisy simulated depth frames (uint16 mm) of the studio with a box moving across it."""
    import trimesh

    from gtcapture.sim.kinect import DepthCamera, look_at

    f = 0.71 * width
    intr = CameraIntrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
    cam = DepthCamera(intr, look_at(np.array([0.0, 1.4, 3.0]), np.array([0.0, 1.0, 0.0])))
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        box = trimesh.creation.box((0.4, 0.6, 0.3))
        box.apply_translation([-0.6 + 0.1 * i, 1.0, 0.0])
        frames.append(cam.render([box], rng))
    return frames


# -- Azure Kinect .mkv ---------------------------------------------------------------------------------
class _Pipe:
    """A write-only, unseekable output: FFmpeg then writes a live stream (the segment's size unknown)."""

    def __init__(self):
        self.parts = []

    def write(self, b):
        self.parts.append(bytes(b))
        return len(b)

    def seekable(self):
        return False


def write_k4a_mkv(path, frames, pts_ms, *, mode="NFOV_2X2BINNED", start_offset_ns=1_234_567_000,
                  creation_time="2026-05-04T10:20:30Z", calibration=None, live=False):
    """A k4arecorder-style recording written with PyAV (FFmpeg's Matroska muxer): depth track
    "DEPTH" (V_MS/VFW/FOURCC), big-endian 16-bit frames, tags K4A_DEPTH_MODE and
    K4A_START_OFFSET_NS, the calibration.json attachment, DateUTC from creation_time.  FFmpeg
    leaves raw video's FOURCC 0 and stores the height negative (top-down); the BITMAPINFOHEADER is
    then set as k4arecorder writes it (FOURCC b16g, positive height): same length, same place.
    live: written as a stream (unknown segment size) and every cluster's size then marked unknown
    too (a size field of all ones, same length), as a live muxer leaves them."""
    av = pytest.importorskip("av", reason="PyAV writes the Matroska test recordings (test extra)")
    h, w = frames[0].shape
    pipe = _Pipe()
    with av.open(pipe if live else str(path), "w", format="matroska", options={"allow_raw_vfw": "1"}) as c:
        c.metadata["K4A_DEPTH_MODE"] = mode
        c.metadata["K4A_START_OFFSET_NS"] = str(start_offset_ns)
        if creation_time:
            c.metadata["creation_time"] = creation_time
        s = c.add_mux_stream("rawvideo", width=w, height=h, time_base=Fraction(1, 1000))
        s.metadata["title"] = "DEPTH"
        c.add_attachment("calibration.json", "application/json",
                         json.dumps(calibration or _k4a_calibration()).encode())
        for img, t in zip(frames, pts_ms):
            p = av.Packet(np.ascontiguousarray(img, dtype=">u2").tobytes())
            p.stream, p.pts, p.dts, p.time_base = s, int(t), int(t), Fraction(1, 1000)
            c.mux(p)
    if live:
        data = bytearray(b"".join(pipe.parts))
        assert b"\x18\x53\x80\x67\x01\xff\xff\xff\xff\xff\xff\xff" in data  # segment of unknown size
        at = data.find(b"\x1f\x43\xb6\x75")
        while at >= 0:
            n = 9 - data[at + 4].bit_length()
            data[at + 4:at + 4 + n] = ((1 << (7 * n)) - 1 | (1 << (7 * n))).to_bytes(n, "big")
            at = data.find(b"\x1f\x43\xb6\x75", at + 4)
        path.write_bytes(bytes(data))
    data = path.read_bytes()
    ffmpeg_header = struct.pack("<Iii", 40, w, -h)
    assert data.count(ffmpeg_header) == 1
    at = data.index(ffmpeg_header)
    path.write_bytes(data[:at] + struct.pack("<IiiHH4s", 40, w, h, 1, 16, b"b16g") + data[at + 20:])


def test_k4a_mode_intrinsics_match_the_sdk_on_a_real_calibration():
    intr = depth_intrinsics(_k4a_calibration(), "NFOV_UNBINNED")
    assert (intr.width, intr.height) == (640, 576)
    for key, value in K4A_SDK_NFOV_UNBINNED.items():
        assert getattr(intr, key) == pytest.approx(value, abs=2e-4)  # the SDK computes in float32
    p = K4A_DEPTH_PARAMS
    assert intr.distortion == pytest.approx((p[4], p[5], p[13], p[12], p[6], p[7], p[8], p[9]))
    binned = depth_intrinsics(_k4a_calibration(), "NFOV_2X2BINNED")
    assert (binned.width, binned.height) == (320, 288)
    # binning halves the focal length; both keep the principal point on the same optical axis
    assert binned.fx == pytest.approx(intr.fx / 2)
    assert binned.cx + 0.5 == pytest.approx((intr.cx + 0.5) / 2)


@pytest.mark.parametrize("live", [False, True], ids=["file", "live-stream"])
def test_k4a_recording_round_trip(tmp_path, live):
    frames = sim_frames(320, 288, 6)
    pts_ms = np.cumsum([0, 33, 34, 33, 33, 34])
    path = tmp_path / "board-cam0.mkv"
    write_k4a_mkv(path, frames, pts_ms, live=live)
    rec = read_k4a_recording(path)
    assert len(rec) == 6 and rec.source_format == "k4a-mkv"
    assert rec.intrinsics == depth_intrinsics(_k4a_calibration(), "NFOV_2X2BINNED")
    np.testing.assert_array_equal(rec.t_device_s, (pts_ms * 1_000_000 + 1_234_567_000) / 1e9)
    start = 1777890030.0  # 2026-05-04T10:20:30Z
    np.testing.assert_allclose(rec.t_host_s, start + rec.t_device_s - rec.t_device_s[0], rtol=0, atol=1e-6)
    for got, want in zip(rec.frames(), frames, strict=True):
        np.testing.assert_array_equal(got, want)


def test_k4a_truncated_and_wrong_recordings_name_file_and_frame(tmp_path):
    frames = sim_frames(320, 288, 4)
    path = tmp_path / "cut.mkv"
    write_k4a_mkv(path, frames, [0, 33, 67, 100])
    whole = path.read_bytes()
    frame_bytes = 320 * 288 * 2
    path.write_bytes(whole[:len(whole) - frame_bytes - frame_bytes // 2])  # inside the third frame
    with pytest.raises(FormatError, match=r"cut\.mkv.*truncated.*depth frame 2 is incomplete"):
        read_k4a_recording(path)
    bad = tmp_path / "short-frame.mkv"
    write_k4a_mkv(bad, [frames[0], frames[1][:-1]], [0, 33])
    rec = read_k4a_recording(bad)
    with pytest.raises(FormatError, match=r"short-frame\.mkv.*depth frame 1 has"):
        list(rec.frames())
    colour = tmp_path / "not-k4a.mkv"
    write_k4a_mkv(colour, frames[:1], [0], mode="WFOV_UNBINNED")
    with pytest.raises(FormatError, match=r"not-k4a\.mkv.*320×288.*1024×1024"):
        read_k4a_recording(colour)
    other = tmp_path / "other.mkv"
    other.write_bytes(b"\x00" * 64)
    with pytest.raises(FormatError, match=r"other\.mkv: not a Matroska file"):
        read_k4a_recording(other)
    empty = tmp_path / "empty.mkv"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match=r"empty\.mkv: not a Matroska file"):
        read_k4a_recording(empty)


def test_import_depth_cli_reads_a_k4a_recording(tmp_path, capsys):
    frames = sim_frames(320, 288, 3)
    path = tmp_path / "walk-cam0.mkv"
    write_k4a_mkv(path, frames, [0, 33, 67], creation_time=None)
    assert main(["import-depth", str(tmp_path / "s"), "--camera", "cam0", "--into", "trial:walk-01", str(path)]) == 0
    assert "device clock" in capsys.readouterr().err  # no DateUTC: host time is said to be the device's
    session = Session.open(tmp_path / "s")
    assert session.intrinsics("cam0") == depth_intrinsics(_k4a_calibration(), "NFOV_2X2BINNED")
    stream = session.trial("walk-01").kinect("cam0")
    table = stream.validate()
    np.testing.assert_array_equal(table.t_device_s, (np.array([0, 33, 67]) * 1_000_000 + 1_234_567_000) / 1e9)
    for i, want in enumerate(frames):
        np.testing.assert_array_equal(stream.read_frame(i), want)
    # another device's recording is not filed under the same camera
    other = _k4a_calibration()
    other["CalibrationInformation"]["Cameras"][0]["Intrinsics"]["ModelParameters"][2] *= 1.01
    path2 = tmp_path / "walk-cam0-other-device.mkv"
    write_k4a_mkv(path2, frames, [0, 33, 67], calibration=other)
    assert main(["import-depth", str(tmp_path / "s"), "--camera", "cam0", "--into", "board", str(path2)]) == 2
    assert "another device" in capsys.readouterr().err
    # the 8-coefficient rational distortion back-projects (OpenCV undistorts it)
    pts, _ = depth_to_points(stream.read_frame(0), session.intrinsics("cam0"))
    assert len(pts) == np.count_nonzero(frames[0]) and np.all(np.isfinite(pts))


# -- RealSense .bag -----------------------------------------------------------------------------------
RS_K = [308.5, 0.0, 213.1, 0.0, 308.9, 119.7, 0.0, 0.0, 1.0]  # a D435 at 424×240 (the test's numbers)


def write_realsense_bag(path, frames, t_device_s, t_host_ms, *, depth_units_m=0.001, raw=None):
    """A RealSense-SDK-style bag written with rosbags: camera_info, Depth Units, the depth images
    (mono16, header stamp = device time) and their system_time metadata at the image's bag time."""
    pytest.importorskip("rosbags", reason="rosbags writes the .bag test recordings (test extra)")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    h, w = frames[0].shape
    root = "/device_0/sensor_0/Depth_0"

    def header(t_s):
        sec = int(t_s)
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=round((t_s - sec) * 1e9)), frame_id="0")

    with Writer(path) as bag:
        info_c = bag.add_connection(f"{root}/info/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        units_c = bag.add_connection("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32",
                                     typestore=ts)
        img_c = bag.add_connection(f"{root}/image/data", "sensor_msgs/msg/Image", typestore=ts)
        meta_c = bag.add_connection(f"{root}/image/metadata", "diagnostic_msgs/msg/KeyValue", typestore=ts)
        info = T["sensor_msgs/msg/CameraInfo"](
            header=header(0.0), height=h, width=w, distortion_model="Brown Conrady", D=np.zeros(5),
            K=np.array(RS_K), R=np.eye(3).ravel(), P=np.zeros(12), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        bag.write(info_c, 1, ts.serialize_ros1(info, info_c.msgtype))
        bag.write(units_c, 1, ts.serialize_ros1(T["std_msgs/msg/Float32"](data=depth_units_m), units_c.msgtype))
        for i, img in enumerate(raw if raw is not None else frames):
            t_bag = 1_000_000 + int(i * 33.3e6)
            msg = T["sensor_msgs/msg/Image"](header=header(t_device_s[i]), height=h, width=w, encoding="mono16",
                                             is_bigendian=0, step=w * 2,
                                             data=np.frombuffer(img.astype("<u2").tobytes(), dtype=np.uint8))
            bag.write(img_c, t_bag, ts.serialize_ros1(msg, img_c.msgtype))
            for key, value in (("Frame number", str(i)), ("system_time", repr(float(t_host_ms[i])))):
                kv = T["diagnostic_msgs/msg/KeyValue"](key=key, value=value)
                bag.write(meta_c, t_bag, ts.serialize_ros1(kv, meta_c.msgtype))


def test_realsense_bag_round_trip(tmp_path):
    frames = sim_frames(424, 240, 5)
    t_dev = 1234.5 + np.arange(5) / 30 + np.array([0, 1e-4, -2e-4, 0, 3e-4])
    t_host_ms = 1.7e12 + np.arange(5) * 33.4 + 7.25
    path = tmp_path / "trial.bag"
    write_realsense_bag(path, frames, t_dev, t_host_ms)
    rec = read_realsense_bag(path)
    assert rec.intrinsics == CameraIntrinsics(424, 240, 308.5, 308.9, 213.1, 119.7, model="realsense")
    np.testing.assert_allclose(rec.t_device_s, t_dev, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.t_host_s, t_host_ms / 1000, rtol=0, atol=1e-9)
    assert "system_time" in rec.host_clock
    for got, want in zip(rec.frames(), frames, strict=True):
        np.testing.assert_array_equal(got, want)


def test_realsense_depth_units_convert_to_mm(tmp_path):
    frames = sim_frames(424, 240, 2)
    raw = [(f.astype(np.float64) * 10).clip(0, 65535).astype(np.uint16) for f in frames]  # 0.1 mm units
    path = tmp_path / "fine.bag"
    write_realsense_bag(path, frames, [1.0, 1.04], [1e12, 1e12 + 40], depth_units_m=0.0001, raw=raw)
    got = list(read_realsense_bag(path).frames())
    for g, f, r in zip(got, frames, raw):
        keep = (r < 65535)  # values that fitted in 16 bits of 0.1 mm
        np.testing.assert_array_equal(g[keep], f[keep])


def test_realsense_bad_bags_name_the_file(tmp_path):
    frames = sim_frames(424, 240, 3)
    path = tmp_path / "rs.bag"
    write_realsense_bag(path, frames, [1.0, 1.033, 1.067], [1e12, 1e12 + 33, 1e12 + 67])
    cut = tmp_path / "cut.bag"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(FormatError, match=r"cut\.bag.*not a readable ROS1 bag"):
        read_realsense_bag(cut)
    back = tmp_path / "backwards.bag"
    write_realsense_bag(back, frames, [1.0, 1.033, 1.02], [1e12, 1e12 + 33, 1e12 + 67])
    with pytest.raises(FormatError, match=r"backwards\.bag.*frame 2: device timestamp"):
        read_realsense_bag(back)
    with pytest.raises(InputError, match="missing"):
        read_realsense_bag(tmp_path / "absent.bag")


# -- Kinect v2 dumps -----------------------------------------------------------------------------------
def write_kinect_v2_dump(directory, frames, ticks, host_s=None, *, clock=None):
    directory.mkdir(parents=True)
    lines = [f"# device_clock: {clock}"] if clock else []
    for i, (img, t) in enumerate(zip(frames, ticks)):
        name = f"depth_{i:05d}.png"
        cv2.imwrite(str(directory / name), img)
        lines.append(f"{name} {t}" + (f" {host_s[i]!r}" if host_s is not None else ""))
    (directory / "timestamps.txt").write_text("\n".join(lines) + "\n")


def test_kinect_v2_dump_round_trip_with_real_ir_calibration(tmp_path, shared_data):
    frames = sim_frames(512, 424, 4)
    ticks = [81234, 81567, 81900, 82234]  # libfreenect2: 0.1 ms ticks
    host = [1.7e9 + 0.0331 * i for i in range(4)]
    dump = tmp_path / "dump"
    write_kinect_v2_dump(dump, frames, ticks, host)
    shutil.copy(shared_data / "calibration/kinect_v2_iai/data/196605135147/calib_ir.yaml", dump)
    rec = read_kinect_v2_dump(dump)
    assert (rec.intrinsics.fx, rec.intrinsics.fy) == pytest.approx((366.94757270064110, 364.79117165721783))
    assert (rec.intrinsics.cx, rec.intrinsics.cy) == pytest.approx((242.98551682775121, 207.69853575457685))
    assert rec.intrinsics.distortion[0] == pytest.approx(9.6558110377123016e-02)
    np.testing.assert_allclose(rec.t_device_s, np.array(ticks) * 1e-4)
    np.testing.assert_array_equal(rec.t_host_s, host)
    for got, want in zip(rec.frames(), frames, strict=True):
        np.testing.assert_array_equal(got, want)


def test_kinect_v2_factory_params_and_sdk_clock(tmp_path):
    frames = sim_frames(512, 424, 2)
    dump = tmp_path / "dump"
    write_kinect_v2_dump(dump, frames, [10_000_000, 10_333_333], clock="kinect-sdk")
    (dump / "ir_camera_params.json").write_text(json.dumps(
        {"fx": 365.456, "fy": 365.456, "cx": 254.878, "cy": 205.395, "k1": 0.0905474, "k2": -0.26819,
         "k3": 0.0950862, "p1": 0.0, "p2": 0.0}))
    rec = read_kinect_v2_dump(dump)
    assert rec.intrinsics.distortion == (0.0905474, -0.26819, 0.0, 0.0, 0.0950862)
    np.testing.assert_allclose(rec.t_device_s, [1.0, 1.0333333])
    assert "device clock" in rec.host_clock


def test_kinect_v2_bad_dumps_name_file_and_frame(tmp_path):
    frames = sim_frames(512, 424, 3)
    dump = tmp_path / "dump"
    write_kinect_v2_dump(dump, [frames[0], frames[1][:400], frames[2]], [1, 2, 3])
    with pytest.raises(FormatError, match=r"depth_00001\.png.*frame 1: expected a 512×424"):
        list(read_kinect_v2_dump(dump).frames())
    (dump / "depth_00002.png").unlink()
    with pytest.raises(FormatError, match=r"timestamps\.txt.*frame 2: depth_00002\.png is listed but missing"):
        read_kinect_v2_dump(dump)
    (dump / "timestamps.txt").write_text("depth_00000.png 1\ndepth_00001.png one\n")
    with pytest.raises(FormatError, match=r"timestamps\.txt:2:"):
        read_kinect_v2_dump(dump)
    with pytest.raises(InputError, match="timestamps.txt"):
        read_kinect_v2_dump(tmp_path)


def test_import_depth_cli_guesses_recording_formats(tmp_path):
    frames = sim_frames(512, 424, 2)
    dump = tmp_path / "dump"
    write_kinect_v2_dump(dump, frames, [100, 434])
    # no intrinsics in the dump: a new session cannot be created from it ...
    assert main(["import-depth", str(tmp_path / "s"), "--into", "background", str(dump)]) == 2
    # ... an existing one keeps its own
    Session.create(tmp_path / "s", {"cam0": CameraIntrinsics(512, 424, 365.0, 365.0, 255.5, 211.5)})
    assert main(["import-depth", str(tmp_path / "s"), "--into", "background", str(dump)]) == 0
    stream = Session.open(tmp_path / "s").background("cam0")
    np.testing.assert_allclose(stream.validate().t_device_s, [0.01, 0.0434])
    np.testing.assert_array_equal(stream.read_frame(1), frames[1])
    bag = tmp_path / "rs.bag"
    write_realsense_bag(bag, sim_frames(424, 240, 1), [1.0], [1e12])
    # a 424×240 recording does not fit the session's 512×424 cam0
    assert main(["import-depth", str(tmp_path / "s"), "--into", "board", str(bag)]) == 2
