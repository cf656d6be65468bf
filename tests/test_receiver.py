"""Receiver on loopback (127.0.0.1 only): end to end with the emulator, fault counts, kill -9,
clean stop, allow list, garbage, socket overflow."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import interpolate

from fusion import capture_log, emulator, ingest, receiver, wire
from fusion.garment import load_garment
from gtcapture import cli
from gtcapture.camera import CameraIntrinsics
from gtcapture.layout import Session
from tests.synthetic import synthetic_samples

GARMENT = load_garment()
LAYOUTS = wire.cpu_layouts(GARMENT)
REPO = Path(__file__).resolve().parents[1]
# the wearable commands alone (gtcapture's full CLI imports every stage, slow to start)
RUN_WEARABLE = [sys.executable, "-c",
                "import sys, argparse; from gtcapture.cli import wearable as w; p = argparse.ArgumentParser(); "
                "w.register(p.add_subparsers(dest='command', required=True)); a = p.parse_args(); sys.exit(a.func(a))"]


def _start_receiver(out: Path, *extra) -> tuple[subprocess.Popen, tuple[str, int]]:
    proc = subprocess.Popen(RUN_WEARABLE + ["receive", "--port", "0", "--out", str(out), *extra], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()  # "receiving on 127.0.0.1:PORT into …"
    host, port = line.split()[2].split(":")
    return proc, (host, int(port))


BOTH_PATHS = pytest.mark.parametrize("batched", [True, False], ids=["recvmmsg", "recv_into"])


def _thread_receiver(path, batched=True, **kw):
    rx = receiver.Receiver(path, port=0, use_recvmmsg=batched, **kw)
    if batched and not rx.batched:
        pytest.skip("recvmmsg is not available on this platform")
    result = {}
    th = threading.Thread(target=lambda: result.update(rx.run(status_out=None)), daemon=True)
    th.start()
    return rx, th, result


def test_loopback_end_to_end_matches_truth(tmp_path):
    """emulator (CLI) → receiver (CLI) → ingest (CLI): signals match truth, clocks to < 1 ms."""
    session = Session.create(tmp_path / "s", {"cam0": CameraIntrinsics(512, 424, 365.0, 365.0, 256.0, 212.0)})
    trial = session.create_trial("walk")
    s = synthetic_samples(2.5)
    s.save(session.truth_dir / "walk" / "imu_samples.npz")
    rx, addr = _start_receiver(trial.packets_path, "--quiet", "--allow", "127.0.0.1")
    truth_path = tmp_path / "emulated.json"
    subprocess.run(RUN_WEARABLE + ["garment", "emulate", str(trial.path), "--to", f"{addr[0]}:{addr[1]}",
                                   "--truth-out", str(truth_path), "--seed", "3"], cwd=REPO, check=True,
                   capture_output=True, timeout=60)
    time.sleep(0.2)
    rx.send_signal(signal.SIGINT)
    out, _ = rx.communicate(timeout=20)
    assert rx.returncode == 0
    summary = json.loads(out)
    assert cli.main(["ingest", str(trial.path)]) == 0
    truth = json.loads(truth_path.read_text())
    rep = json.loads((trial.wearable_dir / "ingest_report.json").read_text())
    assert summary["packets_logged"] == rep["capture"]["records"] == rep["datagrams"]["ok"]
    assert summary["socket_drops"] == 0
    res = ingest.ingest(capture_log.read_capture_log(trial.packets_path), GARMENT)
    host_offset = truth["host_offset_s"]
    for cpu, layout in LAYOUTS.items():
        seg = truth["cpus"][str(cpu)][0]
        (fit,) = rep["cpus"][str(cpu)]["clock_fits"]
        clk = emulator.CpuClock(seg["offset_s"], seg["drift_ppm"], seg["t_ref_s"])
        cpu_s = clk.cpu_s(np.linspace(seg["t_start_s"], seg["t_end_s"], 50))
        fitted = fit["host_ref_s"] + (cpu_s - fit["cpu_ref_s"]) / (1 + fit["drift_ppm"] * 1e-6)
        assert np.abs(fitted - (clk.true_s(cpu_s) + host_offset)).max() < 1e-3
        ids = list(layout.imu_ids)
        v = res.samples.valid[:, ids].all(axis=1)
        assert v.mean() > 0.98
        cpu_at = fit["cpu_ref_s"] + (res.samples.t_s[v] - fit["host_ref_s"]) * (1 + fit["drift_ppm"] * 1e-6)
        want = interpolate.CubicSpline(s.t_s, s.gyr_radps[:, ids], axis=0)(clk.true_s(cpu_at))
        assert np.abs(res.samples.gyr_radps[v][:, ids] - want).max() < 1e-3


@BOTH_PATHS
def test_faults_over_loopback_are_counted_live_and_by_ingest(tmp_path, batched):
    s = synthetic_samples(2.0)
    faults = emulator.Faults(loss=0.05, duplicate=0.02, reorder=0.05, corrupt=0.01, truncate=0.01,
                             reboot_cpu=1, reboot_at_s=1.0, reboot_downtime_s=0.3)
    events, truth = emulator.cpu_packets(s, GARMENT, rng=np.random.default_rng(11), faults=faults)
    path = tmp_path / "packets.bin"
    rx, th, live = _thread_receiver(path, batched)
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    emulator.stream_events(events, rx.address)
    for junk in (b"", b"hello", os.urandom(3000)):
        sk.sendto(junk, rx.address)
    time.sleep(0.2)
    rx.stop()
    th.join(10)
    rep = ingest.ingest(capture_log.read_capture_log(path), GARMENT).report
    segs_all = [g for c in truth["cpus"].values() for g in c]
    assert live["packets_logged"] == len(events) + 3 == rep["capture"]["records"]
    assert live["malformed"] == 3 == rep["datagrams"]["malformed"]
    assert live["crc_failures"] == sum(len(g["corrupted_seqs"]) for g in segs_all) == rep["datagrams"]["crc"]
    assert live["truncated"] == sum(len(g["truncated_seqs"]) for g in segs_all) == rep["datagrams"]["truncated"]
    for cpu in LAYOUTS:
        segs, got, on_line = truth["cpus"][str(cpu)], rep["cpus"][str(cpu)], live["cpus"][str(cpu)]
        missing = sum(lo <= q <= hi for g, (lo, hi) in zip(segs, got["seq_ranges"])
                      for q in set(g["lost_seqs"]) | set(g["corrupted_seqs"]) | set(g["truncated_seqs"]))
        assert got["lost"] == on_line["lost"] == missing
        assert got["duplicates"] == on_line["duplicates"] == sum(g["duplicated"] for g in segs)
        assert got["reordered"] == on_line["reordered"] == sum(g["reordered"] for g in segs)
        assert got["boots"] == on_line["boots"] == len(segs)
        assert got["samples_recovered"] == sum(g["samples_delivered"] for g in segs)


def test_kill_9_keeps_every_logged_record(tmp_path):
    path = tmp_path / "packets.bin"
    proc, addr = _start_receiver(path, "--quiet")
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(5)
    sent, confirmed = [], 0
    try:
        for burst in range(40):
            for _ in range(100):
                d = len(sent).to_bytes(4, "little") + rng.bytes(int(rng.integers(0, 1500)))
                sent.append(d)
                sk.sendto(d, addr)
            if burst == 20:  # wait until the receiver has written everything so far, then keep going
                want = capture_log.FILE_HEADER.size + sum(capture_log.RECORD_HEADER.size + len(x) for x in sent)
                deadline = time.time() + 10
                while (not path.exists() or path.stat().st_size < want) and time.time() < deadline:
                    time.sleep(0.01)
                confirmed = len(sent)
        proc.send_signal(signal.SIGKILL)  # mid-stream: datagrams are still arriving
        proc.wait(10)
    finally:
        proc.kill()
        proc.communicate()
    log = capture_log.read_capture_log(path)
    got = [log.datagram(i) for i in range(len(log))]
    assert confirmed == 2100 and len(got) >= confirmed
    assert got == sent[:len(got)]  # every record intact, in order, nothing invented
    assert (log.torn_reason is None) == (log.torn_tail_bytes == 0)
    with capture_log.CaptureLogWriter(path) as w:  # a restarted receiver appends after them
        w.append(1.0, b"after restart")
    assert capture_log.read_capture_log(path).datagram(len(got)) == b"after restart"


def test_sigterm_stops_cleanly_with_a_summary(tmp_path):
    path = tmp_path / "packets.bin"
    proc, addr = _start_receiver(path)
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(200):
        sk.sendto(i.to_bytes(4, "little") * 100, addr)
    time.sleep(1.3)  # one status line
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0
    summary = json.loads(out)
    assert summary["packets_logged"] == 200 == len(capture_log.read_capture_log(path))
    assert summary["malformed"] == 200
    assert "pkt/s" in err and "Mbps" in err and "lost" in err


@BOTH_PATHS
def test_allow_list_refuses_and_never_logs_others(tmp_path, batched):
    rx, th, result = _thread_receiver(tmp_path / "refused.bin", batched, allow=["192.0.2.1"])  # TEST-NET-1
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(10):
        sk.sendto(b"not from the garment", rx.address)
    time.sleep(0.3)
    rx.stop()
    th.join(10)
    assert result["refused"] == 10 and result["refused_sources"] == {"127.0.0.1": 10}
    assert result["packets_logged"] == 0 and len(capture_log.read_capture_log(tmp_path / "refused.bin")) == 0


@BOTH_PATHS
def test_garbage_of_every_size_is_logged_exactly(tmp_path, batched):
    rng = np.random.default_rng(9)
    rx, th, result = _thread_receiver(tmp_path / "garbage.bin", batched, allow=["127.0.0.1"])
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    junk = [b"", b"GTWR", b"GTWR\x01" + bytes(40), rng.bytes(capture_log.MAX_DATAGRAM_BYTES)]
    junk += [rng.bytes(int(n)) for n in rng.integers(0, 3000, 200)]
    for d in junk:
        sk.sendto(d, rx.address)
        time.sleep(0.0005)
    time.sleep(0.3)
    rx.stop()
    th.join(10)
    log = capture_log.read_capture_log(tmp_path / "garbage.bin")
    assert [log.datagram(i) for i in range(len(log))] == junk
    assert result["malformed"] + result["truncated"] + result["crc_failures"] == len(junk)
    assert np.all(np.diff(log.t_host_s) >= 0) and log.t_host_s[-1] - log.t_host_s[0] < 5.0


@BOTH_PATHS
def test_socket_overflow_is_counted_not_grown(tmp_path, batched):
    rx = receiver.Receiver(tmp_path / "flood.bin", port=0, rcvbuf_bytes=64 * 1024, use_recvmmsg=batched)
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n_flood = 2000
    for _ in range(n_flood):  # nobody is reading yet: the kernel buffer overflows
        sk.sendto(bytes(1600), rx.address)
    result = {}
    th = threading.Thread(target=lambda: result.update(rx.run(status_out=None)), daemon=True)
    th.start()
    time.sleep(0.3)
    for _ in range(5):  # datagrams queued after the drops carry the kernel's drop counter
        sk.sendto(bytes(1600), rx.address)
    time.sleep(0.3)
    rx.stop()
    th.join(10)
    if not rx._ovfl:
        pytest.skip("SO_RXQ_OVFL not supported by this kernel")
    assert 0 < result["socket_drops"] < n_flood
    assert result["packets_logged"] + result["socket_drops"] == n_flood + 5


def test_live_counters_without_crc_checks_count_what_they_skipped():
    s = synthetic_samples(0.5)
    events, _ = emulator.cpu_packets(s, GARMENT, rng=np.random.default_rng(0))
    datagrams = [d for _, d in events][:40]
    bad = bytearray(datagrams[5])
    bad[100] ^= 1
    datagrams[5] = bytes(bad)
    buf = b"".join(datagrams)
    starts = np.cumsum([0] + [len(d) for d in datagrams[:-1]])
    lengths = [len(d) for d in datagrams]
    checked, skipped = receiver.LinkStats(), receiver.LinkStats()
    checked.observe_batch(buf, starts, lengths, [100.0] * 40)
    skipped.observe_batch(buf, starts, lengths, [100.0] * 40, check_crc=False)
    assert checked.crc_failures == 1 and checked.crc_unchecked == 0
    assert skipped.crc_failures == 0 and skipped.crc_unchecked == 40
    assert "unchecked" in receiver.status_line(skipped, 0.0, 0.0)
