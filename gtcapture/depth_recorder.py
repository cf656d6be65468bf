"""Live depth capture into the layout: a capture thread and a writer thread per camera.

The capture thread only waits for the device's next frame, stamps it with the host clock the
moment it arrives (time.time(), Unix seconds) beside the device's own timestamp, and hands it to
the writer through a bounded queue.  When the queue is full (the disk is slower than the camera)
the frame is dropped and counted: capture never waits for the disk, and the frame numbers keep
counting arrivals, so each drop is also a gap in frames.csv's frame column.  Frames the device
itself lost (USB bandwidth, a busy host) never arrive; they are counted from the device clock:
a step of k frame periods between two arrivals is k − 1 lost frames.

The writer thread writes each frame as an atomic PNG (DepthStream.write_frame) and then appends
its row to the stream's journal, ``frames.journal.csv`` (frame,t_device_s,t_host_s), with one
`os.write` per row.  A frame is finished when its row is in the journal: after a kill, every
finished frame's PNG is whole (atomic rename) and listed.  `finish_stream` turns the journal into
frames.csv — at a clean stop, and after a crash (`gtcapture record … --recover`) — keeping
the complete rows whose PNG exists and dropping a torn last row.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from gtcapture.depth_devices import DepthDevice
from gtcapture.errors import FormatError
from gtcapture.layout import FRAMES_CSV_COLUMNS, DepthStream

JOURNAL = "frames.journal.csv"
QUEUE_FRAMES = 60  # 2 s of a 30 Hz camera, ≈ 26 MB of 512×424 frames
READ_TIMEOUT_S = 0.25


def journal_path(stream: DepthStream) -> Path:
    return stream.path / JOURNAL


@dataclass
class CameraCounters:
    """Per camera: frames that arrived, were written, were dropped (queue full), were lost by the
    device before arriving (from its clock); PNG bytes written; host arrival time of the first and
    last frame (s); the writer's error, if it failed."""

    arrived: int = 0
    written: int = 0
    dropped: int = 0
    device_lost: int = 0
    bytes_written: int = 0
    first_t_host_s: float | None = None
    last_t_host_s: float | None = None
    error: str | None = None

    @property
    def fps(self) -> float:
        """Arrival rate over the recording, frames/s (0 with fewer than two frames)."""
        if self.arrived < 2 or self.last_t_host_s == self.first_t_host_s:
            return 0.0
        return (self.arrived - 1) / (self.last_t_host_s - self.first_t_host_s)


