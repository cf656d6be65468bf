"""CPU clock against host clock from one-way packet timestamps: the lower envelope.

Each packet gives a pair (cpu_s: the CPU clock of its last sample, host_s: its host receive
time).  host_s = map(cpu_s) + delay with delay ≥ 0, so the map is the line below every point that
hugs them most tightly: minimise Σ (host_i − a − b·cpu_i) subject to host_i ≥ a + b·cpu_i, the
linear program of Moon, Skelly & Towsley, "Estimation and removal of clock skew from network
delay measurements", IEEE INFOCOM 1999.  Its optimum is the edge of the points' lower convex hull
that spans the mean of cpu_s (the objective is the line's height at the mean), so it is solved
exactly by a hull instead of an LP solver.  Robustness: points far below a robust line through
per-window minima cannot be real (a packet cannot arrive before it was sent) and are rejected
before the hull; points far above the envelope are flagged as late.  The constant part of the
delay is not observable one way and stays in the offset.

The host clock may also step (NTP setting the base station's clock during a trial): then the
floor of host − cpu jumps and stays, and no single line fits; find_clock_steps finds where, so
that each side is fitted on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from gtcapture.errors import InputError

MAX_DRIFT_PPM = 500.0  # far beyond any crystal (±20–50 ppm); bounds the slope of short fits


@dataclass
class ClockFit:
    """host_s = host_ref_s + slope · (cpu_s − cpu_ref_s) on one CPU boot.

    residual_s : (P,) float64, host_i − map(cpu_i) per input point (≥ 0 for points kept);
    early : (P,) bool, rejected points (too far below the envelope); late : (P,) bool, points
    whose delay exceeds late_s above the envelope (kept, flagged).
    """

    cpu_ref_s: float
    host_ref_s: float
    slope: float
    residual_s: np.ndarray
    early: np.ndarray
    late: np.ndarray

    def host_s(self, cpu_s: np.ndarray) -> np.ndarray:
        """(…) host seconds for CPU seconds."""
        return self.host_ref_s + self.slope * (np.asarray(cpu_s, dtype=np.float64) - self.cpu_ref_s)

    @property
    def drift_ppm(self) -> float:
        """The CPU clock's rate error against the host clock, ppm (positive: CPU runs fast)."""
        return (1.0 / self.slope - 1.0) * 1e6

    def summary(self) -> dict:
        kept = self.residual_s[~self.early]
        q = np.percentile(kept, [50, 95, 100]) if len(kept) else [np.nan] * 3
        return {"packets": int(len(self.residual_s)), "drift_ppm": float(self.drift_ppm),
                "cpu_ref_s": float(self.cpu_ref_s), "host_ref_s": float(self.host_ref_s),
                "residual_ms": {"median": float(q[0] * 1e3), "p95": float(q[1] * 1e3), "max": float(q[2] * 1e3)},
                "early_rejected": int(self.early.sum()), "late_flagged": int(self.late.sum())}


