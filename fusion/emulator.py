"""The garment emulator: a trial's sensor samples sent as the paper's 9 CPUs would send them.

Each CPU has its own clock (offset and drift against true time), stamps the samples it reads
with it, packs as many samples as fit a 1600-byte payload (fusion/wire.py) and sends a packet as
soon as it is full.  Faults can be injected per packet: loss, duplication, reordering, corrupted
bytes, truncation, and a reboot of one CPU (its clock restarts at 0 and its sequence at 0, and no
samples are read while it boots).

Freshness bits: the magnetometers update at 100 Hz and the IR sensors at 250 Hz while the CPU
polls at 760 Hz.  The firmware would take the bits from the sensors' data-ready flags; here an
IMU's magnetometer reading is new when its value changed, or when a whole magnetometer period
passed without a change (a sensor whose field did not change still reports); IR readings are new
at the first poll at or after an IR sample time.

`cpu_packets` gives the send events; `write_capture` writes them as a receiver would have logged
them (`wearable/packets.bin`, for the simulator); `stream_events` sends them over UDP in real time.
"""

from __future__ import annotations

import socket
import time
from dataclasses import asdict, dataclass

import numpy as np

from fusion import capture_log, wire
from fusion.samples import GarmentSamples
from gtcapture.errors import InputError

SEND_LATENCY_S = 0.0002  # from the last sample's read to the packet leaving the CPU (I²C + UDP compose)


@dataclass(frozen=True)
class CpuClock:
    """A CPU clock: cpu_s = offset_s + (1 + drift_ppm·1e-6) · (t_s − t_ref_s), t on the samples' base."""

    offset_s: float
    drift_ppm: float
    t_ref_s: float = 0.0

    def cpu_s(self, t_s: np.ndarray) -> np.ndarray:
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * (np.asarray(t_s, dtype=np.float64) - self.t_ref_s)

    def true_s(self, cpu_s: np.ndarray) -> np.ndarray:
        """Inverse of cpu_s."""
        return self.t_ref_s + (np.asarray(cpu_s, dtype=np.float64) - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)


def random_clocks(cpu_ids, rng: np.random.Generator, t_ref_s: float = 0.0) -> dict[int, CpuClock]:
    """Clocks of CPUs that booted 5–300 s before t_ref_s, crystals within ±50 ppm (typ. ±20 ppm)."""
    return {int(c): CpuClock(float(rng.uniform(5.0, 300.0)), float(np.clip(rng.normal(0.0, 20.0), -50.0, 50.0)),
                             t_ref_s) for c in cpu_ids}


