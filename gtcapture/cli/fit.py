"""`gtcapture fit TRIAL`: the ground-truth skeleton of a trial from its Kinect streams.

Writes TRIAL/gt/skeleton.bvh (the body model, metres; frame i is the i-th cam0 frame paired with
the nearest frame of every other camera) and TRIAL/gt/confidence.csv, whose t_host_s column
gives every BVH frame's time; the BVH's Frame Time is the median spacing of those times.

Models: capsules-v2 (default; gtcapture.fit.tracking: hinge elbows and knees, the subject's own
shape stored in SESSION/subjects/<subject>.json, a lag-free smoothing pass; frame times are
exposure times, the host times less each camera's latency) and capsules-v1 (the first fitter,
gtcapture.fit.skeleton, kept as the baseline; frame times are host times).
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gtcapture import atomic
from gtcapture.body import BodyDimensions
from gtcapture.bvh import format_bvh
from gtcapture.errors import InputError
from gtcapture.fit.person import ForegroundFrames, PersonSegmenter, pair_frames
from gtcapture.fit.skeleton import SequenceFit, fit_sequence
from gtcapture.fit.tracking import SubjectShape, TrackResult, track
from gtcapture.layout import Trial, read_subject_shape, write_subject_shape
from gtcapture.retarget import body_bvh
from gtcapture.stage_files import write_confidence_csv

MODELS = ("capsules-v2", "capsules-v1")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit the body model to a trial's Kinect depth → gt/skeleton.bvh",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trial", help="trial directory (SESSION/trials/ID)")
    p.add_argument("--model", choices=MODELS, default=MODELS[0], help="fitter (default %(default)s)")
    p.add_argument("--height", type=float, default=None,
                   help="subject height, m (capsules-v1; default: from the T-pose cloud)")
    p.add_argument("--latency", action="append", default=[], metavar="CAM=S",
                   help="a camera's exposure-to-host latency, s (capsules-v2; default: cameras/<cam>.json's "
                        "latency_s, else 0.030); repeatable")
    p.add_argument("--refit-shape", action="store_true",
                   help="fit the subject's shape again even if SESSION/subjects/<subject>.json has it (and replace it)")
    p.add_argument("--force", action="store_true", help="replace an existing gt/skeleton.bvh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def fit_trial(trial: Trial, *, height_m: float | None = None, progress: bool = False) -> tuple[SequenceFit, np.ndarray]:
    """capsules-v1: segment and fit every paired frame of a trial; returns the fit and t_host_s (F,) of its frames."""
    seg = PersonSegmenter.for_trial(trial)
    pairs = pair_frames(seg.streams)
    cams = pairs.cameras
    bar = tqdm(total=len(pairs), unit="frame", desc="fitting", disable=not progress)
    # Segmentation (PNG decoding, open3d) runs in a thread ahead of the fit.
    with ThreadPoolExecutor(max_workers=1) as pool:
        clouds = pool.map(lambda i: seg.segment_frames({c: pairs.frames[c][i] for c in cams}), range(len(pairs)))
        fit = fit_sequence(clouds, height_m=height_m, progress=bar.update)
    bar.close()
    return fit, pairs.t_host_s


def parse_latencies(items: list[str], cameras: list[str]) -> dict[str, float]:
    """["cam0=0.03", …] → {cam: s}; InputError naming the bad item."""
    out = {}
    for item in items:
        cam, _, value = item.partition("=")
        try:
            out[cam] = float(value)
        except ValueError:
            raise InputError(f"--latency takes CAM=SECONDS, got {item!r}") from None
        if cam not in cameras or not 0.0 <= out[cam] < 1.0:
            raise InputError(f"--latency {item!r}: camera must be one of {cameras}, latency in [0, 1) s")
    return out


def stored_shape(trial: Trial) -> SubjectShape | None:
    """The trial's subject's shape from SESSION/subjects/<subject>.json, None if not stored."""
    subject = trial.meta.get("subject")
    if not subject or not trial.session.subject_path(subject).is_file():
        return None
    d = read_subject_shape(trial.session.subject_path(subject))
    return SubjectShape(BodyDimensions(d["height_m"], d["scale"]), d["girth"])


def fit_trial_v2(trial: Trial, *, latency_s: dict[str, float] | None = None, shape: SubjectShape | None = None,
                 progress: bool = False) -> tuple[TrackResult, np.ndarray]:
    """capsules-v2 fit of every paired frame; returns the fit and t_s (F,) the frames' exposure
    times on the host clock.  latency_s overrides the session's per-camera latencies."""
    seg = PersonSegmenter.for_trial(trial)
    latency = {c: trial.session.camera_latency_s(c) for c in seg.streams}
    latency.update(latency_s or {})
    pairs = pair_frames(seg.streams, latency)
    frames = ForegroundFrames(seg, pairs)
    bar = tqdm(total=len(pairs), unit="frame", desc="fitting", disable=not progress)
    try:
        fit = track(frames, pairs.t_host_s, shape=shape, largest_cluster=seg.largest_cluster, cameras=pairs.cameras,
                    progress=bar.update)
    except InputError as e:
        raise InputError(f"trial {trial.trial_id}: {e}") from None
    finally:
        bar.close()
        frames.close()
    return fit, pairs.t_host_s


