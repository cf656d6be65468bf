"""Resampling of irregularly timed sensor samples onto a uniform grid, never across gaps.

A grid point gets a value only when it lies between two valid source samples at most
`max_gap_s` apart; elsewhere it is marked invalid (NaN), not invented.  Between those two
samples the value is a cubic spline through the gap-free run they belong to (scipy
CubicSpline, not-a-knot; runs of fewer than 4 samples fall back to linear) or linear.  When
the grid is much coarser than the source (e.g. 760 Hz → 30 Hz) each run is first low-passed
(zero-phase Butterworth, scipy sosfiltfilt) so that the grid does not alias.
"""

from __future__ import annotations

import numpy as np
from scipy import interpolate, signal

from gtcapture.errors import InputError

METHODS = ("linear", "cubic")
ANTIALIAS_ORDER = 4
ANTIALIAS_FRACTION = 0.8  # low-pass corner as a fraction of the grid's Nyquist frequency


def uniform_grid(t_first_s: float, t_last_s: float, rate_hz: float) -> np.ndarray:
    """(G,) float64 times k / rate_hz (integer k) covering [t_first_s, t_last_s]."""
    if not rate_hz > 0:
        raise InputError(f"rate must be > 0 Hz, got {rate_hz}")
    k0 = int(np.ceil(t_first_s * rate_hz))
    k1 = int(np.floor(t_last_s * rate_hz))
    return np.arange(k0, k1 + 1, dtype=np.float64) / rate_hz


def resample(t_src_s: np.ndarray, values: np.ndarray, ok: np.ndarray, t_grid_s: np.ndarray, *,
             max_gap_s: float, method: str = "cubic", source_rate_hz: float | None = None):
    """Resample one channel group.

    t_src_s : (S,) float64 s, strictly increasing.  values : (S, D) float.  ok : (S,) bool, the
    source samples that are data.  t_grid_s : (G,) float64 s.  source_rate_hz: nominal source
    rate; when given and the grid rate is below half of it, runs are low-passed first.
    Returns (out (G, D) float64 with NaN where invalid, valid (G,) bool).  Non-finite values
    inside a valid bracket (IR "nothing in range") pass through linear interpolation as NaN.
    """
    if method not in METHODS:
        raise InputError(f"interpolation method must be one of {METHODS}, got {method!r}")
    values = np.asarray(values, dtype=np.float64).reshape(len(t_src_s), -1)
    t = np.asarray(t_src_s, dtype=np.float64)[ok]
    y = values[ok]
    g = len(t_grid_s)
    out = np.full((g, values.shape[1]), np.nan)
    valid = np.zeros(g, dtype=bool)
    if len(t) < 2:
        return out, valid
    if np.any(np.diff(t) <= 0):
        raise InputError("source sample times must be strictly increasing")
    j = np.searchsorted(t, t_grid_s, side="right") - 1
    at_end = t_grid_s == t[-1]
    j[at_end] = len(t) - 2
    inside = (j >= 0) & (j <= len(t) - 2)
    jc = np.clip(j, 0, len(t) - 2)
    valid = inside & (t[jc + 1] - t[jc] <= max_gap_s)
    # gap-free runs: consecutive source samples at most max_gap_s apart
    breaks = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    run_start = np.concatenate([[0], breaks])
    run_stop = np.concatenate([breaks, [len(t)]])
    run_of_sample = np.repeat(np.arange(len(run_start)), run_stop - run_start)
    grid_run = np.where(valid, run_of_sample[jc], -1)
    dt_grid = np.median(np.diff(t_grid_s)) if g > 1 else np.inf
    lowpass = source_rate_hz is not None and 1.0 / dt_grid < 0.5 * source_rate_hz
    sos = (signal.butter(ANTIALIAS_ORDER, ANTIALIAS_FRACTION * 0.5 / dt_grid, fs=source_rate_hz, output="sos")
           if lowpass else None)
    by_run = np.argsort(grid_run, kind="stable")
    runs, first = np.unique(grid_run[by_run], return_index=True)
    last = np.append(first[1:], g)
    for r, a, b in zip(runs, first, last):  # one pass per gap-free run, not per sample
        if r < 0:
            continue
        s0, s1 = run_start[r], run_stop[r]
        tr, yr = t[s0:s1], y[s0:s1]
        if sos is not None:
            yr = _lowpass_finite(yr, sos)
        sel = by_run[a:b]
        if method == "cubic" and s1 - s0 >= 4 and np.all(np.isfinite(yr)):
            out[sel] = interpolate.CubicSpline(tr, yr, axis=0)(t_grid_s[sel])
        else:
            jj = jc[sel] - s0
            w = ((t_grid_s[sel] - tr[jj]) / (tr[jj + 1] - tr[jj]))[:, None]
            out[sel] = yr[jj] + w * (yr[jj + 1] - yr[jj])
    return out, valid


def _lowpass_finite(y: np.ndarray, sos: np.ndarray) -> np.ndarray:
    """Zero-phase low-pass (scipy sosfiltfilt) of each column of y (S, D) over its finite stretches.

    NaN is a reading ("nothing in range"), not a hole to filter across: it stays NaN and the
    stretches on either side are filtered on their own; a stretch too short for the filter's
    padding stays as it is.
    """
    pad = 3 * (2 * len(sos) + 1)
    finite = np.isfinite(y)
    if finite.all():
        return signal.sosfiltfilt(sos, y, axis=0) if len(y) > pad else y
    out = y.copy()
    for c in range(y.shape[1]):
        edges = np.flatnonzero(np.diff(np.r_[False, finite[:, c], False].astype(np.int8)))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a > pad:
                out[a:b, c] = signal.sosfiltfilt(sos, y[a:b, c])
    return out