@dataclass(frozen=True)
class Faults:
    """Per-packet fault probabilities and an optional CPU reboot.

    Each packet is lost with probability `loss`; a packet that is not lost is corrupted (1–4
    bytes after the header changed) with probability `corrupt`, else truncated (cut to a length
    between the header size and its own) with probability `truncate`; an intact packet is sent
    twice with probability `duplicate` (the copy ≤ 2 ms later) and is delayed until just after the
    next intact packet of its CPU with probability `reorder`.  `reboot_cpu` reboots at
    `reboot_at_s` after the first sample and reads nothing for `reboot_downtime_s`.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    truncate: float = 0.0
    reboot_cpu: int | None = None
    reboot_at_s: float = 0.0
    reboot_downtime_s: float = 0.5

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder", "corrupt", "truncate"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise InputError(f"fault probability {name} must be in [0, 1], got {p}")


def wire_fields(samples: GarmentSamples, layout: wire.CpuLayout, mag_rate_hz: float):
    """One CPU's poll-rate arrays from GarmentSamples.

    Returns imu (N, n_imu, 3, 3) float32 [acc, mag, gyr] (NaN where not valid), ir (N, n_ir)
    float32 (latest IR reading at or before each poll; IR_READ_FAILED_MM where not valid) and
    fresh (N,) uint16 bits.
    """
    t = samples.t_s
    ids = list(layout.imu_ids)
    imu = np.stack([samples.acc_mps2[:, ids], samples.mag_uT[:, ids], samples.gyr_radps[:, ids]], axis=2)
    imu = imu.astype(np.float32)
    imu[~samples.valid[:, ids]] = np.nan
    imu[:, :, 1][~samples.mag_valid[:, ids]] = np.nan
    mag = samples.mag_uT[:, ids]
    changed = np.ones((len(t), len(ids)), dtype=bool)
    changed[1:] = np.any(mag[1:] != mag[:-1], axis=2)
    # a whole magnetometer period without a change still brings one (unchanged) reading
    period = 1.0 / mag_rate_hz
    tick = np.floor((t - t[0]) / period).astype(np.int64)
    new_tick = np.ones(len(t), dtype=bool)
    new_tick[1:] = tick[1:] != tick[:-1]
    cs = np.concatenate([np.zeros((1, len(ids)), np.int64), np.cumsum(changed, axis=0)])
    start = np.searchsorted(t, t - period, side="right")
    quiet = (cs[1:] - cs[start]) == 0
    mag_fresh = changed | (new_tick[:, None] & quiet)
    fresh = (mag_fresh.astype(np.uint16) << np.arange(len(ids), dtype=np.uint16)).sum(axis=1).astype(np.uint16)
    ir = None
    if layout.n_ir:
        rid = list(layout.ir_ids)
        seen = np.searchsorted(samples.ir_t_s, t, side="right")  # IR samples at or before each poll
        has = seen > 0
        src = np.maximum(seen - 1, 0)
        ir = np.full((len(t), len(rid)), wire.IR_READ_FAILED_MM, dtype=np.float32)
        vals = samples.ir_mm[src][:, rid].astype(np.float32)
        ok = samples.ir_valid[src][:, rid] & has[:, None]
        ir[ok] = vals[ok]
        ir_new = np.diff(np.concatenate([[0], seen])) > 0
        fresh |= (ir_new.astype(np.uint16) << wire.IR_FRESH_BIT).astype(np.uint16)
    return imu, ir, fresh


def sine_pattern(garment, seconds: float = 2.0, *, t0_s: float = 10.0, seed: int = 0,
                 constant_mag: bool = False) -> GarmentSamples:
    """GarmentSamples of smooth sinusoids on the garment's rates, `seconds` long from t0_s: acc/gyr
    every 760 Hz poll, mag updated at 100 Hz and held (as the simulator does), IR at 250 Hz on its
    own times (with some NaN readings).  A signal whose every sample can be checked after a trip
    through the wire, the receiver and ingest (tests, bench/soak_studio.py)."""
    rates = garment.rates_hz
    n_imu, n_ir = len(garment.imus), len(garment.ir_sensors)
    rng = np.random.default_rng(seed)
    t = t0_s + np.arange(int(seconds * rates["gyr"])) / rates["gyr"]
    f = rng.uniform(0.5, 3.0, (1, n_imu, 3))
    ph = rng.uniform(0, 2 * np.pi, (1, n_imu, 3))
    arg = 2 * np.pi * f * (t[:, None, None] - t0_s) + ph
    acc = 9.81 * np.sin(arg)
    gyr = 2.0 * np.cos(arg)
    t_mag = t0_s + np.floor((t - t0_s) * rates["mag"] + 1e-9) / rates["mag"]
    mag = np.broadcast_to(40.0 * np.sin(ph), acc.shape).copy() if constant_mag else \
        40.0 * np.sin(np.pi * f * (t_mag[:, None, None] - t0_s) + ph)
    t_ir = t0_s + np.arange(int(seconds * rates["ir"])) / rates["ir"]
    ir = 100.0 + 50.0 * np.sin(2 * np.pi * 1.0 * (t_ir[:, None] - t0_s) + np.arange(n_ir))
    ir[::97, 0] = np.nan  # nothing in range now and then
    return GarmentSamples(t, acc, gyr, mag, np.ones((len(t), n_imu), bool), t_ir, ir, np.ones(ir.shape, bool))


def cpu_packets(samples: GarmentSamples, garment, *, cpu_clocks: dict[int, CpuClock] | None = None,
                rng: np.random.Generator, faults: Faults | None = None):
    """Everything the garment's CPUs send while `samples` are read.

    samples : GarmentSamples on true time (the simulator's truth, 760 Hz polls).
    garment : fusion.garment.Garment.
    Returns (events, truth): events is a list of (t_s, datagram bytes) sorted by send time, t_s on
    the samples' time base; truth is a JSON-able dict: per CPU its clock segments (one per boot:
    t_start_s, t_end_s, offset_s, drift_ppm, t_ref_s of CpuClock), and per segment the packets
    made and the faults applied (lost_seqs, corrupted_seqs, truncated_seqs, duplicated,
    reordered, samples_delivered = samples in intact packets).
    """
    faults = faults or Faults()
    layouts = wire.cpu_layouts(garment)
    t = np.asarray(samples.t_s, dtype=np.float64)
    if len(t) < 2:
        raise InputError("need at least two samples to emulate")
    if samples.n_imus != len(garment.imus):
        raise InputError(f"samples hold {samples.n_imus} IMUs, the garment has {len(garment.imus)}")
    if faults.reboot_cpu is not None and faults.reboot_cpu not in layouts:
        raise InputError(f"reboot_cpu {faults.reboot_cpu} is not a CPU of the garment")
    clocks = cpu_clocks or random_clocks(layouts, rng, t_ref_s=float(t[0]))
    mag_rate = garment.rates_hz["mag"]
    events: list[tuple[float, bytes]] = []
    truth: dict = {"send_latency_s": SEND_LATENCY_S, "faults": asdict(faults), "cpus": {}}
    for cpu, layout in layouts.items():
        imu, ir, fresh = wire_fields(samples, layout, mag_rate)
        clock = clocks[cpu]
        segments = [(np.ones(len(t), dtype=bool), clock)]
        if faults.reboot_cpu == cpu:
            t_reboot = t[0] + faults.reboot_at_s
            rebooted = CpuClock(0.0, clock.drift_ppm, float(t_reboot))  # restarts at 0 at the reboot
            segments = [(t < t_reboot, clock), (t >= t_reboot + faults.reboot_downtime_s, rebooted)]
        cpu_truth = []
        for mask, clk in segments:
            idx = np.flatnonzero(mask)
            if not len(idx):
                continue
            t_cpu_us = np.floor(clk.cpu_s(t[idx]) * 1e6).astype(np.int64)
            packets = wire.encode_packets(layout, 0, t_cpu_us, fresh[idx], imu[idx],
                                          None if ir is None else ir[idx])
            k = layout.samples_per_packet
            last = idx[np.minimum(np.arange(len(packets)) * k + k - 1, len(idx) - 1)]
            seg_events, seg_truth = _apply_faults(packets, t[last] + SEND_LATENCY_S, faults, rng)
            seg_truth.update(t_start_s=float(t[idx[0]]), t_end_s=float(t[idx[-1]]),
                             **{key: float(v) for key, v in asdict(clk).items()}, samples=int(len(idx)),
                             samples_delivered=int(sum(len(idx[i * k:(i + 1) * k]) for i in seg_truth.pop("intact"))))
            events.extend(seg_events)
            cpu_truth.append(seg_truth)
        truth["cpus"][str(cpu)] = cpu_truth
    events.sort(key=lambda e: e[0])
    return events, truth


def _apply_faults(packets: list[bytes], t_send: np.ndarray, faults: Faults, rng: np.random.Generator):
    """Fault decisions for one boot segment's packets (seq = index); returns (events, truth)."""
    n = len(packets)
    lost = rng.random(n) < faults.loss
    corrupt = ~lost & (rng.random(n) < faults.corrupt)
    truncate = ~lost & ~corrupt & (rng.random(n) < faults.truncate)
    intact = ~(lost | corrupt | truncate)
    dup = intact & (rng.random(n) < faults.duplicate)
    reorder = intact & (rng.random(n) < faults.reorder)
    times = t_send.copy()
    # a reordered packet leaves just after the next intact packet that is not itself delayed
    anchors = np.flatnonzero(intact & ~reorder)
    nxt = np.searchsorted(anchors, np.arange(n), side="right")
    reorder &= nxt < len(anchors)
    times[reorder] = t_send[anchors[nxt[reorder]]] + 1e-5
    events = []
    for i in np.flatnonzero(~lost):
        data = packets[i]
        if corrupt[i]:
            b = bytearray(data)
            where = rng.choice(np.arange(wire.HEADER_SIZE, len(b)), size=int(rng.integers(1, 5)), replace=False)
            for w in where:
                b[w] ^= int(rng.integers(1, 256))
            data = bytes(b)
        elif truncate[i]:
            data = data[:int(rng.integers(wire.HEADER_SIZE, len(data)))]
        events.append((float(times[i]), data))
        if dup[i]:
            events.append((float(times[i] + rng.uniform(0.0, 0.002)), data))
    truth = {"packets": n, "lost_seqs": np.flatnonzero(lost).tolist(),
             "corrupted_seqs": np.flatnonzero(corrupt).tolist(), "truncated_seqs": np.flatnonzero(truncate).tolist(),
             "duplicated": int(dup.sum()), "reordered": int(reorder.sum()), "intact": np.flatnonzero(intact).tolist()}
    return events, truth


