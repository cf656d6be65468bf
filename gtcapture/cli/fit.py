"""`gtcapture fit TRIAL`: the ground-truth skeleton of a trial from its Kinect streams.

Writes TRIAL/gt/skeleton.bvh (the body model, metres; frame i is the i-th cam0 frame paired with
the nearest frame of every other camera) and TRIAL/gt/confidence.csv, whose t_host_s column
gives every BVH frame's time; the BVH's Frame Time is the median spacing of those times.

Models: capsules-v2 (default; gtcapture.fit.tracking: hinge elbows and knees, the subject's own
shape stored in SESSION/subjects/<subject>.json, a lag-free smoothing pass; frame times are
exposure times, the host times less each camera's latency) and capsules-v1 (the first fitter,
gtcapture.fit.skeleton, kept as the baseline; frame times are host times).

A damaged depth frame (missing, truncated or undecodable PNG in either camera) is skipped: v1
holds the pose from the frame before it (leading damaged frames take the first fitted pose), v2
keeps its prediction; the row is flagged damaged = 1 and the count is printed.  Only a trial
with more than MAX_DAMAGED_FRACTION of its frames damaged (or none readable) is refused;
truncated and missing PNGs are found before the fit starts (their last bytes are checked),
undecodable ones when read.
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
from gtcapture.errors import FormatError, InputError
from gtcapture.fit.person import ForegroundFrames, PersonSegmenter, pair_frames
from gtcapture.fit.skeleton import SequenceFit, fit_sequence
from gtcapture.fit.tracking import SMOOTH_CUTOFF_HZ, SubjectShape, TrackResult, track
from gtcapture.layout import Trial, depth_png_complete, read_subject_shape, write_subject_shape
from gtcapture.retarget import body_bvh
from gtcapture.stage_files import write_confidence_csv

MODELS = ("capsules-v2", "capsules-v1")
MAX_DAMAGED_FRACTION = 0.10  # more damaged frames than this is a broken recording, not a glitch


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
    p.add_argument("--smooth-cutoff", default=f"{SMOOTH_CUTOFF_HZ:g}", metavar="HZ|residual",
                   help="capsules-v2: the smoothing pass's cutoff in Hz, or 'residual' for each signal's own by "
                        "Winter's residual analysis (default %(default)s)")
    p.add_argument("--refit-shape", action="store_true",
                   help="fit the subject's shape again even if SESSION/subjects/<subject>.json has it (and replace it)")
    p.add_argument("--force", action="store_true", help="replace an existing gt/skeleton.bvh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def fit_trial(trial: Trial, *, height_m: float | None = None, progress: bool = False,
              frames: range | None = None) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """capsules-v1: segment and fit the paired frames of a trial (all, or the pair indices `frames`;
    the first readable one fitted from the T-pose, see fit_sequence), skipping damaged ones (module docstring).

    Returns the fit, t_host_s (F,) of its frames and damaged (F,) bool.
    """
    seg = PersonSegmenter.for_trial(trial)
    pairs = pair_frames(seg.streams)
    cams = pairs.cameras
    frames = range(len(pairs)) if frames is None else frames
    if len(frames) == 0 or frames.start < 0 or frames.stop > len(pairs):
        raise InputError(f"frames {frames} are not within the trial's {len(pairs)} paired frames",
                         source=str(trial.path))
    index = np.asarray(frames)
    paths, damaged = _damaged_frames(seg, pairs, index)
    start = int(np.argmin(damaged))  # the fit starts at the first readable frame (the held T-pose)

    def cloud(i: int) -> np.ndarray:
        if not damaged[i]:
            try:
                return seg.segment_frames({c: pairs.frames[c][index[i]] for c in cams})
            except FormatError:  # complete on disk but not decodable
                damaged[i] = True
        return np.zeros((0, 3))

    bar = tqdm(total=len(index), initial=start, unit="frame", desc="fitting", disable=not progress)
    # Segmentation (PNG decoding, open3d) runs in a thread ahead of the fit.
    with ThreadPoolExecutor(max_workers=1) as pool:
        fit = fit_sequence(pool.map(cloud, range(start, len(index))), height_m=height_m, progress=bar.update)
    bar.close()
    _check_damaged(damaged, paths)
    if start:
        fit = SequenceFit(fit.dims, np.concatenate([np.repeat(fit.x[:1], start, axis=0), fit.x]),
                          np.r_[np.zeros(start, dtype=fit.n_points.dtype), fit.n_points],
                          np.r_[np.full(start, np.nan), fit.mean_residual_m], np.r_[np.zeros(start), fit.inlier_fraction])
    return fit, pairs.t_host_s[index], damaged


def _damaged_frames(seg: PersonSegmenter, pairs, index: np.ndarray | None = None
                    ) -> tuple[dict[str, list[Path]], np.ndarray]:
    """The PNG paths per camera of the pairs `index` (default all) and damaged (F,) bool (a PNG
    missing or truncated); refused by _check_damaged."""
    index = np.arange(len(pairs)) if index is None else index
    paths = {c: [seg.streams[c].frame_path(int(i)) for i in pairs.frames[c][index]] for c in pairs.cameras}
    damaged = np.array([not all(depth_png_complete(paths[c][i]) for c in pairs.cameras) for i in range(len(index))])
    _check_damaged(damaged, paths)
    return paths, damaged


def _check_damaged(damaged: np.ndarray, paths: dict[str, list[Path]]) -> None:
    """Refuse a trial with no readable frame or more than MAX_DAMAGED_FRACTION damaged."""
    if damaged.all() or damaged.mean() > MAX_DAMAGED_FRACTION:
        first = int(np.argmax(damaged))
        where = next((paths[c][first] for c in paths if not depth_png_complete(paths[c][first])),
                     paths[next(iter(paths))][first])
        raise InputError(f"{int(damaged.sum())} of {len(damaged)} frame pairs have a damaged depth PNG (more than "
                         f"{MAX_DAMAGED_FRACTION:.0%} is not a glitch); the first is", source=str(where))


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


def parse_smooth_cutoff(text: str) -> float | str:
    """--smooth-cutoff: "residual" or a frequency in Hz (> 0); InputError otherwise."""
    if text == "residual":
        return text
    try:
        hz = float(text)
    except ValueError:
        hz = -1.0
    if not hz > 0:
        raise InputError(f"--smooth-cutoff takes a frequency in Hz or 'residual', got {text!r}")
    return hz


def stored_shape(trial: Trial) -> SubjectShape | None:
    """The trial's subject's shape from SESSION/subjects/<subject>.json, None if not stored."""
    subject = trial.meta.get("subject")
    if not subject or not trial.session.subject_path(subject).is_file():
        return None
    d = read_subject_shape(trial.session.subject_path(subject))
    return SubjectShape(BodyDimensions(d["height_m"], d["scale"]), d["girth"], d["clothing_m"])


def fit_trial_v2(trial: Trial, *, latency_s: dict[str, float] | None = None, shape: SubjectShape | None = None,
                 progress: bool = False, frames: range | None = None, free_space: bool = True,
                 smooth_cutoff_hz: float | str | None = SMOOTH_CUTOFF_HZ, seed: int = 0, read_threads: int = 2
                 ) -> tuple[TrackResult, np.ndarray, np.ndarray]:
    """capsules-v2 fit of the paired frames of a trial (all, or the pair indices `frames`, the
    start among their first frames, see track()); returns the fit, t_s (F,) the frames' exposure
    times on the host clock and damaged (F,) bool.  latency_s overrides the session's per-camera
    latencies; free_space: with the free-space term (each camera's depth image, where the body
    is not; gtcapture.fit.free_space); smooth_cutoff_hz: the smoothing pass's cutoff, Hz, or
    "residual" (each signal's own, gtcapture.fit.smoothing), None: no smoothing (x is the forward
    pass); seed: of track()'s random point subsets; read_threads: threads reading and segmenting
    the frames ahead of the fit (ForegroundFrames' workers; 0: read on the fit's own).  Bad input
    (no calibration, a stream cut short, no person or two people in the first frame, too many damaged frames) is an
    InputError naming the trial."""
    try:
        if not trial.session.calibration_path.is_file():
            raise InputError("the session has no calibration (run `gtcapture calibrate SESSION` first)",
                             source=str(trial.session.calibration_path))
        seg = PersonSegmenter.for_trial(trial)
        latency = {c: trial.session.camera_latency_s(c) for c in seg.streams}
        latency.update(latency_s or {})
        pairs = pair_frames(seg.streams, latency)
        frames = range(len(pairs)) if frames is None else frames
        if len(frames) == 0 or frames.start < 0 or frames.stop > len(pairs):
            raise InputError(f"frames {frames} are not within the trial's {len(pairs)} paired frames",
                             source=str(trial.path))
        pairs = pairs.take(np.asarray(frames))
        paths, damaged = _damaged_frames(seg, pairs)
        clouds = ForegroundFrames(seg, pairs, damaged=damaged, free_space=free_space, workers=read_threads)
        bar = tqdm(total=len(pairs), unit="frame", desc="fitting", disable=not progress)
        try:
            fit = track(clouds, pairs.t_host_s, shape=shape, largest_cluster=seg.only_person, cameras=pairs.cameras,
                        progress=bar.update, seed=seed, smooth_cutoff_hz=smooth_cutoff_hz,
                        camera_offset_s=np.stack([pairs.camera_offset_s[c] for c in pairs.cameras], axis=1))
        finally:
            bar.close()
            clouds.close()
        _check_damaged(damaged, paths)
    except InputError as e:
        raise InputError(f"trial {trial.trial_id}: {e}") from None
    return fit, pairs.t_host_s, damaged


def fit_settings(fit: SequenceFit, model: str, latency_overrides_s: dict[str, float], shape_source: str,
                 smooth_cutoff: str) -> dict:
    """What trial.json's provenance records of a fit: the model, the height and, for capsules-v2,
    the start pose, the latency overrides, whether the shape was "stored" or "fitted", the
    frames re-initialised and judged lost and the --smooth-cutoff."""
    if model == "capsules-v1":
        return {"model": model, "height_m": fit.dims.height_m}
    return {"model": model, "height_m": fit.dims.height_m, "start_pose": fit.start_pose,
            "latency_overrides_s": latency_overrides_s, "shape": shape_source,
            "recovered_frames": int(fit.recovered.sum()), "lost_frames": int(fit.lost.sum()),
            "smooth_cutoff": smooth_cutoff}


def write_ground_truth(trial: Trial, fit: SequenceFit, t_host_s: np.ndarray, damaged: np.ndarray | None = None, *,
                       overwrite: bool = False) -> Path:
    """Write gt/skeleton.bvh and gt/confidence.csv atomically; returns the BVH path.
    damaged : (F,) bool frames skipped as damaged (default none).  A v2 fit
    (TrackResult) adds the columns predicted (1: too few points, the frame kept the
    constant-velocity prediction), lost (1: the lost-track detector fired and no
    re-initialisation cleared it), recovered (1: the pose is a re-initialisation's) and, per segment, <Segment>_residual_mm and
    <Segment>_points_<cam> (points within 3 cm of that segment's surface, per camera)."""
    if len(t_host_s) != len(fit.x):
        raise InputError(f"{len(fit.x)} fitted frames but {len(t_host_s)} frame times")
    damaged = np.zeros(len(t_host_s), dtype=bool) if damaged is None else damaged
    frame_time_s = float(np.median(np.diff(t_host_s))) if len(t_host_s) > 1 else 1.0 / 30.0
    bvh = body_bvh(fit.dims, fit.root_position_m(), fit.R_local(), frame_time_s)
    columns = {"mean_residual_mm": 1000 * np.asarray(fit.mean_residual_m),
               "inlier_fraction": np.asarray(fit.inlier_fraction), "n_points": np.asarray(fit.n_points),
               "damaged": damaged.astype(np.int64)}
    if isinstance(fit, TrackResult):
        columns["predicted"] = fit.held.astype(int)
        columns["lost"] = fit.lost.astype(int)
        columns["recovered"] = fit.recovered.astype(int)
        columns.update(fit.per_segment)
    write_confidence_csv(trial.confidence_path, t_host_s, columns, overwrite=overwrite)
    return atomic.write_text(trial.skeleton_path, format_bvh(bvh), overwrite=overwrite)


def run(args: argparse.Namespace) -> int:
    if args.height is not None and not 0.5 < args.height < 2.8:
        raise InputError(f"--height is the subject's height in metres (0.5–2.8), got {args.height}")
    trial = Trial.open(args.trial)
    out = trial.skeleton_path
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to replace it)")
    outputs = [out, trial.confidence_path]
    shape, latency = None, {}
    if args.model == "capsules-v1":
        fit, t_s, damaged = fit_trial(trial, height_m=args.height, progress=not args.quiet)
    else:
        shape = None if args.refit_shape else stored_shape(trial)
        latency = parse_latencies(args.latency, trial.session.camera_names)
        fit, t_s, damaged = fit_trial_v2(trial, latency_s=latency, shape=shape, progress=not args.quiet,
                                         smooth_cutoff_hz=parse_smooth_cutoff(args.smooth_cutoff))
    settings = fit_settings(fit, args.model, latency, "stored" if shape is not None else "fitted",
                            args.smooth_cutoff)
    write_ground_truth(trial, fit, t_s, damaged, overwrite=args.force)
    if args.model == "capsules-v2" and (args.refit_shape or shape is None) and trial.meta.get("subject"):
        path = write_subject_shape(trial.session.subject_path(trial.meta["subject"]), fit.dims.height_m,
                                   fit.dims.scale, fit.shape.girth, source={"trial": trial.trial_id},
                                   clothing_m=fit.shape.clothing_m,
                                   overwrite=True)
        outputs_note = f", subject shape → {path}"
    else:
        outputs_note = ""
    if args.model == "capsules-v2":
        outputs_note += (f", start: {fit.start_pose}, {int(fit.recovered.sum())} frames re-initialised, "
                         f"{int(fit.lost.sum())} judged lost")
    trial.record_outputs("fit", outputs, damaged_frames=int(damaged.sum()), **settings)
    print(f"wrote {out}: {len(t_s)} frames ({int(damaged.sum())} damaged, skipped), height {fit.dims.height_m:.3f} m, "
          f"mean residual {np.nanmean(fit.mean_residual_m) * 1000:.1f} mm, "
          f"inliers {np.mean(fit.inlier_fraction):.1%}{outputs_note}", file=sys.stdout)
    return 0
