"""The crash-safe capture log `wearable/packets.bin`: every datagram exactly as received.

file   = file header, then records, append-only
header = magic b"GTCAPLOG" (8 bytes), version u2 = 1, header size u2 = 16, reserved u4 = 0
record = length u4 (datagram bytes, ≤ 65507), t_host_s f8 (host receive time, s), datagram

All little-endian.  A record is written with one `os.write` of whole records (never split by a
userspace buffer), so after a `kill -9` the file holds every record the writer had flushed
followed by at most one incomplete one, which `read_capture_log` reports as a torn tail and
ignores.  Opening an existing log for writing checks its header and appends after the last
complete record (a torn tail is cut off first: those bytes were never a record).
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtcapture import atomic
from gtcapture.errors import FormatError, InputError

FILE_MAGIC = b"GTCAPLOG"
FILE_VERSION = 1
FILE_HEADER = struct.Struct("<8sHHI")
RECORD_HEADER = struct.Struct("<Id")
MAX_DATAGRAM_BYTES = 65507  # largest UDP/IPv4 payload (RFC 768 length field minus headers)


def file_header() -> bytes:
    return FILE_HEADER.pack(FILE_MAGIC, FILE_VERSION, FILE_HEADER.size, 0)


def encode_records(t_host_s, datagrams) -> bytes:
    """The bytes of records for datagrams received at t_host_s (s); no file header."""
    parts = []
    for t, d in zip(t_host_s, datagrams):
        parts.append(RECORD_HEADER.pack(len(d), float(t)))
        parts.append(d)
    return b"".join(parts)


def write_capture_log(path: str | os.PathLike, t_host_s, datagrams, *, overwrite: bool = False) -> Path:
    """Write a whole capture log at once (atomically), as a receiver would have appended it."""
    if len(t_host_s) != len(datagrams):
        raise InputError(f"{len(t_host_s)} receive times for {len(datagrams)} datagrams")
    return atomic.write_bytes(path, file_header() + encode_records(t_host_s, datagrams), overwrite=overwrite)


@dataclass
class CaptureLog:
    """A capture log read into memory.

    buffer : the whole file (bytes or a read-only mmap); offsets (P,) int64 and lengths (P,) int64 locate each
    datagram in it; t_host_s (P,) float64 receive times; torn_tail_bytes: bytes after the last
    complete record (0 for a cleanly closed log); torn_reason says why they are not a record.
    """

    path: Path
    buffer: bytes | mmap.mmap
    offsets: np.ndarray
    lengths: np.ndarray
    t_host_s: np.ndarray
    torn_tail_bytes: int
    torn_reason: str | None

    def __len__(self) -> int:
        return len(self.offsets)

    def datagram(self, i: int) -> bytes:
        o = int(self.offsets[i])
        return self.buffer[o:o + int(self.lengths[i])]

    @property
    def end_of_records(self) -> int:
        """File offset just after the last complete record."""
        return len(self.buffer) - self.torn_tail_bytes


def _check_file_header(buf: bytes, source: str) -> None:
    if len(buf) < FILE_HEADER.size:
        raise FormatError(f"{len(buf)} bytes: shorter than the {FILE_HEADER.size}-byte capture-log header",
                          source=source)
    magic, version, size, _ = FILE_HEADER.unpack_from(buf)
    if magic != FILE_MAGIC:
        raise FormatError(f"not a capture log (magic {magic!r}, expected {FILE_MAGIC!r})", source=source)
    if version != FILE_VERSION or size != FILE_HEADER.size:
        raise FormatError(f"capture-log version {version} (header {size} bytes) is not supported; "
                          f"expected version {FILE_VERSION}", source=source)


def parse_capture_log(buf: bytes, source: str = "<buffer>") -> CaptureLog:
    """Index the records of a capture log held in `buf` (see read_capture_log)."""
    _check_file_header(buf, source)
    offsets, lengths, times = [], [], []
    pos, end = FILE_HEADER.size, len(buf)
    rec = RECORD_HEADER.size
    unpack = RECORD_HEADER.unpack_from
    reason = None
    # The records form a chain (each offset depends on the previous length), so this walk is a
    # Python loop over records; it touches 12 bytes per record.
    while pos < end:
        if end - pos < rec:
            reason = "incomplete record header"
            break
        n, t = unpack(buf, pos)
        if n > MAX_DATAGRAM_BYTES or not np.isfinite(t):
            reason = f"record at byte {pos} is not a record (length {n}, time {t})"
            break
        if end - pos - rec < n:
            reason = f"record at byte {pos} declares {n} bytes, {end - pos - rec} present"
            break
        offsets.append(pos + rec)
        lengths.append(n)
        times.append(t)
        pos += rec + n
    return CaptureLog(Path(source), buf, np.array(offsets, dtype=np.int64), np.array(lengths, dtype=np.int64),
                      np.array(times, dtype=np.float64), end - pos, reason)


def read_capture_log(path: str | os.PathLike) -> CaptureLog:
    """Read every complete record of a capture log; a torn tail is reported, never an error.

    Raises InputError for a missing file and FormatError for a file that is not a capture log.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("missing capture log", source=str(path))
    with path.open("rb") as f:
        size = os.fstat(f.fileno()).st_size
        # memory-mapped, not read: a long trial's log is hundreds of MB and is touched once
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size >= FILE_HEADER.size else f.read()
    log = parse_capture_log(buf, str(path))
    log.path = path
    return log


