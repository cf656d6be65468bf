"""The static background of a depth camera and the foreground that stands in front of it.

Two sources, in order of preference: empty-room frames (``session/background/<cam>/``) and,
when there are none, a robust per-pixel temporal model of the recording itself over a subset of
frames: things in front of the room only shorten the readings, so the farthest reading a pixel
ever had is the room behind the moving board (or nothing, beyond the sensor's range).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from calibration.planes import WEIGHT_NOISE_MODEL
from gtcapture.camera import CameraIntrinsics
from gtcapture.depth_model import axial_sigma_m
from gtcapture.errors import InputError
from gtcapture.layout import DepthStream

# The MAD of a normal distribution is 0.6745 σ.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class BackgroundModel:
    """Per-pixel background of one camera.

    depth_m : (H, W) float32 metres, 0 where the background is unknown (never or rarely
        valid): the level that foreground is measured against.
    median_m : (H, W) float32 metres, the median reading (= depth_m for empty-room frames); an
        unbiased surface for registration (`calibration.drift`).
    sigma_m : (H, W) float32 metres, robust spread (MAD about the median) of the readings.
    source : "empty-room" (median of empty-room frames) or "temporal-far" (the farthest
        readings of a recording with things moving in front).
    n_frames : frames the model was built from.
    """

    depth_m: np.ndarray
    median_m: np.ndarray
    sigma_m: np.ndarray
    source: str
    n_frames: int

    def strided(self, stride: int) -> "BackgroundModel":
        """The model at every stride-th pixel."""
        if stride == 1:
            return self
        s = (slice(None, None, stride),) * 2
        return BackgroundModel(self.depth_m[s], self.median_m[s], self.sigma_m[s], self.source, self.n_frames)

    def median_mm(self) -> np.ndarray:
        """(H, W) uint16 millimetres of the median (0 = unknown), for storing as a depth PNG."""
        return np.round(self.median_m * 1000.0).astype(np.uint16)


def background_from_frames(depth_raw: np.ndarray, intrinsics: CameraIntrinsics, source: str, *,
                           moving: bool = False, min_valid_fraction: float = 0.5,
                           max_missing_fraction: float = 0.2) -> BackgroundModel:
    """Per pixel, the median and MAD of the valid readings of frames (K, H, W) raw depth
    (0 = no reading); pixels valid in fewer than `min_valid_fraction` of the frames are
    unknown (0).

    moving : False for empty-room frames (the level foreground is measured against is the
        median, its spread the MAD).  True for a recording with things moving in front of the
        room: things in front only make readings shorter, so the level is the farthest reading
        seen (the second farthest, against a single outlier) and the spread comes from the
        depth noise model (the MAD would measure the board's motion).  A pixel that sees
        nothing in more than `max_missing_fraction` of the frames (a wall beyond range) has no
        background: otherwise the board, the only thing it ever sees, would become it.
    Computed by sorting along time (missing readings sort first) rather than with
    `np.nanmedian`, which is ≈ 5× slower here and warns on every all-missing pixel.
    """
    if depth_raw.ndim != 3 or len(depth_raw) == 0:
        raise InputError(f"need a stack of depth frames (K, H, W), got shape {depth_raw.shape}")
    k = len(depth_raw)
    raw = np.sort(depth_raw, axis=0)
    n_valid = np.count_nonzero(raw, axis=0)
    known = n_valid >= max(1, int(np.ceil(min_valid_fraction * k)))
    nv = np.maximum(n_valid, 1)

    def order_statistic(sorted_stack, index):
        return np.take_along_axis(sorted_stack, index[None], axis=0)[0].astype(np.float32)

    scale = np.float32(intrinsics.depth_scale_m)

    def metres(x, where=known):
        return np.where(where, x * scale, 0.0).astype(np.float32)

    median = order_statistic(raw, (k - nv) + (nv - 1) // 2)
    if moving:
        level = metres(order_statistic(raw, np.full(n_valid.shape, max(k - 2, 0))),
                       known & (k - n_valid <= max_missing_fraction * k))
        return BackgroundModel(level, metres(median), np.where(level > 0, axial_sigma_m(WEIGHT_NOISE_MODEL, level), 0.0).astype(np.float32),
                               source, int(k))
    dev = np.where(raw > 0, np.abs(raw.astype(np.float32) - median), np.inf)
    dev.sort(axis=0)
    mad = order_statistic(dev, (nv - 1) // 2)
    return BackgroundModel(metres(median), metres(median), metres(_MAD_TO_SIGMA * mad), source, int(k))


def read_frames(stream: DepthStream, frames: np.ndarray, *, workers: int = 2) -> np.ndarray:
    """Decode the given frame indices of a stream into (K, H, W) uint16 (PNG decoding releases
    the GIL, so a small thread pool uses both cores)."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return np.stack(list(pool.map(stream.read_frame, [int(i) for i in frames])))


def stream_background(stream: DepthStream, source: str, *, max_frames: int = 40) -> BackgroundModel:
    """Background model of a recorded stream from at most `max_frames` evenly spaced frames:
    the median of empty-room frames (`source` "empty-room"), else the farthest reading of a
    recording with things moving in front of the room (the median is kept beside it)."""
    table = stream.frames()
    if len(table) == 0:
        raise InputError("the stream has no frames", source=str(stream.path))
    pick = np.unique(np.linspace(0, len(table) - 1, min(max_frames, len(table))).round().astype(int))
    return background_from_frames(read_frames(stream, table.frame[pick]), stream.intrinsics, source,
                                  moving=source != "empty-room")


def foreground_mask(depth_m: np.ndarray, background: BackgroundModel, *, min_gap_m: float = 0.05,
                    n_sigma: float = 4.0) -> np.ndarray:
    """(H, W) bool: valid pixels in front of the background by more than
    max(min_gap_m, n_sigma · σ) — or anywhere valid where the background is unknown."""
    gap = np.maximum(min_gap_m, n_sigma * background.sigma_m)
    known = background.depth_m > 0
    return (depth_m > 0) & (~known | (depth_m < background.depth_m - gap))
