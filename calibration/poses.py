"""From per-frame board detections to board *poses* seen by two cameras at the same time.

The two Kinects are not synchronised: each frame carries its own host timestamp (frames.csv).
A pose is usable only while the board stands still in both streams, so each stream is first cut
into static runs (consecutive detections whose plane and centre agree with the run), and two
runs are paired over the intersection of their host-time intervals, shrunk by a margin that
covers timestamp jitter.  A frame taken while the board moved in the other camera's view can
never enter a pair: it is outside that camera's static run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibration.board import BoardDetection
from calibration.planes import Plane, robust_plane


@dataclass(frozen=True)
class StreamDetections:
    """One camera's detections over a recording.

    camera : name.  frame (N,) int64 and t_host_s (N,) float64 of the frames with a detection,
    detections : N BoardDetection.  n_frames : frames read.  rejected : reason → count.
    """

    camera: str
    frame: np.ndarray
    t_host_s: np.ndarray
    detections: list[BoardDetection]
    n_frames: int
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class StaticGates:
    """A run is static while every frame stays within these of the run's median so far:
    normal angle (deg), plane offset (m), inlier centroid (m).  The plane is the sharp test
    (its frame-to-frame noise is ≈ 0.03° and ≈ 0.5 mm, up to 0.1° and 1–2 mm where two Kinect v2
    light the board); the centroid, which moves by
    centimetres as the eroded outline and the hands change, only catches a board slid in its
    own plane.  A gap in detections longer than
    max_gap_s ends a run, and so do more than max_outliers deviating frames in a row (two
    Kinect v2 lighting the board add frame-to-frame noise, gtcapture.sim.sensor_effects); runs
    shorter than min_frames are dropped."""

    max_angle_deg: float = 0.15
    max_offset_m: float = 0.003
    max_center_m: float = 0.05
    max_gap_s: float = 0.12
    min_frames: int = 5
    max_outliers: int = 1


@dataclass(frozen=True)
class BoardPose:
    """One static board pose seen by two cameras a and b over a common host-time window.

    window_s : (2,) host seconds.  plane_a, plane_b : fitted on the pooled inliers of the
    window's frames; center_a, center_b : (3,) m median outline centres; points_a, points_b :
    (M, 3) float64 pooled inlier subsets; frames_a, frames_b : frame indices used.
    """

    window_s: np.ndarray
    plane_a: Plane
    plane_b: Plane
    center_a: np.ndarray
    center_b: np.ndarray
    points_a: np.ndarray
    points_b: np.ndarray
    frames_a: np.ndarray
    frames_b: np.ndarray


@dataclass(frozen=True)
class _Reference:
    """The robust reference of a run: normal (3,) unit, offset m, centroid (3,) m."""

    normal: np.ndarray
    offset_m: float
    centroid_cam: np.ndarray

    @classmethod
    def of(cls, dets: list[BoardDetection]) -> "_Reference":
        """Median offset and centroid and the normalised median normal of the detections."""
        normal = np.median(np.stack([d.plane.normal for d in dets]), axis=0)
        return cls(normal / np.linalg.norm(normal), float(np.median([d.plane.offset_m for d in dets])),
                   np.median(np.stack([d.centroid_cam for d in dets]), axis=0))


def _deviation(det: BoardDetection, ref: _Reference) -> tuple[float, float, float]:
    angle = np.degrees(np.arccos(np.clip(det.plane.normal @ ref.normal, -1.0, 1.0)))
    return angle, abs(det.plane.offset_m - ref.offset_m), float(np.linalg.norm(det.centroid_cam - ref.centroid_cam))


def _within(dev: tuple[float, float, float], gates: StaticGates, scale: float = 1.0) -> bool:
    return dev[0] <= scale * gates.max_angle_deg and dev[1] <= scale * gates.max_offset_m and dev[2] <= scale * gates.max_center_m


def static_runs(stream: StreamDetections, gates: StaticGates = StaticGates()) -> list[np.ndarray]:
    """Index arrays (into stream.detections) of the static runs, in time order.

    Greedy: a run grows while frames agree with the run's median plane and centroid so far (a
    single noisy frame, the first included, cannot end or skew it); one frame that deviates is
    skipped, a second in a row ends the run.  Then frames at either end that deviate from the
    whole run's median by more than half the gates are trimmed (the board slowing down or
    starting to move).
    """
    dets, t = stream.detections, stream.t_host_s
    runs, i, n = [], 0, len(dets)
    while i < n:
        members, j, missed = [i], i + 1, 0
        while j < n and t[j] - t[members[-1]] <= gates.max_gap_s:
            if _within(_deviation(dets[j], _Reference.of([dets[k] for k in members])), gates):
                members.append(j)
                missed = 0
            else:
                missed += 1
                if missed > gates.max_outliers:
                    break
            j += 1
        idx = np.array(members)
        ref = _Reference.of([dets[k] for k in idx])
        keep = np.array([_within(_deviation(dets[k], ref), gates, 0.5) for k in idx])
        if keep.any():
            first, last = np.argmax(keep), len(keep) - 1 - np.argmax(keep[::-1])
            idx = idx[first:last + 1]
            if len(idx) >= gates.min_frames:
                runs.append(idx)
        i = members[-1] + 1
    return runs


def pair_poses(a: StreamDetections, b: StreamDetections, *, gates: StaticGates = StaticGates(),
               margin_s: float = 0.1, min_overlap_s: float = 0.2, max_points: int = 3000,
               seed: int = 0) -> list[BoardPose]:
    """Static board poses seen by both cameras, each over the overlap of a static run of `a`
    and one of `b` (host time, shrunk by `margin_s` at both ends)."""
    runs_a, runs_b = static_runs(a, gates), static_runs(b, gates)
    rng = np.random.default_rng(seed)
    poses = []
    for ra in runs_a:
        ta0, ta1 = a.t_host_s[ra[0]], a.t_host_s[ra[-1]]
        best = None
        for rb in runs_b:
            lo = max(ta0, b.t_host_s[rb[0]]) + margin_s
            hi = min(ta1, b.t_host_s[rb[-1]]) - margin_s
            if hi - lo >= min_overlap_s and (best is None or hi - lo > best[2] - best[1]):
                best = (rb, lo, hi)
        if best is None:
            continue
        rb, lo, hi = best
        ia = ra[(a.t_host_s[ra] >= lo) & (a.t_host_s[ra] <= hi)]
        ib = rb[(b.t_host_s[rb] >= lo) & (b.t_host_s[rb] <= hi)]
        if len(ia) < gates.min_frames or len(ib) < gates.min_frames:
            continue
        plane_a, center_a, pts_a = _pooled(a, ia, max_points, rng)
        plane_b, center_b, pts_b = _pooled(b, ib, max_points, rng)
        poses.append(BoardPose(np.array([lo, hi]), plane_a, plane_b, center_a, center_b, pts_a, pts_b,
                               a.frame[ia], b.frame[ib]))
    return poses


def _pooled(stream: StreamDetections, idx: np.ndarray, max_points: int,
            rng: np.random.Generator) -> tuple[Plane, np.ndarray, np.ndarray]:
    """Plane of the pooled inliers of several frames, the median outline centre, a point subset."""
    dets = [stream.detections[k] for k in idx]
    points = np.concatenate([d.points_cam for d in dets]).astype(np.float64)
    plane, _ = robust_plane(points, dets[len(dets) // 2].plane)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    center = np.median(np.stack([d.center_cam for d in dets]), axis=0)
    center = center - plane.distance_m(center[None])[0] * plane.normal
    return plane, center, points
