"""Decode, clock-sync and resample a capture log into GarmentSamples on the host (trial) clock.

Steps (each reported in the ingest report):
1. decode every record (fusion/wire.py); datagrams that are malformed, truncated, fail their CRC
   or do not match the garment's layout are counted and dropped;
2. per CPU, in arrival order, split the packets into boots (a reboot restarts the CPU clock, so
   host − cpu jumps by the uptime; a packet joins the boot whose host − cpu it matches within
   `reboot_jump_s`), drop duplicates (same boot and sequence number), count reorders (a sequence
   number below one already seen) and losses (holes in the sequence numbers of a boot);
3. per boot, find steps of the host clock (an NTP step of the base station, forwards or
   backwards: host − cpu of the fastest packets jumps and stays; fusion/clock_sync.py
   find_clock_steps) — a step larger than reboot_jump_s first looks like a new boot, which is told
   from a reboot by the CPU clock and sequence numbers running on — and split the boot there;
4. per clock segment, fit the CPU clock to host time from below (fusion/clock_sync.py), reject
   packets that arrive impossibly early, flag late ones; a "boot" of fewer than MIN_BOOT_PACKETS
   packets (a packet delayed by more than reboot_jump_s) is rejected as outliers;
5. map every sample to host time — on the host clock as it ran before the trial's first step
   (each step is reported with its host time and size, so that other host-stamped data can be
   corrected) — report gaps, and resample every channel onto one uniform grid
   (fusion/resample.py): accelerometer and gyroscope from every poll, magnetometer from its own
   updates only (the `fresh` bits, not the held values), IR from its updates; never across a gap
   longer than max_gap_s (or 1.5 periods of a slower sensor), which leaves the grid invalid.
   Each sensor's validity is its own: a magnetometer outage leaves the accelerometer and
   gyroscope valid (GarmentSamples.valid vs .mag_valid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion import clock_sync, resample, wire
from fusion.capture_log import CaptureLog
from fusion.garment import Garment
from fusion.samples import GarmentSamples
from gtcapture.errors import InputError

REPORT_FORMAT = "gtcapture-ingest-report"
REPORT_VERSION = 1
REBOOT_JUMP_S = 1.0  # host − cpu change that means a new boot (delays stay far below, uptimes above)
DEFAULT_MAX_GAP_S = 0.05
GAP_FACTOR = 1.5  # an interval longer than this many nominal periods is a gap
MIN_BOOT_PACKETS = 5  # fewer packets with one host − cpu offset are outliers, not a CPU boot
CONTINUED_TOL_S = 0.1  # a boot continuing another may start this much CPU time before its end (reordering)
STEP_MIN_S = 0.05  # smallest host clock step detected (ntpd steps at 0.128 s, chrony's makestep at 1 s by default)


def sort_packets(decoded: wire.DecodedPackets, cpu: int, t_host_s: np.ndarray, t_last_cpu_s: np.ndarray,
                 *, reboot_jump_s: float = REBOOT_JUMP_S) -> tuple[np.ndarray, np.ndarray, dict]:
    """Step 2 for one CPU: (unique packet indices in arrival order, their boot index, counters).

    t_last_cpu_s : (P,) CPU time of each datagram's last sample (used where status is OK).
    """
    idx = np.flatnonzero((decoded.status == wire.STATUS_OK) & (decoded.cpu == cpu))
    tracker = wire.SequenceTracker(reboot_jump_s=reboot_jump_s, max_boots=1 << 30)
    keep, boot_of = [], []
    # A Python loop over packets (not samples): each packet's boot depends on the boots before it.
    for i, seq, off in zip(idx, decoded.seq[idx].tolist(), (t_host_s[idx] - t_last_cpu_s[idx]).tolist()):
        boot, kind = tracker.observe(seq, off)
        if kind != "duplicate":
            keep.append(i)
            boot_of.append(boot)
    stats = {"packets_valid": int(len(idx)), "duplicates": tracker.duplicates, "reordered": tracker.reordered,
             "lost": tracker.lost, "boots": tracker.boots_seen, "seq_ranges": tracker.seq_ranges()}
    return np.array(keep, dtype=np.int64), np.array(boot_of, dtype=np.int64), stats


@dataclass
class IngestResult:
    samples: GarmentSamples
    report: dict


@dataclass
class _CpuTimed:
    """One CPU's recovered samples on host time: t_s (S,) strictly increasing, fields as decoded."""

    t_s: np.ndarray
    fields: dict[str, np.ndarray]


