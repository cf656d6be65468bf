"""Soak test of the live chain on loopback: garment emulator → receiver → capture log → ingest.

For --minutes of wall time, trials of --trial-s seconds of garment data (the sine pattern of
fusion.emulator, every CPU on its own drifting clock) are sent back to back at --speed × the
garment's real rate (default 25×: ≈ 18,600 packets/s, ≈ 28 MB/s) to one long-running receiver
process (`gtcapture receive`), each trial with its own random faults: loss, duplication,
reordering, corruption, truncation, and a CPU reboot; in the middle trial the receiver is
restarted (SIGTERM, then a new process appending to the same log).  The next trial's packets
are made in a worker process while the current one is sent, and made again (deterministically,
from the seed) for the check, so that memory does not grow with the soak's length.

Then every trial's records (by their receive times) are ingested and checked against what was
sent: each intact datagram (its CPU, sequence number and CPU time) sent while a receiver was
listening must be in the log, ingest must recover every sample of the intact datagrams logged,
and its fault counts must equal the faults applied (in trials that lost no datagram on the way).
The receiver's resident memory (VmRSS) is read after its first trial of traffic and at its end,
per receiver process.

Reference in the same run: the garment's own packet rate (speed 1) and the rate achieved.

    .venv/bin/python bench/soak_studio.py [--minutes 10] [--speed 25] [--trial-s 20] [--keep DIR]

Prints one JSON object; exit status 1 when an intact sample was lost (`socket_drops` tells how
many datagrams the kernel dropped because the receiver fell behind) or the RSS grew > 5 %.
The log is deleted unless --keep (10 minutes at 25× is ≈ 17 GB).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from fusion import capture_log, emulator, ingest, receiver, wire
from fusion.garment import load_garment

REPO = Path(__file__).resolve().parents[1]
RECEIVER = [sys.executable, "-c",
            "import sys, argparse; from gtcapture.cli import wearable as w; p = argparse.ArgumentParser(); "
            "w.register(p.add_subparsers(dest='command', required=True)); a = p.parse_args(); sys.exit(a.func(a))"]
PAUSE_S = 0.5  # wall time between trials: their records are told apart by receive time
RSS_GROWTH_MAX = 0.05
HOST_OFFSET_S = 1.7e9  # the garment-time receive times are put on an epoch-like host clock


def make_trial(index: int, trial_s: float, seed: int) -> dict:
    """One trial's datagrams with random faults (runs in a worker process)."""
    garment = load_garment()
    rng = np.random.default_rng([seed, index])
    cpus = [c.id for c in garment.cpus]
    faults = emulator.Faults(loss=rng.uniform(0, 0.02), duplicate=rng.uniform(0, 0.02), reorder=rng.uniform(0, 0.03),
                             corrupt=rng.uniform(0, 0.005), truncate=rng.uniform(0, 0.005),
                             reboot_cpu=int(rng.choice(cpus)), reboot_at_s=float(rng.uniform(0.2, 0.8) * trial_s),
                             reboot_downtime_s=0.3)
    samples = emulator.sine_pattern(garment, trial_s, seed=index)
    events, truth = emulator.cpu_packets(samples, garment, rng=rng, faults=faults)
    return {"index": index, "events": events, "truth": truth}


def _intact(datagrams: list[bytes], layouts) -> dict[tuple[int, int, int], int]:
    """{(cpu, seq, t0_cpu_us): samples} of the intact datagrams among `datagrams` (a reboot restarts
    seq, the CPU time keeps the keys of two boots apart)."""
    dec = wire.decode_datagrams(datagrams, layouts)
    ok = np.flatnonzero(dec.status == wire.STATUS_OK)
    return dict(zip(zip(dec.cpu[ok].tolist(), dec.seq[ok].tolist(), dec.t0_cpu_us[ok].tolist()),
                    dec.n_samples[ok].tolist()))


