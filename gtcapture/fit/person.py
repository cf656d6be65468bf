"""The person in a trial's two Kinect streams: background subtraction, floor removal and the
largest connected cluster of the fused world-frame cloud.

Each cam0 frame is paired with the cam1 frame nearest in host time (the device clock mapped to
the host's, without the arrival jitter); the pair's time is the cam0 frame's, and how far the
other camera's frame is from it travels with the pair (Kinect v2 have no sync: free-running
cameras can be up to half a frame period, 17 ms, apart).  The background is the session's
empty-room recording (``background/<cam>``) when there is one, else the farthest readings of
the trial itself (`calibration.background`).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from calibration.background import BackgroundModel, foreground_mask, stream_background
from fusion.clock_sync import fit_lower_envelope
from gtcapture.errors import FormatError, InputError
from gtcapture.fit.free_space import FreeSpaceView, free_space_view
from gtcapture.layout import DepthFrames, DepthStream, Trial

FLOOR_MARGIN_M = 0.02  # points below this world height are the floor (and its depth noise)
PERSON_MIN_HEIGHT_M = 1.0  # a cluster reaching this high above the floor is a standing person …
PERSON_MIN_SHARE = 0.25  # … when it has at least this share of the largest cluster's points …
PERSON_MIN_POINTS = 100  # … and at least this many (a few stray pixels reaching high are no one)
CUT_SHORT_S = 1.0  # a stream ending (or starting) this much before (after) another's is cut short


@dataclass(frozen=True)
class FramePairs:
    """Paired frames of the cameras: frames[cam] (N,) frame indices, t_host_s (N,) seconds (the
    first camera's host time, less its latency when pair_frames was given one), camera_offset_s
    {cam: (N,)} s each camera's frame time (likewise) less the pair's (0 for the first)."""

    cameras: tuple[str, ...]
    frames: dict[str, np.ndarray]
    t_host_s: np.ndarray
    camera_offset_s: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t_host_s)

    @property
    def camera_gap_s(self) -> dict[str, np.ndarray]:
        """{cam: (N,)} s |camera_offset_s|."""
        return {c: np.abs(o) for c, o in self.camera_offset_s.items()}

    @property
    def gap_s(self) -> np.ndarray:
        """(N,) s the largest |time(other) − time(first)| of each pair."""
        return np.max(np.abs(np.stack(list(self.camera_offset_s.values()))), axis=0)

    def take(self, index: np.ndarray) -> FramePairs:
        """The pairs `index` (M,) int, in that order."""
        return FramePairs(self.cameras, {c: f[index] for c, f in self.frames.items()}, self.t_host_s[index],
                          {c: o[index] for c, o in self.camera_offset_s.items()})


def steady_host_times(frames: DepthFrames) -> np.ndarray:
    """(N,) s each frame's host time without its arrival jitter: the device clock mapped to the
    host clock by the lower envelope of (t_device_s, t_host_s) (fusion.clock_sync, Moon et al.
    1999: a frame arrives no earlier than the least delay after it was taken), so the frames
    keep the device's regular spacing and the least delay (the 2 ms half-normal jitter of the
    simulated cameras, 1.6 ms on average, is no longer in the frame times)."""
    return fit_lower_envelope(frames.t_device_s, frames.t_host_s).host_s(frames.t_device_s)


def pair_frames(streams: dict[str, DepthStream], latency_s: dict[str, float] | None = None) -> FramePairs:
    """Pair every frame of the first camera (sorted names) with the nearest-in-time frame of
    each other camera, by their steady host times (`steady_host_times`).  latency_s {cam: s}:
    each camera's exposure-to-host latency, subtracted from those before pairing (exposure
    times on the host clock); None: host times.
    A stream that ends or begins more than CUT_SHORT_S before or after another is refused
    (InputError naming the camera and its frame)."""
    cams = tuple(sorted(streams))
    if not cams:
        raise InputError("no depth streams to pair")
    latency_s = latency_s or {}
    tables = {}
    for cam in cams:
        tables[cam] = streams[cam].frames()
        if len(tables[cam]) == 0:
            raise InputError(f"{cam}: the stream has no frames", source=str(streams[cam].path))
        tables[cam] = replace(tables[cam], t_host_s=steady_host_times(tables[cam]))
    exposure = {cam: tables[cam].t_host_s - latency_s.get(cam, 0.0) for cam in cams}
    end = max(exposure, key=lambda c: exposure[c][-1])
    begin = min(exposure, key=lambda c: exposure[c][0])
    for cam in cams:
        if exposure[cam][-1] < exposure[end][-1] - CUT_SHORT_S:
            raise InputError(f"{cam}'s stream is cut short: its last frame, {int(tables[cam].frame[-1])}, is "
                             f"{exposure[end][-1] - exposure[cam][-1]:.2f} s before {end}'s last, "
                             f"{int(tables[end].frame[-1])}", source=str(streams[cam].path))
        if exposure[cam][0] > exposure[begin][0] + CUT_SHORT_S:
            raise InputError(f"{cam}'s stream is cut short: its first frame, {int(tables[cam].frame[0])}, is "
                             f"{exposure[cam][0] - exposure[begin][0]:.2f} s after {begin}'s first, "
                             f"{int(tables[begin].frame[0])}", source=str(streams[cam].path))
    first = tables[cams[0]]
    t_s = exposure[cams[0]]
    frames = {cams[0]: first.frame}
    offsets = {cams[0]: np.zeros(len(first))}
    for cam in cams[1:]:
        frames[cam], offsets[cam] = tables[cam].nearest_to_host_time(t_s + latency_s.get(cam, 0.0))
    return FramePairs(cams, frames, t_s, offsets)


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
        # where the room is out of range (no background reading): free space when unseen now
        self._room_unseen = {c: self.backgrounds[c].depth_m == 0 for c in streams}
        self.T_world_cam = T_world_cam
        self.stride = stride
        self.voxel_m = voxel_m
        self.cluster_eps_m = cluster_eps_m
        # per camera, world-frame ray directions (h·w, 3) at the stride (z = 1 in the camera)
        self._rays_world = {cam: stream.intrinsics.pixel_rays()[::stride, ::stride].reshape(-1, 3)
                            @ T_world_cam[cam][:3, :3].T for cam, stream in streams.items()}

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

    def _camera(self, cam: str, depth_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) world-frame foreground points, metres, above the floor, of one camera's raw
        depth image (H, W) — the pixels in front of the background (`foreground_mask`'s test)
        at the stride, back-projected along precomputed rays —, the strided depth (h, w) m and
        its foreground mask (h, w) bool."""
        intr = self.streams[cam].intrinsics
        if depth_raw.shape != (intr.height, intr.width):
            raise InputError(f"{cam}: depth image is {depth_raw.shape[1]}×{depth_raw.shape[0]}, camera is "
                             f"{intr.width}×{intr.height}")
        z = depth_raw[::self.stride, ::self.stride].astype(np.float64) * intr.depth_scale_m
        mask = foreground_mask(z, self.backgrounds[cam])
        fg = np.flatnonzero(mask)
        pts = self._rays_world[cam][fg] * z.reshape(-1)[fg, None] + self.T_world_cam[cam][:3, 3]
        return pts[pts[:, 1] > FLOOR_MARGIN_M], z, mask

    def foreground(self, depth_raw: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Foreground points of every camera above the floor: points (N, 3) world metres and
        camera (N,) int8, the index of each point's camera in `self.streams` order."""
        return self.foreground_and_views(depth_raw, views=False)[:2]

    def foreground_and_views(self, depth_raw: dict[str, np.ndarray], *, views: bool = True
                             ) -> tuple[np.ndarray, np.ndarray, tuple[FreeSpaceView, ...]]:
        """`foreground`, and each camera's FreeSpaceView (gtcapture.fit.free_space) in
        `self.streams` order (empty tuple with views=False)."""
        parts, out = [], []
        for cam in self.streams:
            pts, z, mask = self._camera(cam, depth_raw[cam])
            parts.append(pts)
            if views:
                intr = self.streams[cam].intrinsics
                out.append(free_space_view(z, mask, intr.fx, intr.fy, intr.cx, intr.cy, self.stride,
                                           self.T_world_cam[cam], self._room_unseen[cam]))
        return (np.concatenate(parts), np.repeat(np.arange(len(parts), dtype=np.int8), [len(p) for p in parts]),
                tuple(out))

    def clusters(self, points_world: np.ndarray) -> list[np.ndarray]:
        """The connected clusters (DBSCAN on the voxel-downsampled cloud) of points (N, 3), each
        (M, 3), largest first; [] if none."""
        if len(points_world) == 0:
            return []
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world)).voxel_down_sample(self.voxel_m)
        labels = np.asarray(cloud.cluster_dbscan(eps=self.cluster_eps_m, min_points=4))
        pts = np.asarray(cloud.points)
        if np.all(labels < 0):
            return []
        sizes = np.bincount(labels[labels >= 0])
        return [pts[labels == k] for k in np.argsort(-sizes, kind="stable")]

    def largest_cluster(self, points_world: np.ndarray) -> np.ndarray:
        """(M, 3) the largest connected cluster (`clusters`) of points (N, 3); empty (0, 3) if none."""
        found = self.clusters(points_world)
        return found[0] if found else np.zeros((0, 3))

    def only_person(self, points_world: np.ndarray) -> np.ndarray:
        """The largest cluster of points (N, 3), the subject alone in view; InputError when
        another cluster is a standing person too (reaching PERSON_MIN_HEIGHT_M, with at least
        PERSON_MIN_POINTS points and PERSON_MIN_SHARE of the largest one's): the fit could not
        tell which is the subject."""
        found = self.clusters(points_world)
        people = [c for c in found if c[:, 1].max() >= PERSON_MIN_HEIGHT_M
                  and len(c) >= max(PERSON_MIN_POINTS, PERSON_MIN_SHARE * len(found[0]))]
        if len(people) > 1:
            where = ", ".join(f"{len(c)} points reaching {c[:, 1].max():.2f} m at x, z = "
                              f"({c[:, 0].mean():.2f}, {c[:, 2].mean():.2f}) m" for c in people)
            raise InputError(f"{len(people)} people in view ({where}); the fit needs the subject alone in view "
                             f"in the first frame")
        return found[0] if found else np.zeros((0, 3))

    def segment(self, depth_raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N, 3) world-frame person points, metres: foreground of every camera, above the
        floor, voxel-downsampled, the largest connected cluster.  Empty (0, 3) if none."""
        return self.largest_cluster(self.foreground(depth_raw)[0])

    def read(self, frames: dict[str, int]) -> dict[str, np.ndarray]:
        """The raw depth images (H, W) of the given frame index of each camera's stream."""
        return {cam: self.streams[cam].read_frame(int(frames[cam])) for cam in self.streams}

    def segment_frames(self, frames: dict[str, int]) -> np.ndarray:
        """`segment` of the given frame index of each camera's stream."""
        return self.segment(self.read(frames))


