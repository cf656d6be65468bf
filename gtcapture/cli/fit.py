"""`gtcapture fit TRIAL`: the ground-truth skeleton of a trial from its two Kinect streams.

Writes TRIAL/gt/skeleton.bvh (the body model, metres; frame i is the i-th cam0 frame paired with
its nearest cam1 frame) and TRIAL/gt/confidence.csv (frame, t_host_s, mean_residual_mm,
inlier_fraction, n_points, damaged), whose t_host_s column gives every BVH frame's host time; the
BVH's Frame Time is the median spacing of those times.

A damaged depth frame (missing, truncated or undecodable PNG in either camera) is skipped: the
pose is held from the frame before it (leading damaged frames take the first fitted pose), the
row is flagged damaged = 1 and the count is printed.  Only a trial with more than
MAX_DAMAGED_FRACTION of its frames damaged (or none readable) is refused; truncated and missing
PNGs are found before the fit starts (their last bytes are checked), undecodable ones when read.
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
from gtcapture.errors import FormatError, InputError
from gtcapture.fit.person import PersonSegmenter, pair_frames
from gtcapture.fit.skeleton import SequenceFit, fit_sequence
from gtcapture.layout import Trial, depth_png_complete
from gtcapture.retarget import body_bvh
from gtcapture.stage_files import write_confidence_csv

MAX_DAMAGED_FRACTION = 0.10  # more damaged frames than this is a broken recording, not a glitch


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit the body model to a trial's Kinect depth → gt/skeleton.bvh",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trial", help="trial directory (SESSION/trials/ID)")
    p.add_argument("--height", type=float, default=None, help="subject height, m (default: from the T-pose cloud)")
    p.add_argument("--force", action="store_true", help="replace an existing gt/skeleton.bvh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def fit_trial(trial: Trial, *, height_m: float | None = None, progress: bool = False
              ) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """Segment and fit every paired frame of a trial, skipping damaged ones (module docstring).

    Returns the fit, t_host_s (F,) of its frames and damaged (F,) bool.
    """
    seg = PersonSegmenter.for_trial(trial)
    pairs = pair_frames(seg.streams)
    cams = pairs.cameras
    paths = {c: [seg.streams[c].frame_path(int(i)) for i in pairs.frames[c]] for c in cams}
    damaged = np.array([not all(depth_png_complete(paths[c][i]) for c in cams) for i in range(len(pairs))])
    _check_damaged(damaged, paths)
    start = int(np.argmin(damaged))  # the fit starts at the first readable frame (the held T-pose)

    def cloud(i: int) -> np.ndarray:
        if not damaged[i]:
            try:
                return seg.segment_frames({c: pairs.frames[c][i] for c in cams})
            except FormatError:  # complete on disk but not decodable
                damaged[i] = True
        return np.zeros((0, 3))

    bar = tqdm(total=len(pairs), initial=start, unit="frame", desc="fitting", disable=not progress)
    # Segmentation (PNG decoding, open3d) runs in a thread ahead of the fit.
    with ThreadPoolExecutor(max_workers=1) as pool:
        fit = fit_sequence(pool.map(cloud, range(start, len(pairs))), height_m=height_m, progress=bar.update)
    bar.close()
    _check_damaged(damaged, paths)
    if start:
        fit = SequenceFit(fit.dims, np.concatenate([np.repeat(fit.x[:1], start, axis=0), fit.x]),
                          np.r_[np.zeros(start, dtype=fit.n_points.dtype), fit.n_points],
                          np.r_[np.full(start, np.nan), fit.mean_residual_m], np.r_[np.zeros(start), fit.inlier_fraction])
    return fit, pairs.t_host_s, damaged


def _check_damaged(damaged: np.ndarray, paths: dict[str, list[Path]]) -> None:
    """Refuse a trial with no readable frame or more than MAX_DAMAGED_FRACTION damaged."""
    if damaged.all() or damaged.mean() > MAX_DAMAGED_FRACTION:
        first = int(np.argmax(damaged))
        where = next((paths[c][first] for c in paths if not depth_png_complete(paths[c][first])),
                     paths[next(iter(paths))][first])
        raise InputError(f"{int(damaged.sum())} of {len(damaged)} frame pairs have a damaged depth PNG (more than "
                         f"{MAX_DAMAGED_FRACTION:.0%} is not a glitch); the first is", source=str(where))


def write_ground_truth(trial: Trial, fit: SequenceFit, t_host_s: np.ndarray, damaged: np.ndarray | None = None, *,
                       overwrite: bool = False) -> Path:
    """Write gt/skeleton.bvh and gt/confidence.csv atomically; returns the BVH path.
    damaged : (F,) bool frames skipped as damaged (default none)."""
    if len(t_host_s) != len(fit.x):
        raise InputError(f"{len(fit.x)} fitted frames but {len(t_host_s)} frame times")
    damaged = np.zeros(len(t_host_s), dtype=bool) if damaged is None else damaged
    frame_time_s = float(np.median(np.diff(t_host_s))) if len(t_host_s) > 1 else 1.0 / 30.0
    bvh = body_bvh(fit.dims, fit.root_position_m(), fit.R_local(), frame_time_s)
    write_confidence_csv(trial.confidence_path, t_host_s, {
        "mean_residual_mm": 1000 * np.asarray(fit.mean_residual_m), "inlier_fraction": np.asarray(fit.inlier_fraction),
        "n_points": np.asarray(fit.n_points), "damaged": damaged.astype(np.int64)}, overwrite=overwrite)
    return atomic.write_text(trial.skeleton_path, format_bvh(bvh), overwrite=overwrite)


def run(args: argparse.Namespace) -> int:
    if args.height is not None and not 0.5 < args.height < 2.8:
        raise InputError(f"--height is the subject's height in metres (0.5–2.8), got {args.height}")
    trial = Trial.open(args.trial)
    out = trial.skeleton_path
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to replace it)")
    fit, t_host_s, damaged = fit_trial(trial, height_m=args.height, progress=not args.quiet)
    write_ground_truth(trial, fit, t_host_s, damaged, overwrite=args.force)
    trial.record_outputs("fit", [out, trial.confidence_path], height_m=fit.dims.height_m,
                         damaged_frames=int(damaged.sum()))
    print(f"wrote {out}: {len(t_host_s)} frames ({int(damaged.sum())} damaged, skipped), height "
          f"{fit.dims.height_m:.3f} m, mean residual {np.nanmean(fit.mean_residual_m) * 1000:.1f} mm, "
          f"inliers {np.mean(fit.inlier_fraction):.1%}", file=sys.stdout)
    return 0
