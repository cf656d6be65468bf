"""Write a trial's rerun recording (trial.rrd): both skeletons, both cameras' point clouds and the
per-joint errors on one timeline, in the world frame (+y up).

Layout of entities (after rerun's own examples: static things once, per-frame things under a
time set with ``rr.set_time``, scalar series sent column-wise with ``send_columns``):
  world/ground_truth/skeleton, world/garment/skeleton   LineStrips3D, one strip per bone
  world/<cam>                                            Transform3D (T_world_cam) + Pinhole
  world/<cam>/points                                     Points3D, camera frame, downsampled
  errors/<joint>                                         Scalars, Euler-norm error in degrees
Point clouds are downsampled (API-NOTES: full-density clouds cost ~1 GB per 75 s trial).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import rerun as rr

from gtcapture.camera import CameraIntrinsics

TIMELINE = "trial_time"
GT_COLOR = (60, 200, 90)
EST_COLOR = (230, 120, 40)


def bone_strips(positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(J, 3) joint positions and (J,) parent indices → (B, 2, 3) bone segments, parents ≥ 0 only."""
    child = np.flatnonzero(parents >= 0)
    return np.stack([positions[parents[child]], positions[child]], axis=1)


def write_trial_recording(path: Path, *, t_s: np.ndarray, parents: np.ndarray, positions_gt_m: np.ndarray,
                          positions_est_m: np.ndarray | None, joint_labels: Iterable[str], errors_deg: np.ndarray,
                          cameras: dict[str, tuple[CameraIntrinsics, np.ndarray]] | None = None,
                          clouds_at: Callable[[int], dict[str, np.ndarray]] | None = None,
                          cloud_every: int = 3) -> Path:
    """Write the recording atomically.

    t_s : (F,) s, trial clock.  positions_gt_m, positions_est_m : (F, J, 3) metres, world.
    parents : (J,) parent index.  errors_deg : (F, K) per-joint error with K joint_labels.
    cameras : {cam: (intrinsics, T_world_cam (4, 4))}.  clouds_at(frame) → {cam: points_cam (N, 3)}
    called every `cloud_every` frames.
    """
    path = Path(path)
    rec = rr.RecordingStream("gtcapture")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        rec.save(tmp)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        for cam, (intr, T_world_cam) in (cameras or {}).items():
            rec.log(f"world/{cam}", rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]),
                    static=True)
            rec.log(f"world/{cam}", rr.Pinhole(image_from_camera=intr.K, resolution=[intr.width, intr.height],
                                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3),
                    static=True)
        for f, t in enumerate(t_s):
            rec.set_time(TIMELINE, duration=float(t - t_s[0]))
            rec.log("world/ground_truth/skeleton",
                    rr.LineStrips3D(bone_strips(positions_gt_m[f], parents), colors=GT_COLOR, radii=0.012))
            if positions_est_m is not None:
                if np.all(np.isfinite(positions_est_m[f])):
                    rec.log("world/garment/skeleton",
                            rr.LineStrips3D(bone_strips(positions_est_m[f], parents), colors=EST_COLOR, radii=0.012))
                else:  # no estimate here: clear it rather than leave the last one standing
                    rec.log("world/garment/skeleton", rr.Clear(recursive=False))
            if clouds_at is not None and f % cloud_every == 0:
                for cam, pts in clouds_at(f).items():
                    rec.log(f"world/{cam}/points", rr.Points3D(pts, radii=0.004))
        times = rr.TimeColumn(TIMELINE, duration=t_s - t_s[0])
        for k, label in enumerate(joint_labels):
            entity = f"errors/{label.replace(' ', '_')}"
            rec.log(entity, rr.SeriesLines(names=label), static=True)
            rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(scalars=errors_deg[:, k]))
        rec.flush(timeout_sec=60.0)
        rec.disconnect()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