def network_arrivals(t_send_s: np.ndarray, network_delay_s, rng: np.random.Generator) -> np.ndarray:
    """Arrival times: t_send + delay; network_delay_s is a constant (s) or (minimum s, mean extra s)
    with the extra exponentially distributed (queueing on a WiFi link)."""
    t_send_s = np.asarray(t_send_s, dtype=np.float64)
    if np.ndim(network_delay_s) == 0:
        return t_send_s + float(network_delay_s)
    d_min, d_mean = (float(v) for v in network_delay_s)
    return t_send_s + d_min + rng.exponential(d_mean, size=len(t_send_s))


def write_capture(samples: GarmentSamples, garment, path, *, rng: np.random.Generator, host_offset_s: float,
                  network_delay_s=(0.0002, 0.001), faults: Faults | None = None,
                  cpu_clocks: dict[int, CpuClock] | None = None, overwrite: bool = False) -> dict:
    """Write the capture log (wearable/packets.bin) a receiver would have recorded.

    Host receive time = send time (samples' base) + host_offset_s + network delay (see
    network_arrivals).  Returns the truth of cpu_packets plus host_offset_s and network_delay_s.
    """
    events, truth = cpu_packets(samples, garment, cpu_clocks=cpu_clocks, rng=rng, faults=faults)
    t_arrive = network_arrivals(np.array([e[0] for e in events]), network_delay_s, rng) + host_offset_s
    order = np.argsort(t_arrive, kind="stable")
    capture_log.write_capture_log(path, t_arrive[order], [events[i][1] for i in order], overwrite=overwrite)
    truth.update(host_offset_s=float(host_offset_s), network_delay_s=np.atleast_1d(network_delay_s).tolist())
    return truth


def stream_events(events, address: tuple[str, int], *, speed: float = 1.0, status=None,
                  sent_at: np.ndarray | None = None) -> float:
    """Send events [(t_s, bytes)] to a UDP address, event i at wall time start + (t_i − t_0)/speed.

    Returns the host offset of the stream: wall time of t_s = 0 is (returned value) when speed = 1
    (for speed ≠ 1 host time is compressed by `speed`).  `status(i, n)` is called every second.
    sent_at : (len(events),) float64 array filled with the wall time each datagram was handed to
    the socket (a sender on a busy machine falls behind its schedule).
    """
    if speed <= 0:
        raise InputError(f"speed must be > 0, got {speed}")
    if not events:
        return 0.0
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        t0 = events[0][0]
        start = time.time() + 0.05
        next_status = start + 1.0
        for i, (t, data) in enumerate(events):
            due = start + (t - t0) / speed
            wait = due - time.time()
            if wait > 0:
                time.sleep(wait)
            if sent_at is not None:
                sent_at[i] = time.time()
            sock.sendto(data, address)
            if status is not None and time.time() >= next_status:
                status(i + 1, len(events))
                next_status += 1.0
    finally:
        sock.close()
    return start - t0
