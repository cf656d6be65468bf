"""The skeleton fit of a long trial as overlapping chunks that run as separate tasks, then stitched.

A thin layer over `gtcapture fit`'s own functions (gtcapture.cli.fit: fit_trial_v2 for
capsules-v2, the default, fit_trial for the capsules-v1 baseline) so that it outlives changes to
the fitters:
1. `fit_body`: the body every chunk fits with, so that all chunks fit one body.  capsules-v2: the
   subject's stored shape (SESSION/subjects/<subject>.json, unless refit_shape), else the shape
   track() fits to the held start (its first SHAPE_WINDOW_S); the batch never writes the
   subject's file (it is an input of the fit's key).  capsules-v1: the height given, else from
   the fit of frame 0 (the T-pose).
2. `fit_chunk`: chunk k keeps frames [start, stop) and is fitted from start − lead_in with that
   body: its first frame from the fitter's start poses at the cloud (track()'s start hypotheses;
   v1: the T-pose at the centroid), and the lead-in lets the frame-to-frame tracking settle
   before the frames it keeps.  capsules-v2 chunks are the forward pass only (no smoothing).
   Chunk 0 has no lead-in.
3. `stitch`: a frame before a chunk's start comes from the chunk before it; over the last half of
   the lead-in the parameters blend linearly from the earlier chunk's to the later one's; then
   capsules-v2's zero-phase smoothing pass (tracking.smooth_forward: each stretch between
   re-initialisations) runs over the stitched whole, as it runs over an unchunked trial, so the
   seams are smoothed like any other frame.  seam_mm is, per seam, the
   largest joint distance between the two chunks' fits at the last lead-in frame (before
   blending): how well the later chunk had settled.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gtcapture.body import BodyDimensions
from gtcapture.cli.fit import fit_trial, fit_trial_v2, parse_latencies, stored_shape
from gtcapture.errors import InputError
from gtcapture.fit.person import pair_frames
from gtcapture.fit.skeleton import SequenceFit
from gtcapture.fit.tracking import SHAPE_WINDOW_S, SMOOTH_CUTOFF_HZ, SubjectShape, TrackResult, smooth_forward
from gtcapture.layout import Trial

DEFAULT_CHUNK_FRAMES = 300  # 10 s of Kinect frames at 30 Hz
DEFAULT_OVERLAP_FRAMES = 30
SEQUENCE_FIELDS = tuple(f.name for f in dataclasses.fields(SequenceFit))


@dataclass(frozen=True)
class Chunk:
    """Frames [start, stop) of a trial's paired frames, fitted from start − lead_in."""

    index: int
    start: int
    stop: int
    lead_in: int

    @property
    def frames(self) -> range:
        return range(self.start - self.lead_in, self.stop)


def plan_chunks(n_frames: int, chunk_frames: int, overlap_frames: int) -> list[Chunk]:
    """Chunks of chunk_frames frames (the last one takes the remainder, if shorter than half a
    chunk it joins the one before), each after the first with overlap_frames frames of lead-in."""
    if chunk_frames < 1 or not 0 <= overlap_frames <= chunk_frames:
        raise InputError(f"chunks need ≥ 1 frame and an overlap of 0 to chunk_frames frames, got chunk_frames "
                         f"{chunk_frames} and overlap_frames {overlap_frames}")
    if n_frames < 1:
        raise InputError("no frames to fit")
    starts = list(range(0, n_frames, chunk_frames))
    if len(starts) > 1 and n_frames - starts[-1] < chunk_frames / 2:
        starts.pop()
    stops = starts[1:] + [n_frames]
    return [Chunk(k, a, b, min(overlap_frames, a)) for k, (a, b) in enumerate(zip(starts, stops))]


@dataclass(frozen=True)
class ChunkBody:
    """The body every chunk of a trial fits with: shape (capsules-v1 uses only its height) and
    where it came from: "stored" (SESSION/subjects/<subject>.json), "fitted" (to the trial's
    held start) or "given" (capsules-v1's --height)."""

    shape: SubjectShape
    source: str


def fit_body(trial: Trial, settings: dict) -> ChunkBody:
    """The body for the trial's chunks; settings: the options of `gtcapture fit` (model, height,
    latency, refit_shape; gtcapture.cli.stage_keys.command_settings)."""
    if settings["model"] == "capsules-v1":
        if settings["height"] is not None:
            return ChunkBody(SubjectShape(BodyDimensions(float(settings["height"]))), "given")
        fit, _, _ = fit_trial(trial, frames=range(1))
        return ChunkBody(SubjectShape(BodyDimensions(float(fit.dims.height_m))), "fitted")
    shape = None if settings["refit_shape"] else stored_shape(trial)
    if shape is not None:
        return ChunkBody(shape, "stored")
    # track() fits the shape to the frames of its first SHAPE_WINDOW_S: fit just those
    # (a camera's latency shifts all its times alike: host times give the window)
    t_s = pair_frames({c: trial.kinect(c) for c in trial.session.camera_names}).t_host_s
    n = int(np.searchsorted(t_s - t_s[0], SHAPE_WINDOW_S, side="right"))
    fit, _, _ = fit_trial_v2(trial, latency_s=latency_overrides(trial, settings), frames=range(n),
                             smooth_cutoff_hz=None)
    return ChunkBody(fit.shape, "fitted")


