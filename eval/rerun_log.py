"""Write a trial's rerun recording (trial.rrd): what an analyst opens to look at one trial.

Entity tree, in the world frame (+y up), all on one timeline `trial_time` (duration since the
first ground-truth frame; static things carry no time):

  world                             ViewCoordinates, AnnotationContext (joint names, bones, labels)
  world/<skeleton>/joints           Points3D keypoints (class + keypoint ids: hover names a joint)
  world/<skeleton>/bones            LineStrips3D, one strip per bone
                                    skeletons: ground_truth, garment (bones coloured by their error), truth
  world/body                        Capsules3D, the fitted body (hidden in the default blueprint)
  world/imus/mounting, .../estimated  Arrows3D: each IMU's axes (x red, y green, z blue) as mounted
                                    at the T-pose, and as recovered over time (Eq. 3 with the
                                    ground truth's joint angles) — the displacement of Fig. 11
  world/<cam>                       Transform3D T_world_cam
  world/<cam>/points                Points3D, camera frame, one fixed colour per camera
  world/<cam>/image                 Pinhole + EncodedDepthImage (16-bit PNG, millimetres); the
                                    Pinhole sits on this child so the points above stay 3D
  errors/<group>/<joint>            Scalars, Euler-norm error, degrees
  <any other series>                Scalars (fit confidence, displacement, IR distances)
  docs/<name>                       TextDocument (markdown): the report, the colour legend

Time-varying data goes in whole columns (`send_columns`), never through per-frame log calls;
the only timeline is `trial_time` (columns carry no log_time).  The file is written under a
temporary name and renamed (gtcapture.atomic).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib import colormaps
from scipy.spatial.transform import Rotation

from gtcapture import atomic
from gtcapture.camera import CameraIntrinsics

TIMELINE = "trial_time"
APPLICATION_ID = "gtcapture"  # every trial recording: the viewer shows them side by side
SESSION_APPLICATION_ID = "gtcapture-session"  # its own blueprint (Table III)

GT_COLOR = (60, 200, 90)
TRUTH_COLOR = (100, 100, 100)  # dark grey, drawn thin
UNTRACKED_BONE_COLOR = (190, 190, 190)
CAMERA_COLOR_NAMES = {(0, 170, 200): "teal", (240, 90, 160): "pink", (150, 150, 60): "olive", (120, 90, 60): "brown"}
CAMERA_COLORS = tuple(CAMERA_COLOR_NAMES)  # camera k of the session gets colour k
AXIS_COLORS = np.array([(230, 40, 40), (40, 200, 40), (50, 90, 255)], dtype=np.uint8)
ERROR_COLORMAP = "plasma"  # its first 85 %: dark blue at 0°, orange at the top of the range (visible on
ERROR_COLORMAP_SPAN = 0.85  # the viewer's light and dark backgrounds, and unlike the green ground truth)
ERROR_RANGE_DEG = (0.0, 45.0)
IMU_AXIS_M = 0.06


def bone_strips(positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(..., J, 3) joint positions and (J,) parent indices → (..., B, 2, 3) bone segments,
    one per joint with a parent (bone b ends at joint np.flatnonzero(parents >= 0)[b])."""
    child = np.flatnonzero(parents >= 0)
    return np.stack([positions[..., parents[child], :], positions[..., child, :]], axis=-2)


