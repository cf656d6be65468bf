"""Intel RealSense recordings (.bag, ROS1 bag v2.0 as the RealSense SDK records them), read with
the `rosbags` library (no SDK needed; install with the `recordings` extra).

Topics, from librealsense's ROS writer (src/media/ros/ros_writer.cpp, ros_file_format.h):
- ``/device_<d>/sensor_<s>/Depth_<i>/image/data`` — sensor_msgs/Image, encoding mono16 (Z16),
  header.stamp = the frame's device timestamp;
- ``…/Depth_<i>/image/metadata`` — diagnostic_msgs/KeyValue pairs written at the frame's bag time;
  "system_time" is the host's system clock when the frame arrived, in milliseconds;
- ``…/Depth_<i>/info/camera_info`` — sensor_msgs/CameraInfo: K, D, width, height;
- ``/device_<d>/sensor_<s>/option/Depth Units/value`` — std_msgs/Float32, metres per raw unit
  (the D400 default is 0.001: raw values are millimetres).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_formats import metres_to_mm
from gtcapture.depth_recording import DepthRecording, check_times
from gtcapture.errors import FormatError, InputError

_DEPTH_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/Depth_(\d+)/image/data$")
DEFAULT_DEPTH_UNITS_M = 0.001


def _rosbags():
    try:
        from rosbags.rosbag1 import Reader, ReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("reading RealSense .bag files needs the rosbags package: "
                         "pip install 'gtcapture[recordings]' (or pip install rosbags)") from None
    return Reader, ReaderError, get_typestore(Stores.ROS1_NOETIC)


def _image_to_mm(msg, depth_units_m: float, where: str, source: str) -> np.ndarray:
    if msg.encoding not in ("mono16", "16UC1"):
        raise FormatError(f"{where}: image encoding {msg.encoding!r}, expected mono16 (Z16 depth)", source=source)
    expected = msg.height * msg.step
    if msg.step < msg.width * 2 or len(msg.data) != expected:
        raise FormatError(f"{where}: {len(msg.data)} bytes of image data, expected {expected} "
                          f"({msg.width}×{msg.height}, step {msg.step})", source=source)
    rows = np.frombuffer(msg.data, dtype=">u2" if msg.is_bigendian else "<u2",
                         count=msg.height * msg.step // 2).reshape(msg.height, msg.step // 2)
    raw = rows[:, :msg.width].astype(np.uint16)
    if depth_units_m == 0.001:
        return raw
    return metres_to_mm(np.where(raw > 0, raw * depth_units_m, 0.0))


def read_realsense_bag(path: str | Path) -> DepthRecording:
    """Open the (first) depth stream of a RealSense .bag (see the module docstring).

    t_device_s: the images' header stamps.  t_host_s: the frame metadata's "system_time" (host
    arrival, Unix seconds) where present for every frame, else the bag's message times.
    intrinsics: the stream's camera_info (Brown–Conrady coefficients as OpenCV's k1, k2, p1, p2, k3).
    Raises FormatError naming the file (and the frame) for a bag without a depth stream,
    a truncated bag or a frame that is not Z16 of the stream's size.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("missing recording", source=str(path))
    Reader, ReaderError, typestore = _rosbags()
    source = str(path)
    try:
        with Reader(path) as reader:
            depth = sorted((c for c in reader.connections if _DEPTH_TOPIC.match(c.topic)), key=lambda c: c.topic)
            if not depth:
                raise FormatError(f"no depth stream (no /device_N/sensor_N/Depth_N/image/data topic; topics: "
                                  f"{sorted({c.topic for c in reader.connections})})", source=source)
            image_conn = depth[0]
            d, s, i = _DEPTH_TOPIC.match(image_conn.topic).groups()
            stream_root = f"/device_{d}/sensor_{s}/Depth_{i}"
            by_topic = {c.topic: c for c in reader.connections}
            info_conn = by_topic.get(f"{stream_root}/info/camera_info")
            units_conn = by_topic.get(f"/device_{d}/sensor_{s}/option/Depth Units/value")
            meta_conn = by_topic.get(f"{stream_root}/image/metadata")
            if info_conn is None:
                raise FormatError(f"no {stream_root}/info/camera_info: the depth intrinsics are missing", source=source)
            info = None
            depth_units_m = DEFAULT_DEPTH_UNITS_M
            system_time_ms: dict[int, float] = {}
            t_device, t_bag_ns = [], []
            for conn, t_ns, raw in reader.messages(connections=[c for c in (info_conn, units_conn, meta_conn,
                                                                             image_conn) if c is not None]):
                if conn is info_conn and info is None:
                    info = typestore.deserialize_ros1(raw, conn.msgtype)
                elif conn is units_conn:
                    depth_units_m = float(typestore.deserialize_ros1(raw, conn.msgtype).data)
                elif conn is meta_conn:
                    kv = typestore.deserialize_ros1(raw, conn.msgtype)
                    if kv.key == "system_time":
                        try:
                            system_time_ms[t_ns] = float(kv.value)
                        except ValueError:
                            raise FormatError(f"metadata at bag time {t_ns} ns: system_time {kv.value!r} is not a "
                                              f"number of milliseconds", source=source) from None
                elif conn is image_conn:
                    stamp = typestore.deserialize_ros1(raw, conn.msgtype).header.stamp
                    t_device.append(stamp.sec + stamp.nanosec * 1e-9)
                    t_bag_ns.append(t_ns)
    except ReaderError as e:
        raise FormatError(f"not a readable ROS1 bag ({e}); truncated or not recorded by the RealSense SDK?",
                          source=source) from None
    if not t_device:
        raise FormatError(f"{image_conn.topic} has no frames", source=source)
    if info is None:
        raise FormatError(f"{info_conn.topic} has no message: the depth intrinsics are missing", source=source)
    if len(info.K) != 9 or info.K[0] <= 0 or info.K[4] <= 0:
        raise FormatError(f"camera_info K must be a 3×3 matrix with positive focal lengths, got {list(info.K)}",
                          source=source)
    distortion = tuple(float(v) for v in info.D[:5]) + (0.0,) * max(0, 5 - len(info.D))
    intrinsics = CameraIntrinsics(width=int(info.width), height=int(info.height), fx=float(info.K[0]),
                                  fy=float(info.K[4]), cx=float(info.K[2]), cy=float(info.K[5]),
                                  distortion=distortion, depth_scale_m=0.001, model="realsense")
    t_device_s = np.array(t_device)
    if all(t in system_time_ms for t in t_bag_ns):
        t_host_s = np.array([system_time_ms[t] for t in t_bag_ns]) / 1000.0
        host_clock = "host arrival (frame metadata system_time)"
    else:
        t_host_s = np.array(t_bag_ns, dtype=np.float64) / 1e9
        host_clock = "bag message time (no system_time metadata)"
    check_times(path, t_device_s, t_host_s)
    n_frames = len(t_device_s)

    def frames():
        with Reader(path) as reader:
            conn = next(c for c in reader.connections if c.topic == image_conn.topic)
            for k, (_, _, raw) in enumerate(reader.messages(connections=[conn])):
                where = f"depth frame {k}"
                msg = typestore.deserialize_ros1(raw, conn.msgtype)
                if (msg.width, msg.height) != (intrinsics.width, intrinsics.height):
                    raise FormatError(f"{where} is {msg.width}×{msg.height}, camera_info says "
                                      f"{intrinsics.width}×{intrinsics.height}", source=source)
                yield _image_to_mm(msg, depth_units_m, where, source)
                if k + 1 == n_frames:
                    return

    return DepthRecording(path, "realsense-bag", intrinsics, t_device_s, t_host_s, host_clock, frames)
