"""A camera's own recording of timed depth frames, opened for import into a layout DepthStream.

The readers of the cameras' recording formats (gtcapture.k4a_recording, gtcapture.realsense_bag,
gtcapture.kinect_v2_dump) each return a DepthRecording: the intrinsics from the recording's
own calibration, the device and host time of every frame, and a function that decodes the
frames in order (recordings are read sequentially; a long one never has to fit in memory).
The timestamps are checked when the recording is opened, the frames when they are decoded, so a
bad file fails with its name and the frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import FormatError
from gtcapture.layout import DepthStream


@dataclass(frozen=True)
class DepthRecording:
    """One depth stream of a recording.

    path : the recording (file or directory).  source_format : the reader's name.
    intrinsics : the depth camera's model from the recording's calibration (None when the
        recording carries none).
    t_device_s, t_host_s : (N,) float64 seconds, strictly increasing, on the device's clock and on
        the recording host's clock.  host_clock : where t_host_s comes from (e.g. "time of arrival").
    frames : a fresh iterator over the N frames, each (H, W) uint16 millimetres; raises
        FormatError naming the file and the frame for a frame that cannot be decoded.
    """

    path: Path
    source_format: str
    intrinsics: CameraIntrinsics | None
    t_device_s: np.ndarray
    t_host_s: np.ndarray
    host_clock: str
    frames: Callable[[], Iterator[np.ndarray]]

    def __len__(self) -> int:
        return len(self.t_device_s)


def check_times(path: Path, t_device_s: np.ndarray, t_host_s: np.ndarray) -> None:
    """Raise FormatError naming the first frame whose device or host time does not increase."""
    for name, t in (("device", t_device_s), ("host", t_host_s)):
        bad = np.flatnonzero(~np.isfinite(t))
        if len(bad):
            raise FormatError(f"frame {int(bad[0])}: {name} timestamp is not finite", source=str(path))
        back = np.flatnonzero(np.diff(t) <= 0)
        if len(back):
            i = int(back[0]) + 1
            raise FormatError(f"frame {i}: {name} timestamp {t[i]!r} s does not follow frame {i - 1}'s "
                              f"{t[i - 1]!r} s (expected strictly increasing)", source=str(path))


def import_recording(recording: DepthRecording, stream: DepthStream) -> int:
    """Write every frame of `recording` into `stream` (frames 0…N−1 with the recording's device and
    host times) and close it; returns the number of frames."""
    n = 0
    for i, depth_mm in enumerate(recording.frames()):
        if i >= len(recording):
            raise FormatError(f"more frames than the {len(recording)} timestamps read", source=str(recording.path))
        stream.write_frame(i, depth_mm, recording.t_device_s[i], recording.t_host_s[i])
        n += 1
    if n != len(recording):
        raise FormatError(f"{n} frames decoded for {len(recording)} timestamps", source=str(recording.path))
    stream.close()
    return n