def lower_hull(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the lower convex hull of points sorted by x (Andrew's monotone chain).

    Hand-written because scipy's qhull rejects the (nearly) collinear point sets that a steady
    network produces; the chain handles them and needs only this one half of the hull.
    """
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2:
            o, a = hull[-2], hull[-1]
            if (x[a] - x[o]) * (y[i] - y[o]) - (y[a] - y[o]) * (x[i] - x[o]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    return np.array(hull, dtype=np.int64)


def fit_lower_envelope(cpu_s: np.ndarray, host_s: np.ndarray, *, early_tol_s: float = 0.002,
                       late_s: float = 0.02, max_drift_ppm: float = MAX_DRIFT_PPM) -> ClockFit:
    """Fit host_s ≈ map(cpu_s) from below (module docstring).

    cpu_s, host_s : (P,) float64 seconds, P ≥ 1.  early_tol_s: how far below a robust line a point
    may lie before it is rejected (widened to 5 robust sigmas of the window minima); late_s:
    delay above the envelope that flags a point as late.  Slope bounded by ±max_drift_ppm.
    """
    cpu_s = np.asarray(cpu_s, dtype=np.float64)
    host_s = np.asarray(host_s, dtype=np.float64)
    if cpu_s.shape != host_s.shape or cpu_s.ndim != 1 or not len(cpu_s):
        raise InputError(f"cpu_s and host_s must be equal-length 1-D arrays, got {cpu_s.shape}, {host_s.shape}")
    p = len(cpu_s)
    cpu_ref = float(cpu_s[0])
    x = cpu_s - cpu_ref
    r0 = float(host_s[0] - cpu_s[0])
    r = (host_s - cpu_s) - r0  # offset series (host − cpu), small numbers: the hull is shear-invariant
    early = np.zeros(p, dtype=bool)
    if p >= 20:
        n_win = int(min(50, p // 10))
        edges = np.quantile(x, np.linspace(0, 1, n_win + 1))
        win = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_win - 1)
        mins = np.full(n_win, np.inf)
        np.minimum.at(mins, win, r)
        arg = np.array([np.flatnonzero((win == w) & (r == mins[w]))[0] for w in range(n_win) if np.isfinite(mins[w])])
        slope0, icpt0 = stats.siegelslopes(r[arg], x[arg])
        res0 = r[arg] - (icpt0 + slope0 * x[arg])
        tol = max(early_tol_s, 5 * stats.median_abs_deviation(res0, scale="normal"))
        early = r < icpt0 + slope0 * x - tol
    keep = np.flatnonzero(~early)
    order = keep[np.argsort(x[keep], kind="stable")]
    xs, ys = x[order], r[order]
    hull = lower_hull(xs, ys)
    # slope bounds in the (x, r) plane: host slope s ∈ [1/(1+m), 1/(1−m)] ⇒ r slope s − 1
    m = max_drift_ppm * 1e-6
    lo, hi = 1.0 / (1.0 + m) - 1.0, 1.0 / (1.0 - m) - 1.0
    x_mean = float(xs.mean())
    if len(hull) >= 2:
        hx, hy = xs[hull], ys[hull]
        j = int(np.clip(np.searchsorted(hx, x_mean, side="right") - 1, 0, len(hull) - 2))
        k = (hy[j + 1] - hy[j]) / (hx[j + 1] - hx[j]) if hx[j + 1] > hx[j] else 0.0
    else:
        k = 0.0
    k = float(np.clip(k, lo, hi))
    c = float(np.min(ys - k * xs))  # the highest line of slope k below every kept point
    residual = r - (c + k * x)
    return ClockFit(cpu_ref, cpu_ref + r0 + c, 1.0 + k, residual, early, ~early & (residual > late_s))


STEP_WINDOW = 16  # packets per window whose minimum offset is the floor (0.15–0.6 s of one CPU)
STEP_PERSIST = 3  # windows on each side whose median floor must differ: a step stays, a burst of delay does not


def find_clock_steps(offset_s: np.ndarray, *, step_min_s: float, window: int = STEP_WINDOW,
                     persist: int = STEP_PERSIST) -> np.ndarray:
    """Arrival indices at which the host clock stepped by at least step_min_s (either way).

    offset_s : (P,) float64 s, host − cpu per packet in arrival order (one CPU boot).  The floor of
    the offsets (each window's minimum: its fastest packet) moves only by drift from one window to
    the next (µs); a step moves it by the step and it stays moved.  A window is taken to hold a
    step when the median floors of the `persist` windows before and after it differ by at least
    step_min_s; the step's packet is the split that best
    separates the two levels (packets received before it below the middle level, after it above,
    for a forward step) among the windows those medians came from.  Returns (K,) int64 sorted indices: packet i ≥ index is after the step.
    """
    offset_s = np.asarray(offset_s, dtype=np.float64)
    n_win = len(offset_s) // window
    if n_win < 2 * persist + 1:
        return np.zeros(0, dtype=np.int64)
    floors = offset_s[:n_win * window].reshape(n_win, window).min(axis=1)
    cuts: list[int] = []
    w = persist
    while w < n_win - persist:
        lo = float(np.median(floors[w - persist:w]))
        hi = float(np.median(floors[w + 1:w + 1 + persist]))
        if abs(hi - lo) < step_min_s:
            w += 1
            continue
        a, b = (w - persist) * window, (w + 1 + persist) * window  # the step is among these windows
        mid = 0.5 * (lo + hi)
        above = offset_s[a:b] >= mid if hi > lo else offset_s[a:b] <= mid
        # packets before a split k that are on the old side + packets from k on that are on the new side
        score = np.r_[0, np.cumsum(~above)] + np.r_[np.cumsum(above[::-1])[::-1], 0]
        cuts.append(a + int(np.argmax(score)))
        w = cuts[-1] // window + persist + 1  # the next step needs its own windows on both sides
    return np.array(cuts, dtype=np.int64)
