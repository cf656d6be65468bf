"""The receiver and the writing stages on a full or read-only disk (a small tmpfs mounted by the
test): a clear error, what was written before intact, no half-written file under a final name."""

import errno
import hashlib
import os
import shutil
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from fusion import capture_log, receiver
from gtcapture.cli import main


def _mount_tmpfs(where: Path, size: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], check=True,
                       capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"cannot mount a small tmpfs here (needs root and mount(8)): {getattr(e, 'stderr', e)}")


@pytest.fixture
def small_disk(tmp_path):
    """A factory: small_disk(size) → a fresh tmpfs of that size (unmounted afterwards)."""
    mounts = []

    def make(size: str) -> Path:
        where = tmp_path / f"disk{len(mounts)}"
        _mount_tmpfs(where, size)
        mounts.append(where)
        return where

    yield make
    for m in mounts:
        subprocess.run(["umount", "-l", str(m)], check=False)


def _fill(disk: Path) -> None:
    """Take every free byte of the filesystem."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        for size in (1 << 16, 1 << 10, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError as e:
                assert e.errno == errno.ENOSPC
    finally:
        os.close(fd)


def _remount_read_only(disk: Path) -> None:
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith("filler")}


def _temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob(".*.tmp")]


def _send_until_stopped(address, stop: threading.Event, sent: list[bytes]) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(0)
    while not stop.is_set():
        d = rng.integers(0, 256, int(rng.integers(200, 1200)), dtype=np.uint8).tobytes()
        s.sendto(d, address)
        sent.append(d)
    s.close()


@pytest.mark.parametrize("batched", [True, False], ids=["recvmmsg", "recv_into"])
def test_receiver_on_a_filling_disk_stops_with_whole_records(small_disk, batched):
    disk = small_disk("192k")
    path = disk / "packets.bin"
    with capture_log.CaptureLogWriter(path) as w:  # an earlier recording in the same log
        for i in range(20):
            w.append(100.0 + i, bytes([i]) * 300)
    before = path.read_bytes()
    rx = receiver.Receiver(path, port=0, use_recvmmsg=batched)
    stop, sent, outcome = threading.Event(), [], {}

    def receive():
        try:
            rx.run(status_out=None, duration_s=30.0)
        except OSError as e:
            outcome["error"] = e

    th = threading.Thread(target=receive)
    th.start()
    sender = threading.Thread(target=_send_until_stopped, args=(rx.address, stop, sent))
    sender.start()
    th.join(60)
    stop.set()
    sender.join()
    err = outcome.get("error")
    assert err is not None and err.errno == errno.ENOSPC
    assert "whole records" in str(err) and str(path) in str(err)
    log = capture_log.read_capture_log(path)
    assert log.torn_tail_bytes == 0  # cut back to the last whole record
    assert path.read_bytes()[:len(before)] == before  # the earlier recording intact
    got = [log.datagram(i) for i in range(len(log))]
    assert got[:20] == [bytes([i]) * 300 for i in range(20)]
    assert len(got) > 40 and got[20:] == sent[:len(got) - 20]  # loopback keeps order; nothing invented


def test_a_new_capture_log_that_cannot_hold_its_header_is_not_left_behind(small_disk):
    disk = small_disk("64k")
    _fill(disk)
    with pytest.raises(OSError):
        capture_log.CaptureLogWriter(disk / "packets.bin")
    assert not (disk / "packets.bin").exists()


def test_receive_on_a_read_only_disk_is_a_clear_error(small_disk, capsys):
    disk = small_disk("64k")
    _remount_read_only(disk)
    assert main(["receive", "--port", "0", "--out", str(disk / "packets.bin"), "--duration", "1"]) == 2
    assert "Read-only file system" in capsys.readouterr().err
    assert not (disk / "packets.bin").exists()


@pytest.fixture(scope="module")
def fused_session(tmp_path_factory):
    """A short simulated IMU-only session, ingested and fused (on the ordinary disk)."""
    out = tmp_path_factory.mktemp("disk") / "s"
    assert main(["simulate", str(out), "--motion", "lower-arms", "--seconds", "6", "--no-depth", "--quiet"]) == 0
    trial = out / "trials" / "lower-arms-01"
    assert main(["ingest", str(trial), "--rate", "100"]) == 0
    assert main(["fuse", str(trial)]) == 0
    return out


STAGES = [  # (argv with {s} = the session, {t} = its trial, {d} = the disk)
    ["ingest", "{t}", "--rate", "100"],
    ["fuse", "{t}"],
    ["evaluate", "{t}", "--no-rrd", "--ground-truth", "truth"],
    ["bvh", "{s}/truth/lower-arms-01/motion.bvh", "--positions", "{d}/positions.csv"],
    ["simulate", "{d}/new", "--motion", "lower-arms", "--seconds", "4", "--no-depth", "--quiet"],
    ["import-depth", "{s}", "--camera", "cam0", "--into", "background", "{d}/frame.png"],
]


@pytest.mark.parametrize("state, message", [("full", "No space left on device"), ("read-only", "Read-only file system")])
def test_every_writing_stage_on_a_full_or_read_only_disk(small_disk, fused_session, capsys, state, message):
    import cv2

    disk = small_disk("48m")
    session = disk / "s"
    shutil.copytree(fused_session, session)
    cv2.imwrite(str(disk / "frame.png"), np.full((424, 512), 1500, np.uint16))
    if state == "full":
        _fill(disk)
    else:
        _remount_read_only(disk)
    before = _snapshot(disk)
    names = {"s": str(session), "t": str(session / "trials" / "lower-arms-01"), "d": str(disk)}
    for argv in STAGES:
        argv = [a.format(**names) for a in argv]
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err, (argv, err)
        # nothing that was there changed, nothing half-written stays (under its name or as a temporary)
        after = _snapshot(disk)
        assert {k: v for k, v in after.items() if k in before} == before, argv
        assert not _temporaries(disk), argv
        for new in set(after) - set(before):
            assert (disk / new).stat().st_size > 0 or new.endswith(".lock"), (argv, new)
    assert not (disk / "positions.csv").exists()
    os.sync()