def write_ground_truth(trial: Trial, fit: SequenceFit, t_host_s: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write gt/skeleton.bvh and gt/confidence.csv atomically; returns the BVH path.  A v2 fit
    (TrackResult) adds the columns predicted (1: too few points, the frame kept the
    constant-velocity prediction) and, per segment, <Segment>_residual_mm and
    <Segment>_points_<cam> (points within 3 cm of that segment's surface, per camera)."""
    if len(t_host_s) != len(fit.x):
        raise InputError(f"{len(fit.x)} fitted frames but {len(t_host_s)} frame times")
    frame_time_s = float(np.median(np.diff(t_host_s))) if len(t_host_s) > 1 else 1.0 / 30.0
    bvh = body_bvh(fit.dims, fit.root_position_m(), fit.R_local(), frame_time_s)
    columns = {"mean_residual_mm": 1000 * np.asarray(fit.mean_residual_m),
               "inlier_fraction": np.asarray(fit.inlier_fraction), "n_points": np.asarray(fit.n_points)}
    if isinstance(fit, TrackResult):
        columns["predicted"] = fit.held.astype(int)
        columns.update(fit.per_segment)
    write_confidence_csv(trial.confidence_path, t_host_s, columns, overwrite=overwrite)
    return atomic.write_text(trial.skeleton_path, format_bvh(bvh), overwrite=overwrite)


def run(args: argparse.Namespace) -> int:
    trial = Trial.open(args.trial)
    out = trial.skeleton_path
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to replace it)")
    outputs = [out, trial.confidence_path]
    if args.model == "capsules-v1":
        fit, t_s = fit_trial(trial, height_m=args.height, progress=not args.quiet)
        settings = {"model": args.model, "height_m": fit.dims.height_m}
    else:
        shape = None if args.refit_shape else stored_shape(trial)
        latency = parse_latencies(args.latency, trial.session.camera_names)
        fit, t_s = fit_trial_v2(trial, latency_s=latency, shape=shape, progress=not args.quiet)
        settings = {"model": args.model, "height_m": fit.dims.height_m, "start_pose": fit.start_pose,
                    "latency_overrides_s": latency, "shape": "stored" if shape is not None else "fitted"}
    write_ground_truth(trial, fit, t_s, overwrite=args.force)
    if args.model == "capsules-v2" and (args.refit_shape or shape is None) and trial.meta.get("subject"):
        path = write_subject_shape(trial.session.subject_path(trial.meta["subject"]), fit.dims.height_m,
                                   fit.dims.scale, fit.shape.girth, source={"trial": trial.trial_id},
                                   overwrite=True)
        outputs_note = f", subject shape → {path}"
    else:
        outputs_note = ""
    trial.record_outputs("fit", outputs, **settings)
    print(f"wrote {out}: {len(t_s)} frames, height {fit.dims.height_m:.3f} m, "
          f"mean residual {np.nanmean(fit.mean_residual_m) * 1000:.1f} mm, "
          f"inliers {np.mean(fit.inlier_fraction):.1%}{outputs_note}", file=sys.stdout)
    return 0