def ingest(log: CaptureLog, garment: Garment, *, rate_hz: float | None = None,
           max_gap_s: float = DEFAULT_MAX_GAP_S, method: str = "cubic", reboot_jump_s: float = REBOOT_JUMP_S,
           step_min_s: float = STEP_MIN_S) -> IngestResult:
    """Ingest a capture log (fusion.capture_log.read_capture_log) of `garment` (module docstring).

    rate_hz : grid rate, Hz (default the garment's gyroscope rate, 760 Hz); max_gap_s : longest
    interval between two source samples that is interpolated across; step_min_s : smallest host
    clock step detected, s.
    Returns IngestResult(samples on the uniform host-clock grid, report dict).
    """
    if not max_gap_s > 0:
        raise InputError(f"max_gap_s must be > 0, got {max_gap_s}")
    if not step_min_s > 0:
        raise InputError(f"step_min_s must be > 0, got {step_min_s}")
    layouts = wire.cpu_layouts(garment)
    rate_hz = float(rate_hz or garment.rates_hz["gyr"])
    dec = wire.decode_buffer(log.buffer, log.offsets, log.lengths, layouts)
    t_last_cpu_s = _last_sample_cpu_s(dec)
    per_cpu: dict[int, dict] = {}
    timed: dict[int, _CpuTimed] = {}
    for cpu in sorted(layouts):
        per_cpu[cpu], got = _cpu_on_host_clock(dec, cpu, log.t_host_s, t_last_cpu_s, reboot_jump_s=reboot_jump_s,
                                               step_min_s=step_min_s)
        if got is not None:
            timed[cpu] = got
    if not timed:
        raise InputError("the capture holds no valid packet of this garment", source=str(log.path))
    grid = resample.uniform_grid(min(v.t_s[0] for v in timed.values()), max(v.t_s[-1] for v in timed.values()),
                                 rate_hz)
    for cpu, got in timed.items():
        per_cpu[cpu]["gaps"] = _gaps(got.t_s, 1.0 / garment.rates_hz["gyr"], max_gap_s)
    samples = _resample_garment(timed, layouts, garment, grid, max_gap_s=max_gap_s, method=method)
    report = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "capture": {"records": int(len(log)), "torn_tail_bytes": int(log.torn_tail_bytes),
                    "torn_reason": log.torn_reason},
        "datagrams": {name: int((dec.status == code).sum()) for code, name in enumerate(wire.STATUS_NAMES)},
        "grid": {"rate_hz": rate_hz, "t_first_s": float(grid[0]) if len(grid) else None, "n": int(len(grid)),
                 "max_gap_s": max_gap_s, "method": method, "clock": "host"},
        "valid_fraction": float(samples.valid.mean()) if samples.valid.size else 0.0,
        "mag_valid_fraction": float(samples.mag_valid.mean()) if samples.mag_valid.size else 0.0,
        "host_clock_steps": sorted((s for c, v in per_cpu.items() for s in v["clock_steps"]),
                                   key=lambda s: s["host_s"]),
        "cpus": {str(c): v for c, v in per_cpu.items()},
    }
    return IngestResult(samples, report)


def _last_sample_cpu_s(dec: wire.DecodedPackets) -> np.ndarray:
    """(P,) CPU time, s, of each valid datagram's last sample (NaN for the others)."""
    t_last_cpu_s = np.full(len(dec.status), np.nan)
    for s in dec.samples.values():
        last = np.flatnonzero(np.append(s["packet"][1:] != s["packet"][:-1], True))
        t_last_cpu_s[s["packet"][last]] = s["t_cpu_us"][last] * 1e-6
    return t_last_cpu_s


