"""`gtcapture garment emulate`, `gtcapture receive`, `gtcapture ingest`: the wearable link.

TRIAL is a trial directory (`SESSION/trials/<trial_id>`).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import signal
import sys
from pathlib import Path

import numpy as np

from fusion import capture_log, emulator, ingest, receiver
from fusion.garment import load_garment
from fusion.samples import GarmentSamples
from gtcapture import atomic
from gtcapture.errors import InputError
from gtcapture.layout import Trial


def register(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser("garment", help="the garment's side of the wearable link")
    gsub = g.add_subparsers(dest="garment_command", metavar="ACTION", required=True)
    e = gsub.add_parser("emulate", help="stream a simulated trial's samples over UDP as the garment's 9 CPUs")
    e.add_argument("trial", type=Path, help="trial directory; samples from SESSION/truth/<trial>/imu_samples.npz")
    e.add_argument("--to", required=True, metavar="HOST:PORT", help="receiver address")
    e.add_argument("--speed", type=float, default=1.0, help="send this many times faster than real time "
                   "(host time is then compressed by the same factor)")
    e.add_argument("--samples", type=Path, help="GarmentSamples .npz to send instead of the trial's truth")
    e.add_argument("--loss", type=float, default=0.0, help="probability a packet is lost")
    e.add_argument("--duplicate", type=float, default=0.0, help="probability a packet is sent twice")
    e.add_argument("--reorder", type=float, default=0.0, help="probability a packet is delayed past the next")
    e.add_argument("--corrupt", type=float, default=0.0, help="probability 1–4 bytes of a packet are changed")
    e.add_argument("--truncate", type=float, default=0.0, help="probability a packet is cut short")
    e.add_argument("--reboot-cpu", type=int, help="CPU that reboots (clock and sequence restart at 0)")
    e.add_argument("--reboot-at", type=float, default=1.0, metavar="S", help="reboot time after the first sample, s")
    e.add_argument("--reboot-downtime", type=float, default=0.5, metavar="S", help="boot time, s")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--truth-out", type=Path, help="write the clocks and faults applied (JSON) here")
    e.set_defaults(func=run_emulate)

    r = sub.add_parser("receive", help="log the garment's UDP datagrams to a crash-safe capture log")
    r.add_argument("--port", type=int, required=True)
    r.add_argument("--out", type=Path, required=True, help="capture log, e.g. TRIAL/wearable/packets.bin (appended)")
    r.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    r.add_argument("--allow", type=_address_list, help="comma-separated source addresses to log; others are "
                   "counted and dropped")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at SIGINT/SIGTERM)")
    r.add_argument("--rcvbuf", type=int, default=receiver.DEFAULT_RCVBUF_BYTES, metavar="BYTES",
                   help="socket receive buffer to ask for")
    r.add_argument("--quiet", action="store_true", help="no live status line")
    r.set_defaults(func=run_receive)

    i = sub.add_parser("ingest", help="decode, clock-sync and resample a trial's capture log")
    i.add_argument("trial", type=Path, help="trial directory")
    i.add_argument("--rate", type=float, metavar="HZ", help="grid rate (default the IMU rate, 760 Hz; e.g. 30)")
    i.add_argument("--max-gap-s", type=float, default=ingest.DEFAULT_MAX_GAP_S, metavar="S",
                   help="never interpolate across a longer interval between samples")
    i.add_argument("--method", choices=("cubic", "linear"), default="cubic", help="interpolation of acc/gyr/mag")
    i.set_defaults(func=run_ingest)


def _address_list(text: str) -> list[str]:
    items = [a.strip() for a in text.split(",") if a.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected ADDR[,ADDR...]")
    for item in items:  # checked before any socket or log is opened
        try:
            ipaddress.IPv4Address(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{item!r} is not an IPv4 address (the garment CPUs' addresses)") from None
    return items


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise InputError(f"--to must be HOST:PORT, got {text!r}")
    return host, int(port)


def run_emulate(args: argparse.Namespace) -> int:
    address = _host_port(args.to)
    if not args.speed > 0:
        raise InputError(f"--speed must be > 0, got {args.speed}")
    faults = emulator.Faults(args.loss, args.duplicate, args.reorder, args.corrupt, args.truncate,
                             args.reboot_cpu, args.reboot_at, args.reboot_downtime)
    if args.truth_out and Path(args.truth_out).exists():
        raise InputError("exists already; the truth of an earlier run is not replaced", source=str(args.truth_out))
    trial = Trial.open(args.trial)
    path = args.samples or trial.session.truth_dir / trial.trial_id / "imu_samples.npz"
    samples = GarmentSamples.load(path)
    events, truth = emulator.cpu_packets(samples, load_garment(), rng=np.random.default_rng(args.seed),
                                         faults=faults)
    if not events:
        raise InputError("no datagram left to send (every packet was dropped by the fault settings)", source=str(path))
    duration = (events[-1][0] - events[0][0]) / args.speed
    print(f"sending {len(events)} datagrams over {duration:.1f} s to {args.to}", file=sys.stderr)
    host_offset = emulator.stream_events(
        events, address, speed=args.speed,
        status=lambda i, n: print(f"\r{i}/{n} datagrams", end="", file=sys.stderr, flush=True))
    print(file=sys.stderr)
    truth.update(host_offset_s=host_offset, speed=args.speed)
    if args.truth_out:
        atomic.write_json(args.truth_out, truth)
    return 0


def run_receive(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0 s, got {args.duration}")
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must be 0–65535, got {args.port}")
    rx = receiver.Receiver(args.out, port=args.port, bind=args.bind, allow=args.allow, rcvbuf_bytes=args.rcvbuf)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: rx.stop())
    print(f"receiving on {rx.address[0]}:{rx.address[1]} into {args.out} (socket buffer {rx.rcvbuf_bytes} B)",
          file=sys.stderr, flush=True)
    summary = rx.run(status_out=None if args.quiet else sys.stderr, duration_s=args.duration)
    print(json.dumps(summary, indent=2))
    return 0


def run_ingest(args: argparse.Namespace) -> int:
    if args.rate is not None and not args.rate > 0:
        raise InputError(f"--rate must be > 0 Hz, got {args.rate}")
    if not args.max_gap_s > 0:
        raise InputError(f"--max-gap-s must be > 0 s, got {args.max_gap_s}")
    trial = Trial.open(args.trial)
    log = capture_log.read_capture_log(trial.packets_path)
    result = ingest.ingest(log, load_garment(), rate_hz=args.rate, max_gap_s=args.max_gap_s, method=args.method)
    result.samples.save(trial.imu_path)
    atomic.write_json(trial.ingest_report_path, result.report)
    trial.record_outputs("ingest", [trial.imu_path, trial.ingest_report_path], rate_hz=args.rate,
                         max_gap_s=args.max_gap_s, method=args.method)
    rep = result.report
    lost = {c: v["lost"] for c, v in rep["cpus"].items()}
    print(f"{rep['capture']['records']} records ({rep['capture']['torn_tail_bytes']} torn bytes), "
          f"datagrams {rep['datagrams']}, lost per CPU {lost}, valid {rep['valid_fraction']:.3f} "
          f"→ {trial.imu_path}", file=sys.stderr)
    return 0
