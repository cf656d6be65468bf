"""Decode throughput of capture logs (MB/s of datagram bytes) and ingest speed.

A synthetic trial (sinusoids on the paper's garment: 9 CPUs, 38 IMUs, 8 IR, 760 Hz) is written
as a capture log with the emulator (5% loss, 2% duplicates, 5% reordering, 1% corrupted, 1%
truncated).  Measured in the same run:
- `wire.decode_buffer` over the whole log (vectorised, one zlib.crc32 per packet);
- reference: decoding packet by packet with `np.frombuffer(datagram, packet_dtype)` (the obvious
  non-vectorised decoder), and zlib.crc32 alone over the same bytes (the floor of any decoder
  that checks CRCs);
- the whole ingest (decode, clock fits, resampling at 760 Hz) against the trial's duration.

    .venv/bin/python bench/bench_decode.py [--seconds 60]
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from fusion import capture_log, emulator, ingest, wire
from fusion.garment import load_garment
from fusion.samples import GarmentSamples


def synthetic(garment, seconds: float) -> GarmentSamples:
    rates = garment.rates_hz
    n_imu, n_ir = len(garment.imus), len(garment.ir_sensors)
    rng = np.random.default_rng(0)
    t = np.arange(int(seconds * rates["gyr"])) / rates["gyr"]
    arg = 2 * np.pi * rng.uniform(0.5, 3.0, (1, n_imu, 3)) * t[:, None, None] + rng.uniform(0, 6, (1, n_imu, 3))
    t_mag = np.floor(t * rates["mag"]) / rates["mag"]
    t_ir = np.arange(int(seconds * rates["ir"])) / rates["ir"]
    return GarmentSamples(t, 9.81 * np.sin(arg), np.cos(arg), 40 * np.sin(arg - 2 * np.pi * (t - t_mag)[:, None, None]),
                          np.ones((len(t), n_imu), bool), t_ir, 100 + 50 * np.sin(t_ir[:, None] + np.arange(n_ir)),
                          np.ones((len(t_ir), n_ir), bool))


def best_of(fn, repeat=3):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def per_packet_reference(log: capture_log.CaptureLog) -> int:
    """Packet-by-packet decode: header, size check, CRC, np.frombuffer with the packet dtype."""
    n_samples = 0
    for i in range(len(log)):
        d = log.datagram(i)
        if len(d) < wire.HEADER_SIZE + wire.CRC_SIZE:
            continue
        h = np.frombuffer(d, wire.HEADER_DTYPE, count=1)[0]
        if h["magic"] != wire.MAGIC or len(d) != wire.packet_size(int(h["n_imu"]), int(h["n_ir"]), int(h["n_samples"])):
            continue
        if zlib.crc32(d[:-4]) != int.from_bytes(d[-4:], "little"):
            continue
        pk = np.frombuffer(d, wire.packet_dtype(int(h["n_imu"]), int(h["n_ir"]), int(h["n_samples"])))[0]
        n_samples += len(pk["samples"]["imu"])
    return n_samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    garment = load_garment()
    samples = synthetic(garment, args.seconds)
    faults = emulator.Faults(loss=0.05, duplicate=0.02, reorder=0.05, corrupt=0.01, truncate=0.01)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "packets.bin"
        emulator.write_capture(samples, garment, path, rng=np.random.default_rng(1), host_offset_s=1.7e9,
                               faults=faults)
        log = capture_log.read_capture_log(path)
    layouts = wire.cpu_layouts(garment)
    mb = float(log.lengths.sum()) / 1e6
    t_dec, dec = best_of(lambda: wire.decode_buffer(log.buffer, log.offsets, log.lengths, layouts))
    t_ref, ref_samples = best_of(lambda: per_packet_reference(log), repeat=1)
    views = [memoryview(log.buffer)[o:o + n] for o, n in zip(log.offsets.tolist(), log.lengths.tolist())]
    t_crc, _ = best_of(lambda: [zlib.crc32(v) for v in views])
    t_read, _ = best_of(lambda: capture_log.parse_capture_log(log.buffer))
    t_ing, res = best_of(lambda: ingest.ingest(log, garment), repeat=1)
    n_dec = sum(len(s["t_cpu_us"]) for s in dec.samples.values())
    assert n_dec == ref_samples, (n_dec, ref_samples)
    print(json.dumps({
        "bench": "decode", "trial_seconds": args.seconds, "datagrams": len(log), "datagram_mb": mb,
        "samples_decoded": n_dec,
        "decode_mb_per_s": mb / t_dec, "decode_datagrams_per_s": len(log) / t_dec,
        "reference_per_packet_mb_per_s": mb / t_ref, "speedup_over_per_packet": t_ref / t_dec,
        "crc32_only_mb_per_s": mb / t_crc,
        "log_index_mb_per_s": mb / t_read,
        "ingest_s": t_ing, "ingest_real_time_factor": args.seconds / t_ing,
        "ingest_valid_fraction": res.report["valid_fraction"],
        "paper_link_mb_per_s": 27e6 / 8 / 1e6,
        "decode_over_paper_link": (mb / t_dec) / (27e6 / 8 / 1e6),
    }, indent=2))


if __name__ == "__main__":
    main()