def error_colors(errors_deg: np.ndarray, range_deg: tuple[float, float] = ERROR_RANGE_DEG) -> np.ndarray:
    """(...) errors, degrees → (..., 3) uint8 RGB: ERROR_COLORMAP over [0, ERROR_COLORMAP_SPAN] for
    range_deg (clipped); NaN → UNTRACKED_BONE_COLOR."""
    lo, hi = range_deg
    x = np.clip((np.asarray(errors_deg, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    rgb = np.round(np.asarray(colormaps[ERROR_COLORMAP](ERROR_COLORMAP_SPAN * np.nan_to_num(x)))[..., :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(errors_deg)] = UNTRACKED_BONE_COLOR
    return rgb


def bone_errors_deg(errors_deg: np.ndarray, parents: np.ndarray, joint_names: Sequence[str],
                    error_segments: Sequence[str]) -> np.ndarray:
    """Per-bone error (F, B) degrees from per-joint errors (F, K).

    A bone runs from a joint to its child and belongs to the parent joint's segment; the error
    of joint k (its child segment error_segments[k]) is the error of that segment's bones.
    Bones of segments with no error (pelvis, spine links, clavicles, hands, toes) get NaN.
    """
    seg_error = {name: k for k, name in enumerate(error_segments)}
    child = np.flatnonzero(parents >= 0)
    out = np.full((errors_deg.shape[0], len(child)), np.nan)
    for b, c in enumerate(child):
        k = seg_error.get(joint_names[parents[c]])
        if k is not None:
            out[:, b] = errors_deg[:, k]
    return out


@dataclass(frozen=True)
class SkeletonTrack:
    """One skeleton over the recording's frames.

    name : entity name under world/.  label : what the viewer shows for it.
    positions_m : (F, J, 3) world metres; a frame with any NaN is not drawn.
    bone_colors : (F, B, 3) uint8 per-bone colours, or None for `color` throughout.
    """

    name: str
    label: str
    positions_m: np.ndarray
    color: tuple[int, int, int]
    radius_m: float
    bone_colors: np.ndarray | None = None


@dataclass(frozen=True)
class CameraTrack:
    """One depth camera: its pose, its point cloud and its depth image over time.

    T_world_cam : (4, 4).  t_s : (C,) s, trial clock.  points_cam : C arrays (N_c, 3) metres,
    camera frame.  depth_png : C 16-bit PNG images (raw depth units of `image_intrinsics`).
    image_intrinsics : the camera model of those images (decimated images have their own).
    """

    T_world_cam: np.ndarray
    t_s: np.ndarray
    points_cam: Sequence[np.ndarray]
    depth_png: Sequence[bytes]
    image_intrinsics: CameraIntrinsics
    color: tuple[int, int, int]


@dataclass(frozen=True)
class ImuTrack:
    """The garment's IMUs on the ground-truth body, on the recording's frames.

    positions_m : (F, I, 3) world.  R_world_mount, R_world_est : (F, I, 3, 3) the sensor axes
    as mounted at the T-pose and as recovered at each frame (NaN where unknown).
    """

    positions_m: np.ndarray
    R_world_mount: np.ndarray
    R_world_est: np.ndarray


@dataclass(frozen=True)
class CapsuleTrack:
    """The fitted body: P capsules from a (F, P, 3) to b (F, P, 3) world metres, radius (P,) m."""

    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: np.ndarray


@dataclass(frozen=True)
class Series:
    """One scalar series: entity path, legend name, t_s (N,) s trial clock, values (N,), colour."""

    path: str
    name: str
    t_s: np.ndarray
    values: np.ndarray
    color: tuple[int, int, int] | None = None
    width: float = 1.5


@dataclass
class TrialRecording:
    """Everything a trial's recording holds; `t_s` (F,) s are the skeleton frames' trial-clock
    times and t0_s is the timeline's origin (shown as 0)."""

    t_s: np.ndarray
    joint_names: Sequence[str]
    parents: np.ndarray
    skeletons: list[SkeletonTrack]
    cameras: dict[str, CameraTrack] = field(default_factory=dict)
    imus: ImuTrack | None = None
    body: CapsuleTrack | None = None
    series: list[Series] = field(default_factory=list)
    documents: dict[str, str] = field(default_factory=dict)
    recording_id: str | None = None

    @property
    def t0_s(self) -> float:
        return float(self.t_s[0])


SKELETON_CLASSES = {"ground_truth": 1, "garment": 2, "truth": 3}


def annotation_context(rec_data: TrialRecording) -> rr.AnnotationContext:
    """One class per skeleton (its label and colour), each with the joint names as keypoints
    and the bones as keypoint connections."""
    keypoints = [rr.AnnotationInfo(id=j, label=name) for j, name in enumerate(rec_data.joint_names)]
    bones = [(int(p), j) for j, p in enumerate(rec_data.parents) if p >= 0]
    return rr.AnnotationContext([
        rr.ClassDescription(info=rr.AnnotationInfo(id=SKELETON_CLASSES[s.name], label=s.label, color=s.color),
                            keypoint_annotations=keypoints, keypoint_connections=bones)
        for s in rec_data.skeletons])


def _time(t_s: np.ndarray, t0_s: float) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, dtype=np.float64) - t0_s)


def _log_skeleton(rec: rr.RecordingStream, times: rr.TimeColumn, sk: SkeletonTrack, parents: np.ndarray) -> None:
    J = sk.positions_m.shape[1]
    shown = np.all(np.isfinite(sk.positions_m), axis=(1, 2))
    strips = bone_strips(sk.positions_m[shown], parents)  # (F', B, 2, 3)
    B = strips.shape[1]
    base = f"world/{sk.name}"
    rec.log(f"{base}/joints", rr.Points3D.from_fields(class_ids=SKELETON_CLASSES[sk.name],
                                                       keypoint_ids=np.arange(J), radii=1.6 * sk.radius_m,
                                                       show_labels=False), static=True)
    rec.send_columns(f"{base}/joints", indexes=[times],
                     columns=rr.Points3D.columns(positions=sk.positions_m[shown].reshape(-1, 3)).partition(
                         np.where(shown, J, 0)))
    if sk.bone_colors is None:
        rec.log(f"{base}/bones", rr.LineStrips3D.from_fields(colors=sk.color, radii=sk.radius_m, labels=sk.label,
                                                            show_labels=False), static=True)
        columns = rr.LineStrips3D.columns(strips=strips.reshape(-1, 2, 3))
    else:
        rec.log(f"{base}/bones", rr.LineStrips3D.from_fields(radii=sk.radius_m, labels=sk.label, show_labels=False),
                static=True)
        columns = rr.LineStrips3D.columns(strips=strips.reshape(-1, 2, 3),
                                          colors=sk.bone_colors[shown].reshape(-1, 3))
    rec.send_columns(f"{base}/bones", indexes=[times], columns=columns.partition(np.where(shown, B, 0)))


def _log_camera(rec: rr.RecordingStream, cam: str, track: CameraTrack, t0_s: float) -> None:
    T = track.T_world_cam
    rec.log(f"world/{cam}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
    times = _time(track.t_s, t0_s)
    rec.log(f"world/{cam}/points", rr.Points3D.from_fields(colors=track.color, radii=0.006), static=True)
    lengths = [len(p) for p in track.points_cam]
    points = np.concatenate(track.points_cam).astype(np.float32) if sum(lengths) else np.zeros((0, 3), np.float32)
    rec.send_columns(f"world/{cam}/points", indexes=[times],
                     columns=rr.Points3D.columns(positions=points).partition(lengths))
    intr = track.image_intrinsics
    rec.log(f"world/{cam}/image", rr.Pinhole(image_from_camera=intr.K, resolution=[intr.width, intr.height],
                                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.25,
                                             color=track.color), static=True)
    rec.log(f"world/{cam}/image", rr.EncodedDepthImage.from_fields(media_type="image/png", meter=1.0 / intr.depth_scale_m,
                                                                    colormap="turbo"), static=True)
    rec.send_columns(f"world/{cam}/image", indexes=[times],
                     columns=rr.EncodedDepthImage.columns(blob=list(track.depth_png)))


def _axes_arrows(positions_m: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU axes as arrows: origins and vectors (F, I·3, 3), valid (F, I·3) finite ones."""
    F, I, _ = positions_m.shape
    vectors = IMU_AXIS_M * np.swapaxes(R, -1, -2).reshape(F, I * 3, 3)  # rows of Rᵀ = columns of R
    origins = np.repeat(positions_m, 3, axis=1)
    ok = np.all(np.isfinite(vectors), axis=-1) & np.all(np.isfinite(origins), axis=-1)
    return origins, vectors, ok


def _log_imus(rec: rr.RecordingStream, times: rr.TimeColumn, imus: ImuTrack) -> None:
    for name, R, radius in (("mounting", imus.R_world_mount, 0.002), ("estimated", imus.R_world_est, 0.004)):
        origins, vectors, ok = _axes_arrows(imus.positions_m, R)
        colors = np.broadcast_to(np.tile(AXIS_COLORS, (vectors.shape[1] // 3, 1)), vectors.shape)
        if name == "mounting":
            colors = (0.5 * colors + 110).astype(np.uint8)  # the reference: paler and thinner
        rec.log(f"world/imus/{name}", rr.Arrows3D.from_fields(radii=radius), static=True)
        rec.send_columns(f"world/imus/{name}", indexes=[times], columns=rr.Arrows3D.columns(
            origins=origins[ok], vectors=vectors[ok], colors=colors[ok]).partition(ok.sum(axis=1)))


def _capsule_quaternions(direction: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions → (N, 4) xyzw rotations taking +z onto them (capsule axes)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, direction)
    s = np.linalg.norm(axis, axis=-1)
    angle = np.arctan2(s, direction @ z)
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], [1.0, 0.0, 0.0])
    return Rotation.from_rotvec(axis * angle[:, None]).as_quat()


def _log_body(rec: rr.RecordingStream, times: rr.TimeColumn, body: CapsuleTrack) -> None:
    F, P, _ = body.a_m.shape
    axis = (body.b_m - body.a_m).reshape(-1, 3)
    length = np.linalg.norm(axis, axis=-1)
    shown = np.all(np.isfinite(body.a_m) & np.isfinite(body.b_m), axis=(1, 2))
    rec.log("world/body", rr.Capsules3D.from_fields(radii=body.radius_m, lengths=np.nanmedian(
        length.reshape(F, P), axis=0), colors=(200, 170, 140, 110)), static=True)
    direction = axis / np.maximum(length, 1e-12)[:, None]
    q = _capsule_quaternions(np.nan_to_num(direction, nan=0.0) + np.where(np.isfinite(direction), 0.0, [0, 0, 1]))
    keep = np.repeat(shown, P)
    rec.send_columns("world/body", indexes=[times], columns=rr.Capsules3D.columns(
        translations=body.a_m.reshape(-1, 3)[keep], quaternions=q[keep]).partition(np.where(shown, P, 0)))


def _log_series(rec: rr.RecordingStream, s: Series, t0_s: float) -> None:
    ok = np.isfinite(s.values)
    rec.log(s.path, rr.SeriesLines(names=s.name, widths=s.width, colors=s.color) if s.color is not None
            else rr.SeriesLines(names=s.name, widths=s.width), static=True)
    rec.send_columns(s.path, indexes=[_time(np.asarray(s.t_s)[ok], t0_s)],
                     columns=rr.Scalars.columns(scalars=np.asarray(s.values, dtype=np.float64)[ok]))


def log_trial(rec: rr.RecordingStream, data: TrialRecording) -> None:
    """Log every part of `data` to an open recording stream."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    rec.log("world", annotation_context(data), static=True)
    times = _time(data.t_s, data.t0_s)
    for sk in data.skeletons:
        _log_skeleton(rec, times, sk, data.parents)
    if data.body is not None:
        _log_body(rec, times, data.body)
    if data.imus is not None:
        _log_imus(rec, times, data.imus)
    for cam, track in data.cameras.items():
        _log_camera(rec, cam, track, data.t0_s)
    for s in data.series:
        _log_series(rec, s, data.t0_s)
    for name, text in data.documents.items():
        rec.log(f"docs/{name}", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


def write_recording(path: str | Path, log, *, blueprint: rrb.Blueprint | None, recording_id: str | None = None,
                    application_id: str = APPLICATION_ID) -> Path:
    """Create a recording stream saved (with `blueprint` as its default) to `path` atomically,
    call log(rec) to fill it, and flush it."""
    path = Path(path)
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    with atomic.replacing(path) as tmp:
        rec.save(tmp, default_blueprint=blueprint)
        log(rec)
        rec.flush(timeout_sec=120.0)
        rec.disconnect()
    return path


def write_trial_recording(path: str | Path, data: TrialRecording, blueprint: rrb.Blueprint | None) -> Path:
    """Write `data` to a .rrd file at `path` (atomically), with `blueprint` stored as its default."""
    return write_recording(path, lambda rec: log_trial(rec, data), blueprint=blueprint,
                           recording_id=data.recording_id)
