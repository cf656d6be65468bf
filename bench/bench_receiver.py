"""Receiver throughput on loopback: the highest rate of ≈1600-byte datagrams it logs to disk with
zero loss for a whole run, as a ratio to the paper's link (27 Mbps ≈ 2,100 packets/s).

The datagrams are real garment packets (CPU 0: 20 samples, 1592 bytes, the largest the wire
format makes) with consecutive sequence numbers and valid CRCs, so the receiver does all its
per-packet work (header, size and CRC checks, sequence tracking) as in a recording.

Reference measured in the same run: a bare Python `recv_into` loop (same socket buffer, no
logging, no statistics) and the receiver itself, each draining a flood from the same sender
(packets/s received while the sender sends as fast as it can).  Also the receiver's resident
memory before and after the runs (it must not grow with traffic).

    .venv/bin/python bench/bench_receiver.py [--seconds 10] [--ratios 25,50,75,100]
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from fusion import wire
from fusion.garment import load_garment

REPO = Path(__file__).resolve().parents[1]
PAPER_PACKETS_PER_S = 27e6 / (1600 * 8)  # the paper's 27 Mbps in 1600-byte payloads ≈ 2,109/s
RECEIVER = [sys.executable, "-c",
            "import sys, argparse; from gtcapture.cli import wearable as w; p = argparse.ArgumentParser(); "
            "w.register(p.add_subparsers(dest='command', required=True)); a = p.parse_args(); sys.exit(a.func(a))"]


def template_packet() -> bytearray:
    layout = wire.cpu_layouts(load_garment())[0]
    k = layout.samples_per_packet
    rng = np.random.default_rng(0)
    (pk,) = wire.encode_packets(layout, 0, np.arange(k, dtype=np.int64) * 1316, np.ones(k, np.uint16),
                                rng.normal(size=(k, layout.n_imu, 3, 3)).astype(np.float32))
    return bytearray(pk)


DATAGRAM_BYTES = len(template_packet())


class PacketMaker:
    """Consecutive packets of CPU 0: sequence number and CRC rewritten in place."""

    def __init__(self):
        self.buf = template_packet()
        self.view = memoryview(self.buf)
        self.seq = 0

    def next(self) -> bytearray:
        struct.pack_into("<I", self.buf, 8, self.seq & 0xFFFFFFFF)
        struct.pack_into("<I", self.buf, len(self.buf) - 4, zlib.crc32(self.view[:-4]))
        self.seq += 1
        return self.buf


def send_paced(address, rate_hz: float, seconds: float, out) -> None:
    """Send `rate_hz` datagrams/s for `seconds`, in 1-ms slots; put the number sent on `out`."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    maker = PacketMaker()
    start = time.perf_counter()
    sent = 0
    while True:
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            break
        due = int(rate_hz * min(elapsed + 0.001, seconds))
        while sent < due:
            sock.sendto(maker.next(), address)
            sent += 1
        time.sleep(max(0.0, start + elapsed + 0.001 - time.perf_counter()))
    out.put(sent)


