"""The person in a trial's two Kinect streams: background subtraction, floor removal and the
largest connected cluster of the fused world-frame cloud.

Each cam0 frame is paired with the cam1 frame nearest in host time; the pair's time is the cam0
frame's host time.  The background is the session's empty-room recording (``background/<cam>``)
when there is one, else the farthest readings of the trial itself (`calibration.background`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from calibration.background import BackgroundModel, foreground_mask, stream_background
from gtcapture.camera import depth_to_points
from gtcapture.errors import InputError
from gtcapture.frames import apply_transform
from gtcapture.layout import DepthStream, Trial

FLOOR_MARGIN_M = 0.02  # points below this world height are the floor (and its depth noise)


@dataclass(frozen=True)
class FramePairs:
    """Paired frames of two cameras: frames[cam] (N,) frame indices, t_host_s (N,) seconds
    (the first camera's host time), gap_s (N,) |t_host(second) − t_host(first)|."""

    cameras: tuple[str, ...]
    frames: dict[str, np.ndarray]
    t_host_s: np.ndarray
    gap_s: np.ndarray

    def __len__(self) -> int:
        return len(self.t_host_s)


def pair_frames(streams: dict[str, DepthStream]) -> FramePairs:
    """Pair every frame of the first camera (sorted names) with the nearest-in-host-time frame
    of each other camera."""
    cams = tuple(sorted(streams))
    if not cams:
        raise InputError("no depth streams to pair")
    first = streams[cams[0]].frames()
    if len(first) == 0:
        raise InputError("the stream has no frames", source=str(streams[cams[0]].path))
    frames = {cams[0]: first.frame}
    gap = np.zeros(len(first))
    for cam in cams[1:]:
        other = streams[cam].frames()
        if len(other) == 0:
            raise InputError("the stream has no frames", source=str(streams[cam].path))
        frames[cam], gap_cam = other.nearest_to_host_time(first.t_host_s)
        gap = np.maximum(gap, gap_cam)
    return FramePairs(cams, frames, first.t_host_s.copy(), gap)


class PersonSegmenter:
    """Person points in the world frame from one depth frame per camera.

    streams {cam: DepthStream} (intrinsics set), backgrounds {cam: BackgroundModel},
    T_world_cam {cam: (4, 4)} metres; stride: pixel stride of the back-projection;
    voxel_m: voxel size of the downsampled cloud; cluster_eps_m: neighbour distance of the
    connected-component clustering (DBSCAN on the voxel grid).
    """

    def __init__(self, streams: dict[str, DepthStream], backgrounds: dict[str, BackgroundModel],
                 T_world_cam: dict[str, np.ndarray], *, stride: int = 2, voxel_m: float = 0.015,
                 cluster_eps_m: float = 0.05):
        missing = [c for c in streams if c not in T_world_cam or c not in backgrounds]
        if missing:
            raise InputError(f"cameras {missing} lack a calibration or a background model")
        self.streams = streams
        self.backgrounds = {c: backgrounds[c].strided(stride) for c in streams}
        self.T_world_cam = T_world_cam
        self.stride = stride
        self.voxel_m = voxel_m
        self.cluster_eps_m = cluster_eps_m

    @classmethod
    def for_trial(cls, trial: Trial, **kwargs) -> PersonSegmenter:
        """Streams, calibration and background models of a trial's session (empty-room
        recording if the session has one, else the trial's farthest readings)."""
        session = trial.session
        T_world_cam = session.read_calibration()
        streams, backgrounds = {}, {}
        for cam in session.camera_names:
            streams[cam] = trial.kinect(cam)
            empty = session.background(cam)
            if empty.frames_path.is_file() and len(empty.frames()):
                backgrounds[cam] = stream_background(empty, "empty-room")
            else:
                backgrounds[cam] = stream_background(streams[cam], "temporal-far")
        return cls(streams, backgrounds, T_world_cam, **kwargs)

    def camera_points(self, cam: str, depth_raw: np.ndarray) -> np.ndarray:
        """(N, 3) world-frame foreground points, metres, of one camera's raw depth image (H, W)."""
        intr = self.streams[cam].intrinsics
        bg = self.backgrounds[cam]
        points_cam, index = depth_to_points(depth_raw, intr, stride=self.stride)
        depth_m = np.zeros(bg.depth_m.size)
        depth_m[index] = points_cam[:, 2]
        fg = foreground_mask(depth_m.reshape(bg.depth_m.shape), bg).reshape(-1)[index]
        return apply_transform(self.T_world_cam[cam], points_cam[fg])

    def segment(self, depth_raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N, 3) world-frame person points, metres: foreground of every camera, above the
        floor, voxel-downsampled, the largest connected cluster.  Empty (0, 3) if none."""
        pts = np.concatenate([self.camera_points(cam, depth_raw[cam]) for cam in self.streams])
        pts = pts[pts[:, 1] > FLOOR_MARGIN_M]
        if len(pts) == 0:
            return pts
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(self.voxel_m)
        labels = np.asarray(cloud.cluster_dbscan(eps=self.cluster_eps_m, min_points=4))
        pts = np.asarray(cloud.points)
        if np.all(labels < 0):
            return np.zeros((0, 3))
        largest = np.bincount(labels[labels >= 0]).argmax()
        return pts[labels == largest]

    def segment_frames(self, frames: dict[str, int]) -> np.ndarray:
        """`segment` of the given frame index of each camera's stream."""
        return self.segment({cam: self.streams[cam].read_frame(int(frames[cam])) for cam in self.streams})
