"""The skeleton fit of a long trial as overlapping chunks that run as separate tasks, then stitched.

A thin layer over `gtcapture.cli.fit.fit_trial` (fit a range of paired frames, the first from
the T-pose at the cloud's centroid) so that it outlives changes to the fitter:
1. `fit_height`: the held T-pose of frame 0 gives the body's height (fit_sequence's candidates);
   every chunk then fits with that height.
2. `fit_chunk`: chunk k keeps frames [start, stop) and is fitted from start − lead_in: its first
   frame is a cold start and the lead-in lets the frame-to-frame tracking (its pull towards the
   previous frame smooths the fit) settle before the frames it keeps.  Chunk 0 has no lead-in and
   is the unchunked fit of its frames.
3. `stitch`: a frame before a chunk's start comes from the chunk before it; over the last half of
   the lead-in the parameters blend linearly from the earlier chunk's to the later one's.
   seam_mm is, per seam, the largest joint distance between the two chunks' fits at the last
   lead-in frame (before blending): how well the later chunk had settled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtcapture.cli.fit import fit_trial
from gtcapture.errors import InputError
from gtcapture.fit.skeleton import SequenceFit
from gtcapture.layout import Trial

DEFAULT_CHUNK_FRAMES = 300  # 10 s of Kinect frames at 30 Hz
DEFAULT_OVERLAP_FRAMES = 30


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


def fit_height(trial: Trial, height_m: float | None = None) -> float:
    """The subject's height, m: `height_m` when given, else from the fit of frame 0 (the T-pose)."""
    if height_m is not None:
        return float(height_m)
    fit, _, _ = fit_trial(trial, frames=range(1))
    return float(fit.dims.height_m)


def fit_chunk(trial: Trial, chunk: Chunk, height_m: float) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """The fit of chunk.frames (lead-in included), their t_host_s (F,) s and damaged (F,) bool."""
    return fit_trial(trial, height_m=height_m, frames=chunk.frames)


def stitch(chunks: list[Chunk], fits: list[SequenceFit], t_host_s: list[np.ndarray]
           ) -> tuple[SequenceFit, np.ndarray, np.ndarray]:
    """One SequenceFit of frames [chunks[0].start, chunks[-1].stop), its t_host_s (F,) s, and
    seam_mm (len(chunks) − 1,) the largest joint distance, mm, between neighbouring chunks at
    the last frame of the later one's lead-in."""
    if len(chunks) != len(fits) or len(fits) != len(t_host_s) or not chunks:
        raise InputError(f"{len(chunks)} chunks, {len(fits)} fits and {len(t_host_s)} time arrays")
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
    join = [np.concatenate([getattr(f, name)[s] for f, s in zip(fits, kept)])
            for name in ("n_points", "mean_residual_m", "inlier_fraction")]
    times = np.concatenate([t[s] for t, s in zip(t_host_s, kept)])
    return SequenceFit(dims, np.concatenate(x), *join), times, np.array(seam_mm)