class CaptureLogWriter:
    """Append records to a capture log with whole-record `os.write` calls.

    Use `append(t_host_s, datagram)` or, in a receiver's hot loop, encode records into a buffer
    of its own (RECORD_HEADER.pack_into + the datagram) and hand whole batches to `write_batch`.  Durable against a
    crash of this process after each write (the kernel holds the data); `fsync()` on close.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:  # one writer per log: a second receiver on the same file would interleave records
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise InputError("another process is writing this capture log", source=str(self.path)) from None
            size = os.fstat(fd).st_size
            start_records = 0
            if size == 0:
                try:
                    if os.write(fd, file_header()) != FILE_HEADER.size:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                except OSError:  # a new log that cannot even hold its header does not stay behind
                    os.unlink(self.path)
                    raise
            else:
                if size < FILE_HEADER.size:
                    _check_file_header(os.pread(fd, size, 0), str(self.path))
                with mmap.mmap(fd, 0, access=mmap.ACCESS_READ) as buf:
                    log = parse_capture_log(buf, str(self.path))
                    end = log.end_of_records
                    start_records = len(log)
                    tail = bytes(buf[end:size])
                if end < size:
                    self._set_aside_tail(tail, end, log.torn_reason, size)
                    os.ftruncate(fd, end)
        except BaseException:
            os.close(fd)
            raise
        self._lock_fd = fd
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        self.records = 0
        self.bytes = 0
        # what the log held when opened (after a torn tail was set aside)
        self._start_bytes = os.fstat(self._fd).st_size - FILE_HEADER.size
        self._start_records = start_records

    def _set_aside_tail(self, tail: bytes, end: int, reason: str | None, size: int) -> None:
        """Before appending after a torn tail, keep its bytes beside the log: nothing recorded is
        dropped silently.  A 'tail' longer than any record could be is damage inside the log,
        not a torn last write: refuse to append to it."""
        if len(tail) > RECORD_HEADER.size + MAX_DATAGRAM_BYTES:
            raise FormatError(f"damaged at byte {end} ({reason}); {size - end} bytes follow — not appending to it, "
                              "move it aside and record to a new file", source=str(self.path))
        atomic.write_bytes(self.path.with_name(f"{self.path.name}.torn-at-{end}"), tail, overwrite=False)

    def append(self, t_host_s: float, datagram: bytes) -> None:
        if len(datagram) > MAX_DATAGRAM_BYTES:
            raise InputError(f"datagram of {len(datagram)} bytes exceeds {MAX_DATAGRAM_BYTES}")
        self.write_batch(RECORD_HEADER.pack(len(datagram), float(t_host_s)) + datagram, 1)

    def write_batch(self, records: bytes | memoryview, n_records: int) -> None:
        """Write already-encoded whole records (RECORD_HEADER + datagram each)."""
        view = memoryview(records)
        done = 0
        try:
            while done < len(view):
                done += os.write(self._fd, view[done:])
        except OSError as e:
            self._cut_back(view, done, e)
        self.records += n_records
        self.bytes += len(view)

    def write_vectors(self, records: list) -> None:
        """Write whole records given as separate buffers (one each) with writev(2)."""
        total = sum(len(r) for r in records)
        done = 0
        try:
            done = os.writev(self._fd, records) if records else 0
            if done < total:  # a partial writev (a file nearly full): finish the rest in order
                rest = memoryview(b"".join(records))
                while done < total:
                    done += os.write(self._fd, rest[done:])
        except OSError as e:
            self._cut_back(memoryview(b"".join(records)), done, e)
        self.records += len(records)
        self.bytes += total

    def _cut_back(self, batch: memoryview, done: int, error: OSError):
        """A write that failed part way (disk full, quota, I/O error) after `done` bytes of `batch`:
        keep the whole records among them, cut the log back to the last one (so it always ends
        with a whole record) and raise the error saying what the log keeps."""
        pos = kept = 0
        while pos + RECORD_HEADER.size <= done:
            n = RECORD_HEADER.unpack_from(batch, pos)[0]
            if pos + RECORD_HEADER.size + n > done:
                break
            pos += RECORD_HEADER.size + n
            kept += 1
        self.records += kept
        self.bytes += pos
        end = FILE_HEADER.size + self._start_bytes + self.bytes
        os.ftruncate(self._fd, end)
        raise OSError(error.errno, f"{error.strerror}; the capture log keeps its {self._start_records + self.records} "
                                   f"whole records ({end} bytes)", str(self.path)) from error

    def close(self) -> None:
        if self._fd >= 0:
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)
                os.close(self._lock_fd)
                self._fd = -1

    def __enter__(self) -> "CaptureLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