def _cpu_on_host_clock(dec: wire.DecodedPackets, cpu: int, t_host_s: np.ndarray, t_last_cpu_s: np.ndarray, *,
                       reboot_jump_s: float, step_min_s: float) -> tuple[dict, _CpuTimed | None]:
    """Steps 2–5 up to the resampling for one CPU: (its report entry, its samples on host time)."""
    keep, boot, stats = sort_packets(dec, cpu, t_host_s, t_last_cpu_s, reboot_jump_s=reboot_jump_s)
    # damaged datagrams, attributed by their (unverified) header
    stats["crc_failures"] = int(((dec.status == wire.STATUS_CRC) & (dec.cpu == cpu)).sum())
    stats["truncated"] = int(((dec.status == wire.STATUS_TRUNCATED) & (dec.cpu == cpu)).sum())
    boot, merged = _merge_continued_boots(boot, dec.seq[keep], t_last_cpu_s[keep])
    stats["boots"] -= merged
    segment, fits, undo_s, steps = _fit_clock_segments(boot, t_last_cpu_s[keep], t_host_s[keep],
                                                       step_min_s=step_min_s)
    stats["clock_fits"] = [f.summary() if f else {"packets": int((segment == k).sum()), "fitted": False}
                           for k, f in enumerate(fits)]
    stats["clock_steps"] = [dict(st, cpu=cpu) for st in steps]
    accepted = np.zeros(len(keep), dtype=bool)
    for k, f in enumerate(fits):
        if f is not None:
            accepted[segment == k] = ~f.early
    stats["outliers_rejected"] = int(len(keep) - accepted.sum())
    stats["late_flagged"] = int(sum(f.late.sum() for f in fits if f))
    if cpu not in dec.samples or not accepted.any():
        return stats, None
    s = dec.samples[cpu]
    packet_segment = np.full(len(dec.status), -1)
    packet_segment[keep[accepted]] = segment[accepted]
    seg_of_sample = packet_segment[s["packet"]]
    t_host = np.full(len(seg_of_sample), np.nan)
    for k, fit in enumerate(fits):
        if fit is not None:
            m = seg_of_sample == k
            t_host[m] = fit.host_s(s["t_cpu_us"][m] * 1e-6) - undo_s[k]
    use = np.flatnonzero(seg_of_sample >= 0)
    order = use[np.argsort(t_host[use], kind="stable")]
    # segments whose mapped times overlap (only after a mis-split) would break strict ordering
    later = np.r_[True, np.diff(t_host[order]) > 0]
    stats["overlapping_samples_dropped"] = int((~later).sum())
    order = order[later]
    stats["samples_recovered"] = int(len(order))
    return stats, _CpuTimed(t_host[order], {k: v[order] for k, v in s.items()})


def _merge_continued_boots(boot: np.ndarray, seq: np.ndarray, cpu_s: np.ndarray) -> tuple[np.ndarray, int]:
    """Join a "boot" that continues an earlier one: a host clock step larger than reboot_jump_s
    moves host − cpu like a reboot does, but a rebooted CPU restarts its clock and its sequence
    numbers, while after a host step both run on.  Boots of fewer than MIN_BOOT_PACKETS packets
    (outliers) are left alone.  boot (P,) boot index per packet; seq, cpu_s (P,) per packet.
    Returns (boot index per packet after merging, boots merged)."""
    boot = boot.copy()
    n_boots = int(boot.max()) + 1 if len(boot) else 0
    merged, last_real = 0, None
    for b in range(n_boots):
        m = boot == b
        if m.sum() < MIN_BOOT_PACKETS:
            continue
        if last_real is not None:
            prev = boot == last_real
            if cpu_s[m].min() >= cpu_s[prev].max() - CONTINUED_TOL_S and seq[m].min() > seq[prev].min():
                boot[m] = last_real
                merged += 1
                continue
        last_real = b
    return boot, merged


def _fit_clock_segments(boot: np.ndarray, cpu_s: np.ndarray, host_s: np.ndarray, *, step_min_s: float):
    """Split each boot at its host clock steps and fit every part (steps 3 and 4).

    boot, cpu_s, host_s : (P,) per packet in arrival order.  Returns (segment index per packet (P,),
    [ClockFit or None (an outlier "boot")] per segment, undo_s (segments,): the host clock's steps
    so far, taken off the segment's mapped times to keep them on the clock as it ran at the start,
    steps: [{host_s: the step's time on that clock, step_s: the jump of the host clock}]).
    """
    segment = np.full(len(boot), -1)
    fits: list[clock_sync.ClockFit | None] = []
    undo: list[float] = []
    steps: list[dict] = []
    total = 0.0
    for b in range(int(boot.max()) + 1 if len(boot) else 0):
        members = np.flatnonzero(boot == b)
        if not len(members):
            continue
        if len(members) < MIN_BOOT_PACKETS:  # a packet delayed past reboot_jump_s, not a clock
            segment[members] = len(fits)
            fits.append(None)
            undo.append(total)
            continue
        cuts = clock_sync.find_clock_steps(host_s[members] - cpu_s[members], step_min_s=step_min_s)
        before = None
        for part in np.split(members, cuts):
            fit = clock_sync.fit_lower_envelope(cpu_s[part], host_s[part])
            if before is not None:
                c = float(cpu_s[part[0]])
                jump = float(fit.host_s(c) - before.host_s(c))
                steps.append({"host_s": float(before.host_s(c)) - total, "step_s": jump})
                total += jump
            segment[part] = len(fits)
            fits.append(fit)
            undo.append(total)
            before = fit
    return segment, fits, np.array(undo), steps