def latency_overrides(trial: Trial, settings: dict) -> dict[str, float]:
    """{camera: s} of the fit's --latency options."""
    return parse_latencies(settings["latency"], trial.session.camera_names)


def fit_chunk(trial: Trial, chunk: Chunk, settings: dict, body: ChunkBody, *, read_threads: int = 2
              ) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """The fit of chunk.frames (lead-in included; capsules-v2: a TrackResult of the forward pass),
    their frame times t_s (F,) s and damaged (F,) bool; read_threads: capsules-v2's read-ahead
    threads (fit_trial_v2), which change its speed, never its result."""
    if settings["model"] == "capsules-v1":
        return fit_trial(trial, height_m=body.shape.dims.height_m, frames=chunk.frames)
    return fit_trial_v2(trial, latency_s=latency_overrides(trial, settings), shape=body.shape, frames=chunk.frames,
                        smooth_cutoff_hz=None, read_threads=read_threads)


def stitch(chunks: list[Chunk], fits: list[SequenceFit], t_s: list[np.ndarray],
           smooth_cutoff_hz: float | str = SMOOTH_CUTOFF_HZ) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """One fit of frames [chunks[0].start, chunks[-1].stop), its t_s (F,) s, and seam_mm
    (len(chunks) − 1,) the largest joint distance, mm, between neighbouring chunks at the last
    frame of the later one's lead-in.  Fits of capsules-v2 (TrackResult, forward passes) give a
    TrackResult smoothed over the whole at smooth_cutoff_hz (Hz or "residual"); its per-frame figures come from the chunk that keeps
    the frame."""
    if len(chunks) != len(fits) or len(fits) != len(t_s) or not chunks:
        raise InputError(f"{len(chunks)} chunks, {len(fits)} fits and {len(t_s)} time arrays")
    for c, f in zip(chunks, fits):
        if len(f.x) != len(c.frames):
            raise InputError(f"chunk {c.index} covers {len(c.frames)} frames but its fit has {len(f.x)}")
    dims = fits[0].dims
    kept = [slice(c.lead_in, None) for c in chunks]
    x = [f.x[s].copy() for f, s in zip(fits, kept)]
    seam_mm = []
    for k in range(1, len(chunks)):
        lead, prev = chunks[k].lead_in, fits[k - 1]
        if lead == 0:
            seam_mm.append(np.nan)
            continue
        x_prev_overlap = prev.x[-lead:]  # the earlier chunk's fit of the later one's lead-in
        x_new_overlap = fits[k].x[:lead]
        pos = SequenceFit(dims, np.stack([x_prev_overlap[-1], x_new_overlap[-1]]), *([np.zeros(2)] * 3)) \
            .joint_positions_m()
        seam_mm.append(1000 * float(np.max(np.linalg.norm(pos[0] - pos[1], axis=1))))
        blend = lead // 2
        if blend:
            w = (np.arange(blend) + 1.0)[:, None] / (blend + 1)
            x[k - 1][-blend:] = (1 - w) * x_prev_overlap[-blend:] + w * x_new_overlap[-blend:]

    def join(values):
        return np.concatenate([v[s] for v, s in zip(values, kept)])

    x = np.concatenate(x)
    times = join(t_s)
    columns = [join([getattr(f, name) for f in fits]) for name in ("n_points", "mean_residual_m", "inlier_fraction")]
    if not all(isinstance(f, TrackResult) for f in fits):
        return SequenceFit(dims, x, *columns), times, np.array(seam_mm)
    # every per-frame figure of the v2 fit (held, lost, recovered, the per-segment columns …)
    # from the chunk that keeps the frame; the rest (shape, start pose) from the first chunk
    first = fits[0]
    extras = {}
    for name in (f.name for f in dataclasses.fields(TrackResult) if f.name not in SEQUENCE_FIELDS):
        value = getattr(first, name)
        if isinstance(value, dict):
            extras[name] = {k: join([getattr(f, name)[k] for f in fits]) for k in value}
        elif isinstance(value, np.ndarray) and len(value) == len(first.x):
            extras[name] = join([getattr(f, name) for f in fits])
        else:
            extras[name] = value
    extras["x_forward"] = x
    fitter = first.shape.fitter()
    x_smooth = smooth_forward(fitter, x, times, extras["recovered"], smooth_cutoff_hz)
    return TrackResult(dims, x_smooth, *columns, **extras), times, np.array(seam_mm)
