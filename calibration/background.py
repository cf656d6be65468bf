"""The static background of a depth camera and the foreground that stands in front of it.

Two sources, in order of preference: empty-room frames (``session/background/<cam>/``) and,
when there are none, a robust per-pixel temporal model of the recording itself (a quantile and
the median absolute deviation over a subset of frames).  A board that moves through many poses
covers any one pixel for a minority of the time, so a high quantile of the readings (things
in front only shorten them) is the room behind it.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import InputError
from gtcapture.layout import DepthStream

# The MAD of a normal distribution is 0.6745 σ.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class BackgroundModel:
    """Per-pixel background of one camera.

    depth_m : (H, W) float32 metres, 0 where the background is unknown (never or rarely valid).
    sigma_m : (H, W) float32 metres, robust spread of the readings over time.
    source : "empty-room" (median of empty-room frames) or "temporal-quantile" (a high
        quantile over a recording with things moving in front).
    n_frames : frames the model was built from.
    """

    depth_m: np.ndarray
    sigma_m: np.ndarray
    source: str
    n_frames: int

    def to_depth_mm(self) -> np.ndarray:
        """(H, W) uint16 millimetres (0 = unknown), for storing the model as a depth PNG."""
        return np.round(self.depth_m * 1000.0).astype(np.uint16)


def background_from_frames(depth_raw: np.ndarray, intrinsics: CameraIntrinsics, source: str, *,
                           quantile: float = 0.5, min_valid_fraction: float = 0.5) -> BackgroundModel:
    """Per pixel, a quantile (the median by default) and the MAD of the valid readings of
    frames (K, H, W) raw depth (0 = no reading); pixels valid in fewer than
    `min_valid_fraction` of the frames are unknown (0).  Things in front of the room only make
    readings shorter, so a high quantile keeps the room where the board stood for most of the
    time (less than `quantile` of the frames).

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
    median = np.take_along_axis(raw, ((k - nv) + np.floor(quantile * (nv - 1)).astype(int))[None], axis=0)[0]
    median = median.astype(np.float32)
    dev = np.where(raw > 0, np.abs(raw.astype(np.float32) - median), np.inf)
    dev.sort(axis=0)
    mad = np.take_along_axis(dev, ((nv - 1) // 2)[None], axis=0)[0]
    scale = np.float32(intrinsics.depth_scale_m)
    depth_m = np.where(known, median * scale, 0.0).astype(np.float32)
    sigma_m = np.where(known, _MAD_TO_SIGMA * mad * scale, 0.0).astype(np.float32)
    return BackgroundModel(depth_m, sigma_m, source, int(k))


def read_frames(stream: DepthStream, frames: np.ndarray, *, workers: int = 2) -> np.ndarray:
    """Decode the given frame indices of a stream into (K, H, W) uint16 (PNG decoding releases
    the GIL, so a small thread pool uses both cores)."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return np.stack(list(pool.map(stream.read_frame, [int(i) for i in frames])))


def stream_background(stream: DepthStream, source: str, *, max_frames: int = 40) -> BackgroundModel:
    """Background model of a recorded stream from at most `max_frames` evenly spaced frames:
    the median of empty-room frames (`source` "empty-room"), else the 80th percentile of a
    recording with things moving in front of the room."""
    table = stream.frames()
    if len(table) == 0:
        raise InputError("the stream has no frames", source=str(stream.path))
    pick = np.unique(np.linspace(0, len(table) - 1, min(max_frames, len(table))).round().astype(int))
    return background_from_frames(read_frames(stream, table.frame[pick]), stream.intrinsics, source,
                                  quantile=0.5 if source == "empty-room" else 0.8)


def foreground_mask(depth_m: np.ndarray, background: BackgroundModel, *, min_gap_m: float = 0.05,
                    n_sigma: float = 4.0) -> np.ndarray:
    """(H, W) bool: valid pixels in front of the background by more than
    max(min_gap_m, n_sigma · σ) — or anywhere valid where the background is unknown."""
    gap = np.maximum(min_gap_m, n_sigma * background.sigma_m)
    known = background.depth_m > 0
    return (depth_m > 0) & (~known | (depth_m < background.depth_m - gap))