def _resample_garment(timed: dict[int, _CpuTimed], layouts: dict[int, wire.CpuLayout], garment: Garment,
                      grid: np.ndarray, *, max_gap_s: float, method: str) -> GarmentSamples:
    """Step 5's resampling: every CPU's sensors onto `grid` (G,) s, each sensor with its own validity."""
    rates = garment.rates_hz
    g, n_imu, n_ir = len(grid), len(garment.imus), len(garment.ir_sensors)
    acc = np.full((g, n_imu, 3), np.nan)
    gyr = np.full((g, n_imu, 3), np.nan)
    mag = np.full((g, n_imu, 3), np.nan)
    valid = np.zeros((g, n_imu), dtype=bool)
    mag_valid = np.zeros((g, n_imu), dtype=bool)
    ir_mm = np.full((g, n_ir), np.nan)
    ir_valid = np.zeros((g, n_ir), dtype=bool)
    gap = {k: max(max_gap_s, GAP_FACTOR / rates[k]) for k in ("gyr", "mag", "ir")}
    for cpu, got in timed.items():
        lay, t, s = layouts[cpu], got.t_s, got.fields
        ids = list(lay.imu_ids)
        block = s["imu"].astype(np.float64)  # (S, n_imu, 3 [acc, mag, gyr], 3)
        ok_ag = np.all(np.isfinite(block[:, :, [0, 2]]), axis=(2, 3))
        ag, v_ag = _resample_sensors(t, block[:, :, [0, 2]].reshape(len(t), len(ids), 6), ok_ag, grid,
                                     max_gap_s=gap["gyr"], method=method, source_rate_hz=rates["gyr"])
        bits = np.uint16(1) << np.arange(len(ids), dtype=np.uint16)
        ok_mag = np.all(np.isfinite(block[:, :, 1]), axis=2) & ((s["fresh"][:, None] & bits) != 0)
        mg, v_mg = _resample_sensors(t, block[:, :, 1], ok_mag, grid, max_gap_s=gap["mag"], method=method,
                                     source_rate_hz=rates["mag"])
        acc[:, ids] = ag[:, :, :3]
        gyr[:, ids] = ag[:, :, 3:]
        mag[:, ids] = mg
        valid[:, ids] = v_ag
        mag_valid[:, ids] = v_mg
        if lay.n_ir:
            ir = s["ir"].astype(np.float64)
            fresh = ((s["fresh"] >> np.uint16(wire.IR_FRESH_BIT)) & 1).astype(bool)
            ok = fresh[:, None] & (ir != wire.IR_READ_FAILED_MM)
            v, vv = _resample_sensors(t, ir[:, :, None], ok, grid, max_gap_s=gap["ir"], method="linear",
                                      source_rate_hz=rates["ir"])
            ir_mm[:, list(lay.ir_ids)] = v[:, :, 0]
            ir_valid[:, list(lay.ir_ids)] = vv
    return GarmentSamples(grid, acc, gyr, mag, valid, grid.copy(), ir_mm, ir_valid, mag_valid)


def _resample_sensors(t, values, ok, grid, **kw):
    """resample.resample for K sensors at once: values (S, K, D), ok (S, K) → (G, K, D), (G, K).
    Sensors with identical validity (the usual case: every IMU of a CPU) share one call."""
    s, k, d = values.shape
    out = np.full((len(grid), k, d), np.nan)
    valid = np.zeros((len(grid), k), dtype=bool)
    groups: dict[bytes, list[int]] = {}
    for i in range(k):
        groups.setdefault(np.packbits(ok[:, i]).tobytes(), []).append(i)
    for members in groups.values():
        o, v = resample.resample(t, values[:, members].reshape(s, -1), ok[:, members[0]], grid, **kw)
        out[:, members] = o.reshape(len(grid), len(members), d)
        valid[:, members] = v[:, None]
    return out, valid


def _gaps(t: np.ndarray, period_s: float, max_gap_s: float) -> dict:
    """Intervals between consecutive samples longer than GAP_FACTOR periods."""
    dt = np.diff(t)
    where = np.flatnonzero(dt > GAP_FACTOR * period_s)
    missing = np.rint(dt[where] / period_s).astype(np.int64) - 1
    long = where[dt[where] > max_gap_s]
    return {"count": int(len(where)), "samples_missing": int(missing.sum()),
            "longest_s": float(dt[where].max()) if len(where) else 0.0,
            "invalid_spans": [[float(t[i]), float(t[i + 1])] for i in long]}