class ReceiverProcess:
    """`gtcapture receive` in a subprocess; its RSS and its summary at the end."""

    def __init__(self, out: Path, port: int = 0, rcvbuf: int = receiver.DEFAULT_RCVBUF_BYTES):
        self.proc = subprocess.Popen(RECEIVER + ["receive", "--port", str(port), "--out", str(out), "--quiet",
                                                 "--rcvbuf", str(rcvbuf)],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stderr.readline()  # "receiving on 127.0.0.1:PORT into …"
        if not line.startswith("receiving on"):
            raise RuntimeError(f"receiver did not start: {line}{self.proc.stderr.read()}")
        host, port = line.split()[2].split(":")
        self.address = (host, int(port))
        self.t_listening = time.time()
        self.rss_kb: list[int] = []

    def rss(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError("no VmRSS")

    def stop(self) -> dict:
        self.rss_kb.append(self.rss())
        self.t_stop_asked = time.time()  # from here on its socket may close at any moment
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=120)
        return json.loads(out)


def soak(minutes: float, speed: float, trial_s: float, seed: int, log_path: Path, rcvbuf: int) -> dict:
    garment = load_garment()
    layouts = wire.cpu_layouts(garment)
    wall_per_trial = trial_s / speed + PAUSE_S
    n_trials = max(3, int(round(minutes * 60.0 / wall_per_trial)))
    restart_trial = n_trials // 2
    rx = ReceiverProcess(log_path, rcvbuf=rcvbuf)
    receivers, summaries, windows, trials = [rx], [], [], []
    with ProcessPoolExecutor(max_workers=1) as pool:
        nxt = pool.submit(make_trial, 0, trial_s, seed)
        for k in range(n_trials):
            trial = nxt.result()
            if k + 1 < n_trials:
                nxt = pool.submit(make_trial, k + 1, trial_s, seed)
            events = trial["events"]
            restart = None
            if k == restart_trial:  # restart the receiver part way through this trial's stream
                def restart_receiver():
                    time.sleep(0.4 * trial_s / speed)
                    summaries.append(receivers[-1].stop())
                    receivers.append(ReceiverProcess(log_path, port=receivers[-1].address[1], rcvbuf=rcvbuf))
                restart = threading.Thread(target=restart_receiver)
            t_start = time.time()
            if k == 1 or (k == restart_trial + 1):
                receivers[-1].rss_kb.append(receivers[-1].rss())  # after its first trial of traffic
            if restart is not None:
                restart.start()
            sent_at = _send(events, rx.address, speed)  # the restarted receiver listens on the same port
            if restart is not None:
                restart.join()
                windows.append((receivers[-2].t_stop_asked, receivers[-1].t_listening))
            t_end = time.time()
            # only what the check cannot remake (make_trial is deterministic): memory stays flat here too
            trials.append({"index": k, "t_start": t_start, "t_end": t_end, "sent_at": sent_at})
            del trial, events
            time.sleep(PAUSE_S)
    summaries.append(receivers[-1].stop())
    return check(trials, log_path, layouts, garment, windows, receivers, summaries, speed, trial_s, seed)


def _send(events, address, speed: float) -> np.ndarray:
    """Send (fusion.emulator.stream_events); returns each datagram's wall send time."""
    sent_at = np.zeros(len(events))
    emulator.stream_events(events, address, speed=speed, sent_at=sent_at)
    return sent_at


def _garment_time_log(part: capture_log.CaptureLog, events, sent_at: np.ndarray, speed: float,
                      host_offset_s: float) -> capture_log.CaptureLog:
    """The trial's records with receive times on the garment's time scale: a record of the datagram
    sent at wall time w (scheduled at garment time t) and received at wall time r gets
    host_offset_s + t + (r − w)·speed, so the sender's lag on a busy machine is not taken for a clock
    error, while the link's own delay (scaled as the stream is) stays in."""
    pending: dict[bytes, list[int]] = {}
    for i, (_, d) in enumerate(events):
        pending.setdefault(d, []).append(i)
    t_host = np.empty(len(part))
    for k in range(len(part)):
        i = pending[bytes(part.datagram(k))].pop(0)  # copies of one datagram arrive in the order sent
        t_host[k] = host_offset_s + events[i][0] + (part.t_host_s[k] - sent_at[i]) * speed
    return capture_log.CaptureLog(part.path, part.buffer, part.offsets, part.lengths, t_host, 0, None)


def check(trials, log_path, layouts, garment, windows, receivers, summaries, speed, trial_s, seed) -> dict:
    log = capture_log.read_capture_log(log_path)
    totals = {k: 0 for k in ("datagrams_sent", "datagrams_logged", "intact_sent", "intact_logged",
                             "intact_lost_to_restart",
                             "intact_lost", "samples_intact_logged", "samples_recovered", "lost", "duplicates",
                             "reordered", "crc", "truncated", "reboots", "host_clock_steps", "sender_lag_max_s",
                             "cut_to_malformed")}
    mismatches, unrecovered, per_trial = [], [], []
    applied = {k: 0 for k in ("lost", "corrupted", "truncated", "duplicated", "reordered", "reboots")}
    for tr in trials:
        tr.update(make_trial(tr["index"], trial_s, seed))  # the same datagrams and truth, made again
        sel = np.flatnonzero((log.t_host_s >= tr["t_start"]) & (log.t_host_s <= tr["t_end"] + PAUSE_S / 2))
        part = capture_log.CaptureLog(log.path, log.buffer, log.offsets[sel], log.lengths[sel], log.t_host_s[sel], 0,
                                      None)
        datagrams = [d for _, d in tr["events"]]
        sent = _intact(datagrams, layouts)
        logged = _intact([part.datagram(i) for i in range(len(part))], layouts)
        dec = wire.decode_datagrams(datagrams, layouts)
        sent_time = {(int(c), int(s), int(t)): float(w) for c, s, t, w, st in
                     zip(dec.cpu, dec.seq, dec.t0_cpu_us, tr["sent_at"], dec.status) if st == wire.STATUS_OK}
        missing = set(sent) - set(logged)
        in_restart = {m for m in missing if any(a <= sent_time[m] <= b for a, b in windows)}
        totals["datagrams_sent"] += len(datagrams)
        totals["datagrams_logged"] += len(part)
        totals["intact_sent"] += len(sent)
        totals["intact_logged"] += len(logged)
        totals["intact_lost_to_restart"] += len(in_restart)
        totals["intact_lost"] += len(missing - in_restart)
        totals["samples_intact_logged"] += sum(logged.values())
        lag = tr["sent_at"] - (tr["sent_at"][0] + (np.array([t for t, _ in tr["events"]]) - tr["events"][0][0]) / speed)
        totals["sender_lag_max_s"] = max(totals["sender_lag_max_s"], float(lag.max()))
        rep = ingest.ingest(_garment_time_log(part, tr["events"], tr["sent_at"], speed, HOST_OFFSET_S), garment).report
        truth = tr["truth"]["cpus"]
        exact = not missing  # a datagram lost on the way takes its duplicate or reorder with it
        per_trial.append({"trial": tr["index"], "intact_missing": len(missing), "in_restart": len(in_restart)})
        recovered = sum(got.get("samples_recovered", 0) for got in rep["cpus"].values())
        if recovered != sum(logged.values()):
            unrecovered.append({"trial": tr["index"], "logged": sum(logged.values()), "recovered": recovered,
                                **{c: {k: got.get(k) for k in ("outliers_rejected", "overlapping_samples_dropped",
                                                               "late_flagged", "boots", "clock_steps")}
                                   for c, got in rep["cpus"].items()}})
        # a datagram cut within its header and CRC cannot be told apart from junk: it counts as malformed
        cut = sum(len(g["truncated_seqs"]) for segs in truth.values() for g in segs)
        if exact and rep["datagrams"]["truncated"] + rep["datagrams"]["malformed"] != cut:
            mismatches.append({"trial": tr["index"], "truncated+malformed": rep["datagrams"]["truncated"]
                               + rep["datagrams"]["malformed"], "applied": cut})
        totals["cut_to_malformed"] += rep["datagrams"]["malformed"]
        for cpu, got in rep["cpus"].items():
            segs = truth[cpu]
            for g in segs:
                for key in ("lost_seqs", "corrupted_seqs", "truncated_seqs"):
                    applied[key.removesuffix("_seqs")] += len(g[key])
                applied["duplicated"] += g["duplicated"]
                applied["reordered"] += g["reordered"]
            applied["reboots"] += len(segs) - 1
            totals["samples_recovered"] += got.get("samples_recovered", 0)
            want = {"duplicates": sum(g["duplicated"] for g in segs), "reordered": sum(g["reordered"] for g in segs),
                    "crc_failures": sum(len(g["corrupted_seqs"]) for g in segs)}
            for key, v in want.items():
                if got[key] != v and exact:
                    mismatches.append({"trial": tr["index"], "cpu": cpu, key: got[key], "applied": v})
            totals["lost"] += got["lost"]
            totals["duplicates"] += got["duplicates"]
            totals["reordered"] += got["reordered"]
            totals["crc"] += got["crc_failures"]
            totals["truncated"] += got["truncated"]
            totals["reboots"] += got["boots"] - 1
            totals["host_clock_steps"] += len(got["clock_steps"])
        del tr["events"], tr["truth"]
    wall = trials[-1]["t_end"] - trials[0]["t_start"]
    garment_pps = totals["datagrams_sent"] / (len(trials) * trial_s)
    rss = [{"start_kB": r.rss_kb[0], "end_kB": r.rss_kb[-1], "growth": r.rss_kb[-1] / r.rss_kb[0] - 1.0}
           for r in receivers]
    return {
        "trials": len(trials), "trial_s": trial_s, "speed": speed, "wall_s": wall,
        "packets_per_s": {"garment": garment_pps, "target": garment_pps * speed,
                          "achieved": totals["datagrams_sent"] / (wall - len(trials) * PAUSE_S)},
        "log_bytes": int(log_path.stat().st_size), "faults_applied": applied, "receiver_restarts": len(windows),
        "counted_by_ingest": {k: totals.pop(k) for k in ("lost", "duplicates", "reordered", "crc", "truncated",
                                                         "reboots")},
        **totals,
        "samples_unrecovered": totals["samples_intact_logged"] - totals["samples_recovered"],
        # the kernel's count of datagrams it dropped because the receiver's socket buffer was full
        "socket_drops": sum(s["socket_drops"] for s in summaries),
        "fault_count_mismatches": mismatches, "unrecovered": unrecovered,
        "lost_per_trial": [t for t in per_trial if t["intact_missing"]], "receiver_restart_windows_s": [[a, b] for a, b in windows],
        "receiver_rss": rss, "receiver_summaries": [{k: s[k] for k in ("packets_logged", "crc_failures", "truncated",
                                                                        "socket_drops")} for s in summaries],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="wall time of sending, min (default 10)")
    ap.add_argument("--speed", type=float, default=25.0, help="times the garment's packet rate (default 25)")
    ap.add_argument("--trial-s", type=float, default=20.0, help="garment seconds per trial (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, help="keep the capture log in this new directory")
    ap.add_argument("--rcvbuf", type=int, default=receiver.DEFAULT_RCVBUF_BYTES, metavar="BYTES",
                    help="the receiver's socket buffer (default its own, 64 MiB)")
    args = ap.parse_args()
    if not args.minutes > 0 or not args.speed > 0 or not args.trial_s > 2:
        ap.error("--minutes and --speed must be > 0, --trial-s > 2")
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=False)
        out = soak(args.minutes, args.speed, args.trial_s, args.seed, args.keep / "packets.bin", args.rcvbuf)
    else:
        with tempfile.TemporaryDirectory(prefix="soak-") as d:
            out = soak(args.minutes, args.speed, args.trial_s, args.seed, Path(d) / "packets.bin", args.rcvbuf)
    out["ok"] = (out["intact_lost"] == 0 and out["samples_unrecovered"] == 0
                 and all(r["growth"] <= RSS_GROWTH_MAX for r in out["receiver_rss"]))
    print(json.dumps(out, indent=1))
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
