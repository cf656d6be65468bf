"""`gtcapture fit TRIAL`: the ground-truth skeleton of a trial from its two Kinect streams.

Writes TRIAL/gt/skeleton.bvh (the body model, metres; frame i is the i-th cam0 frame paired with
its nearest cam1 frame) and TRIAL/gt/confidence.csv (frame, t_host_s, mean_residual_mm,
inlier_fraction, n_points), whose t_host_s column gives every BVH frame's host time; the BVH's
Frame Time is the median spacing of those times.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gtcapture import atomic
from gtcapture.bvh import format_bvh
from gtcapture.errors import InputError
from gtcapture.fit.person import PersonSegmenter, pair_frames
from gtcapture.fit.skeleton import SequenceFit, fit_sequence
from gtcapture.layout import Trial
from gtcapture.retarget import body_bvh
from gtcapture.stage_files import write_confidence_csv


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit the body model to a trial's Kinect depth → gt/skeleton.bvh",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trial", help="trial directory (SESSION/trials/ID)")
    p.add_argument("--height", type=float, default=None, help="subject height, m (default: from the T-pose cloud)")
    p.add_argument("--force", action="store_true", help="replace an existing gt/skeleton.bvh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def fit_trial(trial: Trial, *, height_m: float | None = None, progress: bool = False) -> tuple[SequenceFit, np.ndarray]:
    """Segment and fit every paired frame of a trial; returns the fit and t_host_s (F,) of its frames."""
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


def write_ground_truth(trial: Trial, fit: SequenceFit, t_host_s: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write gt/skeleton.bvh and gt/confidence.csv atomically; returns the BVH path."""
    if len(t_host_s) != len(fit.x):
        raise InputError(f"{len(fit.x)} fitted frames but {len(t_host_s)} frame times")
    frame_time_s = float(np.median(np.diff(t_host_s))) if len(t_host_s) > 1 else 1.0 / 30.0
    bvh = body_bvh(fit.dims, fit.root_position_m(), fit.R_local(), frame_time_s)
    write_confidence_csv(trial.confidence_path, t_host_s, {
        "mean_residual_mm": 1000 * np.asarray(fit.mean_residual_m), "inlier_fraction": np.asarray(fit.inlier_fraction),
        "n_points": np.asarray(fit.n_points)}, overwrite=overwrite)
    return atomic.write_text(trial.skeleton_path, format_bvh(bvh), overwrite=overwrite)


def run(args: argparse.Namespace) -> int:
    trial = Trial.open(args.trial)
    out = trial.skeleton_path
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to replace it)")
    fit, t_host_s = fit_trial(trial, height_m=args.height, progress=not args.quiet)
    write_ground_truth(trial, fit, t_host_s, overwrite=args.force)
    trial.record_outputs("fit", [out, trial.confidence_path], height_m=fit.dims.height_m)
    print(f"wrote {out}: {len(t_host_s)} frames, height {fit.dims.height_m:.3f} m, "
          f"mean residual {np.nanmean(fit.mean_residual_m) * 1000:.1f} mm, "
          f"inliers {np.mean(fit.inlier_fraction):.1%}", file=sys.stdout)
    return 0