class ForegroundFrames:
    """The foreground points of a trial's frame pairs, read on demand with a read-ahead of
    `ahead` pairs on `workers` threads (PNG decoding and back-projection release the GIL); with
    workers=0 each pair is read when asked for, on the caller's thread (a process that has one
    core to itself, as each of the batch's workers on a machine it fills).

    frames[i] → (points (N, 3) world m, camera (N,) int8 index into segmenter.streams' order),
    and with free_space=True a third element: each camera's FreeSpaceView (same order);
    the points (and the view: None) of a camera whose paired frame is more than max_gap_s from
    the first camera's are left out (it dropped frames: the fit goes on with the others).  A
    frame flagged in damaged (F,) bool, or whose PNG does not decode (then flagged), has no
    points and no views.
    """

    def __init__(self, segmenter: PersonSegmenter, pairs: FramePairs, *, ahead: int = 6, workers: int = 2,
                 max_gap_s: float = 0.020, damaged: np.ndarray | None = None, free_space: bool = False):
        self.segmenter, self.pairs, self.ahead, self.max_gap_s = segmenter, pairs, ahead, max_gap_s
        self.damaged = np.zeros(len(pairs), bool) if damaged is None else damaged
        self.free_space = free_space
        if workers < 0:
            raise ValueError(f"workers must be ≥ 0, got {workers}")
        self._pool = ThreadPoolExecutor(max_workers=workers) if workers else None
        self._futures: dict[int, Future] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def _load(self, i: int) -> tuple:
        cams = self.pairs.cameras
        nothing = (np.zeros((0, 3)), np.zeros(0, np.int8)) + (((None,) * len(cams),) if self.free_space else ())
        if self.damaged[i]:
            return nothing
        try:
            points, camera, views = self.segmenter.foreground_and_views(
                self.segmenter.read({c: self.pairs.frames[c][i] for c in cams}), views=self.free_space)
        except FormatError:  # complete on disk but not decodable
            self.damaged[i] = True
            return nothing
        # a camera whose nearest frame is over 0.6 frame periods away (30 Hz: cameras out of step
        # are at most half a period apart, + 2 ms jitter) dropped this one: its
        # points show another moment, so they are left out
        stale = [k for k, c in enumerate(self.segmenter.streams) if self.pairs.camera_gap_s[c][i] > self.max_gap_s]
        keep = ~np.isin(camera, stale)
        if not self.free_space:
            return points[keep], camera[keep]
        return points[keep], camera[keep], tuple(None if k in stale else v for k, v in enumerate(views))

    def __getitem__(self, i: int) -> tuple:
        if not 0 <= i < len(self):
            raise IndexError(i)
        if self._pool is None:  # read now, kept like a read-ahead's (the tracker asks for a frame again)
            if i not in self._futures:
                self._futures[i] = Future()
                self._futures[i].set_result(self._load(i))
        else:
            for k in range(i, min(i + self.ahead + 1, len(self))):
                if k not in self._futures:
                    self._futures[k] = self._pool.submit(self._load, k)
        for k in [k for k in self._futures if k < i]:
            del self._futures[k]
        return self._futures[i].result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