@dataclass
class CameraRecorder:
    """One camera: its device, the stream it records into, the queue between its two threads."""

    camera: str
    device: DepthDevice
    stream: DepthStream
    queue_frames: int = QUEUE_FRAMES
    counters: CameraCounters = field(default_factory=CameraCounters)

    def __post_init__(self):
        self._queue: queue.Queue = queue.Queue(maxsize=self.queue_frames)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._capture, name=f"capture-{self.camera}", daemon=True),
                         threading.Thread(target=self._write, name=f"write-{self.camera}", daemon=True)]

    def check_empty(self) -> None:
        """Raise FileExistsError if the stream already holds (part of) a recording."""
        if journal_path(self.stream).exists() or self.stream.frames_path.exists() or \
                (self.stream.depth_dir.is_dir() and any(self.stream.depth_dir.iterdir())):
            raise FileExistsError(f"{self.stream.path} already holds a recording (a killed one is finished "
                                  f"with --recover); record into a new one")

    def start(self) -> None:
        self.check_empty()
        self.stream.depth_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(journal_path(self.stream), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        os.write(fd, (",".join(FRAMES_CSV_COLUMNS) + "\n").encode())
        os.close(fd)
        self.device.start()
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()

    @property
    def done(self) -> bool:
        return not any(t.is_alive() for t in self._threads)

    def join(self) -> None:
        for t in self._threads:
            t.join()

    def _capture(self) -> None:
        last_t_device_s = None
        try:
            while not self._stop.is_set() and not self.device.finished:
                got = self.device.read(READ_TIMEOUT_S)
                if got is None:
                    continue
                t_host_s = time.time()
                depth_mm, t_device_s = got
                if last_t_device_s is not None:
                    self.counters.device_lost += max(0, round((t_device_s - last_t_device_s) / self.device.period_s) - 1)
                last_t_device_s = t_device_s
                index = self.counters.arrived
                if index == 0:
                    self.counters.first_t_host_s = t_host_s
                self.counters.last_t_host_s = t_host_s
                self.counters.arrived += 1
                try:
                    self._queue.put_nowait((index, depth_mm, t_device_s, t_host_s))
                except queue.Full:
                    self.counters.dropped += 1
        finally:
            self.device.stop()
            self._queue.put(None)

    def _write(self) -> None:
        fd = os.open(journal_path(self.stream), os.O_WRONLY | os.O_APPEND)
        try:
            while (item := self._queue.get()) is not None:
                if self.counters.error is not None:
                    continue  # keep draining so the capture thread never blocks on a full queue
                index, depth_mm, t_device_s, t_host_s = item
                try:
                    self.stream.write_frame(index, depth_mm, t_device_s, t_host_s)
                    os.write(fd, f"{index},{t_device_s!r},{t_host_s!r}\n".encode())
                except Exception as e:  # noqa: BLE001 — reported in the summary and stops the recording
                    self.counters.error = f"{type(e).__name__}: {e}"
                    self._stop.set()
                    continue
                self.counters.written += 1
                self.counters.bytes_written += self.stream.frame_path(index).stat().st_size
        finally:
            os.close(fd)


@dataclass(frozen=True)
class Finished:
    """What `finish_stream` kept: frames listed in frames.csv, a torn last journal row dropped,
    journal rows whose PNG is missing, PNGs on disk without a journal row (not listed)."""

    frames: int
    torn_rows: int
    missing_pngs: int
    unlisted_pngs: int


def finish_stream(stream: DepthStream) -> Finished:
    """Write frames.csv from the stream's journal and remove the journal (see the module docstring).

    Raises FileNotFoundError when there is no journal and FormatError for a journal whose header
    or a row other than the last is malformed."""
    path = journal_path(stream)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no recording journal to finish")
    lines = path.read_bytes().split(b"\n")
    if lines[0].decode(errors="replace") != ",".join(FRAMES_CSV_COLUMNS):
        raise FormatError(f"journal header must be {','.join(FRAMES_CSV_COLUMNS)}", source=str(path), line=1)
    torn = 0
    if lines[-1]:  # no final newline: the writer was killed inside os.write
        lines, torn = lines[:-1], 1
    rows, missing = [], 0
    for line_no, line in enumerate(lines[1:], start=2):
        if not line:
            continue
        try:
            cells = line.decode().split(",")
            row = (int(cells[0]), float(cells[1]), float(cells[2]))
        except (ValueError, IndexError, UnicodeDecodeError):
            raise FormatError(f"bad journal row {line!r}", source=str(path), line=line_no) from None
        if stream.frame_path(row[0]).is_file():
            rows.append(row)
        else:
            missing += 1
    listing = DepthStream(stream.path, stream.intrinsics)  # lists the journal's rows only
    for row in rows:
        listing.note_frame(*row)
    listing.close()
    listed = {r[0] for r in rows}
    unlisted = sum(1 for p in stream.depth_dir.glob("*.png") if int(p.stem) not in listed) \
        if stream.depth_dir.is_dir() else 0
    for tmp in stream.depth_dir.glob(".*.tmp") if stream.depth_dir.is_dir() else ():
        tmp.unlink()  # an atomic write cut short: never a frame
    path.unlink()
    return Finished(len(rows), torn, missing, unlisted)


class Recorder:
    """Records several cameras at once until stopped, every device finished, or a duration."""

    def __init__(self, cameras: list[CameraRecorder]):
        self.cameras = cameras
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask every camera to stop (safe from a signal handler)."""
        self._stop.set()

    def run(self, *, duration_s: float | None = None, status_out: TextIO | None = None,
            status_every_s: float = 1.0) -> dict:
        """Capture until stop(), duration_s, every device finished or a writer error; then drain the
        queues, finish every stream and return the summary (per camera counters and Finished)."""
        for cam in self.cameras:
            cam.check_empty()
        started = time.monotonic()
        running: list[CameraRecorder] = []
        last_t, last = started, [(0, 0) for _ in self.cameras]
        rates: dict[str, float] = {}
        try:
            for cam in self.cameras:
                cam.start()
                running.append(cam)
            while not self._stop.is_set() and not all(c.done for c in self.cameras):
                self._stop.wait(min(status_every_s, 0.1))
                now = time.monotonic()
                if duration_s is not None and now - started >= duration_s:
                    break
                if any(c.counters.error for c in self.cameras):
                    break
                if now - last_t >= status_every_s:
                    now_counts = [(c.counters.arrived, c.counters.bytes_written) for c in self.cameras]
                    dt = now - last_t
                    for c, (a0, _), (a1, _) in zip(self.cameras, last, now_counts):
                        rates[c.camera] = (a1 - a0) / dt
                    mbps = sum(b1 - b0 for (_, b0), (_, b1) in zip(last, now_counts)) / dt / 1e6
                    if status_out is not None:
                        print("\r" + status_line(self.cameras, rates, mbps), end="", file=status_out, flush=True)
                    last_t, last = now, now_counts
        finally:
            for cam in running:
                cam.stop()
            for cam in running:
                cam.join()
            if status_out is not None:
                print(file=status_out)
        elapsed = time.monotonic() - started
        summary = {"duration_s": elapsed, "cameras": {}}
        for cam in self.cameras:
            fin = finish_stream(cam.stream)
            c = cam.counters
            summary["cameras"][cam.camera] = {
                "device": cam.device.spec, "stream": str(cam.stream.path), "arrived": c.arrived, "written": c.written,
                "dropped": c.dropped, "device_lost": c.device_lost, "fps": c.fps,
                "bytes_written": c.bytes_written, "error": c.error, "listed": fin.frames}
        return summary


def status_line(cameras: list[CameraRecorder], fps: dict[str, float], disk_mb_s: float) -> str:
    """One line: per camera fps, frames written, dropped (disk behind) and lost by the device; then
    the disk rate."""
    parts = [f"{c.camera} {fps.get(c.camera, 0.0):5.1f} fps {c.counters.written:6d} written "
             f"{c.counters.dropped:4d} dropped {c.counters.device_lost:4d} lost" for c in cameras]
    return " | ".join(parts) + f" | disk {disk_mb_s:6.2f} MB/s"