def send_flood(address, seconds: float, out) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    maker = PacketMaker()
    end = time.perf_counter() + seconds
    sent = 0
    while time.perf_counter() < end:
        for _ in range(100):
            sock.sendto(maker.next(), address)
        sent += 100
    out.put(sent)


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def start_receiver(out_path: Path):
    proc = subprocess.Popen(RECEIVER + ["receive", "--port", "0", "--out", str(out_path), "--quiet"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host, port = proc.stderr.readline().split()[2].split(":")
    return proc, (host, int(port))


def stop_receiver(proc) -> dict:
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    return json.loads(out)


def run_sender(target, *args) -> int:
    q = mp.Queue()
    p = mp.Process(target=target, args=(*args, q))
    p.start()
    sent = q.get()
    p.join()
    return sent


def receiver_at_rate(tmp: Path, rate: float, seconds: float) -> dict:
    path = tmp / f"rate_{int(rate)}.bin"
    proc, addr = start_receiver(path)
    time.sleep(0.3)
    rss0 = rss_kib(proc.pid)
    sent = run_sender(send_paced, addr, rate, seconds)
    time.sleep(0.5)
    rss1 = rss_kib(proc.pid)
    summary = stop_receiver(proc)
    size = path.stat().st_size
    path.unlink()
    return {"target_packets_per_s": rate, "sent": sent, "sent_per_s": sent / seconds,
            "logged": summary["packets_logged"], "socket_drops": summary["socket_drops"],
            "receiver_counted_lost": sum(c["lost"] for c in summary["cpus"].values()),
            "receiver_crc_failures": summary["crc_failures"],
            "lost": sent - summary["packets_logged"], "log_bytes": size, "rss_kib_before": rss0,
            "rss_kib_after": rss1, "rcvbuf_bytes": summary["rcvbuf_bytes"]}


def bare_loop(port_out, seconds: float, rcvbuf: int, out) -> None:
    """The reference: a bare recv_into loop, nothing else."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    port_out.put(sock.getsockname()[1])
    buf = bytearray(65536)
    n = 0
    try:
        sock.recv_into(buf)
        n = 1
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            sock.recv_into(buf)
            n += 1
    except TimeoutError:
        pass
    out.put((n, time.perf_counter() - t0))


def flood_rates(tmp: Path, seconds: float, rcvbuf: int) -> dict:
    # the bare loop
    q_port, q_res, q_sent = mp.Queue(), mp.Queue(), mp.Queue()
    rx = mp.Process(target=bare_loop, args=(q_port, seconds, rcvbuf, q_res))
    rx.start()
    port = q_port.get()
    tx = mp.Process(target=send_flood, args=(("127.0.0.1", port), seconds + 0.5, q_sent))
    tx.start()
    n, dt = q_res.get()
    tx.join()
    rx.join()
    bare = n / dt
    # the receiver (logging to disk, statistics, CRC checks)
    proc, addr = start_receiver(tmp / "flood.bin")
    time.sleep(0.3)
    t0 = time.perf_counter()
    sent = run_sender(send_flood, addr, seconds)
    dt = time.perf_counter() - t0
    summary = stop_receiver(proc)
    (tmp / "flood.bin").unlink()
    return {"bare_recv_into_packets_per_s": bare, "receiver_packets_per_s": summary["packets_logged"] / dt,
            "receiver_flood_sent": sent, "receiver_flood_socket_drops": summary["socket_drops"],
            "receiver_over_bare": summary["packets_logged"] / dt / bare}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--ratios", default="25,35,50,70,100", help="rates to try, as multiples of the paper's rate")
    ap.add_argument("--dir", type=Path, help="directory for the logs (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        tmp = Path(d)
        runs, best = [], 0.0
        for ratio in (float(r) for r in args.ratios.split(",")):
            r = receiver_at_rate(tmp, ratio * PAPER_PACKETS_PER_S, args.seconds)
            r["ratio_to_paper"] = ratio
            runs.append(r)
            if r["lost"] != 0 or r["sent_per_s"] < 0.99 * r["target_packets_per_s"]:
                break
            best = ratio
        flood = flood_rates(tmp, 3.0, runs[0]["rcvbuf_bytes"] // 2)
    print(json.dumps({
        "bench": "receiver", "datagram_bytes": DATAGRAM_BYTES, "seconds_per_run": args.seconds,
        "paper_packets_per_s": PAPER_PACKETS_PER_S,
        "zero_loss_ratio_to_paper": best, "zero_loss_packets_per_s": best * PAPER_PACKETS_PER_S,
        "goal_ratio": 25, "runs": runs, "flood": flood, "cpus": os.cpu_count(),
        "load_avg": os.getloadavg(),
    }, indent=2))


if __name__ == "__main__":
    main()
