"""Decode, clock-sync and resample a capture log into GarmentSamples on the host (trial) clock.

Steps (each reported in the ingest report):
1. decode every record (fusion/wire.py); datagrams that are malformed, truncated, fail their CRC
   or do not match the garment's layout are counted and dropped;
2. per CPU, in arrival order, split the packets into boots (a reboot restarts the CPU clock, so
   host − cpu jumps by the uptime; a packet joins the boot whose host − cpu it matches within
   `reboot_jump_s`), drop duplicates (same boot and sequence number), count reorders (a sequence
   number below one already seen) and losses (holes in the sequence numbers of a boot);
3. per boot, fit the CPU clock to host time from below (fusion/clock_sync.py), reject packets
   that arrive impossibly early, flag late ones; a "boot" of fewer than MIN_BOOT_PACKETS packets
   (a packet delayed by more than reboot_jump_s) is rejected as outliers;
4. map every sample to host time, report gaps, and resample every channel onto one uniform grid
   (fusion/resample.py): accelerometer and gyroscope from every poll, magnetometer from its own
   updates only (the `fresh` bits, not the held values), IR from its updates; never across a gap
   longer than max_gap_s (or 1.5 periods of a slower sensor), which leaves the grid invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion import clock_sync, resample, wire
from fusion.capture_log import CaptureLog
from fusion.samples import GarmentSamples
from gtcapture.errors import InputError

REPORT_FORMAT = "gtcapture-ingest-report"
REPORT_VERSION = 1
REBOOT_JUMP_S = 1.0  # host − cpu change that means a new boot (delays stay far below, uptimes above)
DEFAULT_MAX_GAP_S = 0.05
GAP_FACTOR = 1.5  # an interval longer than this many nominal periods is a gap
MIN_BOOT_PACKETS = 5  # fewer packets with one host − cpu offset are outliers, not a CPU boot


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


def ingest(log: CaptureLog, garment, *, rate_hz: float | None = None, max_gap_s: float = DEFAULT_MAX_GAP_S,
           method: str = "cubic", reboot_jump_s: float = REBOOT_JUMP_S) -> IngestResult:
    """Ingest a capture log (fusion.capture_log.read_capture_log) of `garment`.

    rate_hz : grid rate, Hz (default the garment's gyroscope rate, 760 Hz); max_gap_s : longest
    interval between two source samples that is interpolated across.
    Returns IngestResult(samples on the uniform host-clock grid, report dict).
    """
    if not max_gap_s > 0:
        raise InputError(f"max_gap_s must be > 0, got {max_gap_s}")
    layouts = wire.cpu_layouts(garment)
    rates = garment.rates_hz
    rate_hz = float(rate_hz or rates["gyr"])
    dec = wire.decode_buffer(log.buffer, log.offsets, log.lengths, layouts)
    counts = {name: int((dec.status == code).sum()) for code, name in enumerate(wire.STATUS_NAMES)}
    n_imu, n_ir = len(garment.imus), len(garment.ir_sensors)
    per_cpu = {}
    # the CPU time of each valid datagram's last sample
    t_last_cpu_s = np.full(len(dec.status), np.nan)
    for s in dec.samples.values():
        last = np.flatnonzero(np.append(s["packet"][1:] != s["packet"][:-1], True))
        t_last_cpu_s[s["packet"][last]] = s["t_cpu_us"][last] * 1e-6
    host_times: dict[int, tuple] = {}
    for cpu in sorted(layouts):
        keep, boot, stats = sort_packets(dec, cpu, log.t_host_s, t_last_cpu_s, reboot_jump_s=reboot_jump_s)
        # damaged datagrams, attributed by their (unverified) header
        stats["crc_failures"] = int(((dec.status == wire.STATUS_CRC) & (dec.cpu == cpu)).sum())
        stats["truncated"] = int(((dec.status == wire.STATUS_TRUNCATED) & (dec.cpu == cpu)).sum())
        fits, accepted = [], np.zeros(len(keep), dtype=bool)
        short = 0
        for b in range(int(boot.max()) + 1 if len(boot) else 0):
            members = np.flatnonzero(boot == b)
            if len(members) < MIN_BOOT_PACKETS:  # a packet delayed past reboot_jump_s, not a clock
                fits.append(None)
                short += len(members)
                continue
            fit = clock_sync.fit_lower_envelope(t_last_cpu_s[keep[members]], log.t_host_s[keep[members]])
            accepted[members] = ~fit.early
            fits.append(fit)
        stats["clock_fits"] = [f.summary() if f else {"packets": int((boot == b).sum()), "fitted": False}
                               for b, f in enumerate(fits)]
        stats["outliers_rejected"] = int(sum(f.early.sum() for f in fits if f)) + short
        stats["late_flagged"] = int(sum(f.late.sum() for f in fits if f))
        per_cpu[cpu] = stats
        if cpu not in dec.samples or not accepted.any():
            continue
        s = dec.samples[cpu]
        packet_boot = np.full(len(dec.status), -1)
        packet_boot[keep[accepted]] = boot[accepted]
        sb = packet_boot[s["packet"]]
        use = sb >= 0
        t_host = np.full(len(sb), np.nan)
        for b, fit in enumerate(fits):
            if fit is not None:
                m = use & (sb == b)
                t_host[m] = fit.host_s(s["t_cpu_us"][m] * 1e-6)
        order = np.flatnonzero(use)[np.argsort(t_host[use], kind="stable")]
        # boots whose mapped times overlap (only after a mis-split) would break strict ordering
        later = np.r_[True, np.diff(t_host[order]) > 0]
        stats["overlapping_samples_dropped"] = int((~later).sum())
        order = order[later]
        host_times[cpu] = (t_host[order], {k: v[order] for k, v in s.items()})
        stats["samples_recovered"] = int(len(order))
    if not host_times:
        raise InputError("the capture holds no valid packet of this garment", source=str(log.path))
    t_lo = min(v[0][0] for v in host_times.values())
    t_hi = max(v[0][-1] for v in host_times.values())
    grid = resample.uniform_grid(t_lo, t_hi, rate_hz)
    g = len(grid)
    acc = np.full((g, n_imu, 3), np.nan)
    gyr = np.full((g, n_imu, 3), np.nan)
    mag = np.full((g, n_imu, 3), np.nan)
    valid = np.zeros((g, n_imu), dtype=bool)
    ir_mm = np.full((g, n_ir), np.nan)
    ir_valid = np.zeros((g, n_ir), dtype=bool)
    gap_acc = max(max_gap_s, GAP_FACTOR / rates["gyr"])
    gap_mag = max(max_gap_s, GAP_FACTOR / rates["mag"])
    gap_ir = max(max_gap_s, GAP_FACTOR / rates["ir"])
    for cpu, (t, s) in host_times.items():
        lay = layouts[cpu]
        per_cpu[cpu]["gaps"] = _gaps(t, 1.0 / rates["gyr"], max_gap_s)
        ids = list(lay.imu_ids)
        block = s["imu"].astype(np.float64)  # (S, n_imu, 3 [acc, mag, gyr], 3)
        ok = np.all(np.isfinite(block), axis=(2, 3))
        ag, v_ag = _resample_sensors(t, block[:, :, [0, 2]].reshape(len(t), len(ids), 6), ok, grid,
                                     max_gap_s=gap_acc, method=method, source_rate_hz=rates["gyr"])
        bits = np.uint16(1) << np.arange(len(ids), dtype=np.uint16)
        fresh = ok & ((s["fresh"][:, None] & bits) != 0)
        mg, v_mg = _resample_sensors(t, block[:, :, 1], fresh, grid, max_gap_s=gap_mag, method=method,
                                     source_rate_hz=rates["mag"])
        acc[:, ids] = ag[:, :, :3]
        gyr[:, ids] = ag[:, :, 3:]
        mag[:, ids] = mg
        valid[:, ids] = v_ag & v_mg
        if lay.n_ir:
            ir = s["ir"].astype(np.float64)
            fresh = ((s["fresh"] >> np.uint16(wire.IR_FRESH_BIT)) & 1).astype(bool)
            ok = fresh[:, None] & (ir != wire.IR_READ_FAILED_MM)
            v, vv = _resample_sensors(t, ir[:, :, None], ok, grid, max_gap_s=gap_ir, method="linear",
                                      source_rate_hz=rates["ir"])
            ir_mm[:, list(lay.ir_ids)] = v[:, :, 0]
            ir_valid[:, list(lay.ir_ids)] = vv
    samples = GarmentSamples(grid, acc, gyr, mag, valid, grid.copy(), ir_mm, ir_valid)
    report = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "capture": {"records": int(len(log)), "torn_tail_bytes": int(log.torn_tail_bytes),
                    "torn_reason": log.torn_reason},
        "datagrams": counts,
        "grid": {"rate_hz": rate_hz, "t_first_s": float(grid[0]) if g else None, "n": int(g),
                 "max_gap_s": max_gap_s, "method": method, "clock": "host"},
        "valid_fraction": float(valid.mean()) if valid.size else 0.0,
        "cpus": {str(c): v for c, v in per_cpu.items()},
    }
    return IngestResult(samples, report)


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
