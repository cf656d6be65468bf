"""The base-station receiver: UDP datagrams → the crash-safe capture log, with live link statistics.

Every datagram from an allowed source is logged exactly as received with its host receive time
(fusion/capture_log.py), whatever it contains.  Datagrams from other sources are counted and
dropped, never logged.  The hot loop only receives straight into one preallocated batch buffer
and stamps each datagram's receive time; each drained batch is written with one `os.write` and
then classified in one vectorised step (wire.classify: header, size, CRC; sequence tracking per
CPU).  Memory stays bounded under a flood: the kernel socket buffer overflows instead, and those
drops are counted with SO_RXQ_OVFL (Linux: the socket's drop counter arrives as ancillary data).

On Linux the batch is received with recvmmsg(2) (through ctypes: Python's socket module has no
binding), up to MMSG_SLOTS datagrams per system call, each with its kernel receive timestamp
(SO_TIMESTAMPNS: the time it reached the socket, unaffected by when the receiver gets to run)
and written with one writev(2).  Elsewhere a portable loop of recv_into calls stamps each
datagram with time.time() when it is read.
"""

from __future__ import annotations

import ctypes
import os
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from fusion import capture_log, wire

# Linux asm-generic/socket.h; Python's socket module exports neither.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
MMSG_SLOTS = 256
DEFAULT_RCVBUF_BYTES = 64 * 1024 * 1024
BATCH_BYTES = 1 << 20
# Under load (a batch of ≥ COALESCE_MIN datagrams), pause before the next batch so that the
# per-batch work (~100 µs) is shared by ~100 datagrams.  Of the 64 MiB asked for, Linux grants
# 2 × net.core.rmem_max (8 MiB here); an 8 MiB socket buffer holds ~3,500
# garment packets, > 60 ms at 25× the paper's rate, so 2 ms of waiting never risks an overflow.
# On a quiet link (the garment's ~750 packets/s) batches are single datagrams, never delayed,
# so even the portable path's time.time() stamps stay close to arrival.
COALESCE_S = 0.002
COALESCE_MIN = 16
MAX_SOURCES_TRACKED = 64
_U32 = struct.Struct("<I")
_OVFL_SPACE = socket.CMSG_SPACE(4)


@dataclass
class LinkStats:
    """Counters of everything received, from the datagrams' headers (nothing here grows with
    traffic: at most 256 CPUs, each a bounded SequenceTracker, and MAX_SOURCES_TRACKED refused
    sources are tracked)."""

    packets: int = 0
    bytes: int = 0
    malformed: int = 0
    truncated: int = 0
    crc_failures: int = 0
    refused: int = 0
    socket_drops: int = 0
    crc_unchecked: int = 0
    refused_sources: dict = field(default_factory=dict)
    cpus: dict = field(default_factory=dict)  # cpu id → SequenceTracker

    def observe_batch(self, buf, starts, lengths, t_host_s, *, check_crc: bool = True) -> None:
        """Classify a batch of logged datagrams at starts/lengths in buf (vectorised: wire.classify).

        check_crc=False (a receiver that is behind) takes size-consistent datagrams as valid
        without their CRC and counts them in crc_unchecked: the log stays exact, the live
        counters approximate (ingest checks everything again)."""
        self.packets += len(starts)
        self.bytes += sum(lengths)
        status, hdr = wire.classify(buf, np.asarray(starts, dtype=np.int64), np.asarray(lengths, dtype=np.int64),
                                    check_crc=check_crc)
        if not check_crc:
            self.crc_unchecked += int((status == wire.STATUS_OK).sum())
        counts = np.bincount(status, minlength=len(wire.STATUS_NAMES))
        self.malformed += int(counts[wire.STATUS_MALFORMED])
        self.truncated += int(counts[wire.STATUS_TRUNCATED])
        self.crc_failures += int(counts[wire.STATUS_CRC])
        ok = np.flatnonzero(status == wire.STATUS_OK)
        if not len(ok):
            return
        cpu = hdr["cpu"][ok]
        seq = hdr["seq"][ok].astype(np.int64)
        # the packet's first-sample time stands in for its last: the boot test needs only ~1 s
        off = np.asarray(t_host_s, dtype=np.float64)[ok] - hdr["t0_cpu_us"][ok] * 1e-6
        for c in np.unique(cpu).tolist():
            tracker = self.cpus.get(c)
            if tracker is None:
                tracker = self.cpus[c] = wire.SequenceTracker()
            m = cpu == c
            tracker.observe_many(seq[m], off[m])

    def refuse(self, address: str) -> None:
        self.refused += 1
        if address in self.refused_sources or len(self.refused_sources) < MAX_SOURCES_TRACKED:
            self.refused_sources[address] = self.refused_sources.get(address, 0) + 1

    def summary(self) -> dict:
        return {
            "packets_logged": self.packets, "bytes_logged": self.bytes, "malformed": self.malformed,
            "truncated": self.truncated, "crc_failures": self.crc_failures, "crc_unchecked": self.crc_unchecked,
            "refused": self.refused,
            "refused_sources": dict(self.refused_sources), "socket_drops": self.socket_drops,
            "cpus": {str(c): {"lost": t.lost, "duplicates": t.duplicates, "reordered": t.reordered,
                              "boots": t.boots_seen} for c, t in sorted(self.cpus.items())},
        }


def status_line(stats: LinkStats, pps: float, mbps: float) -> str:
    """One line: rates, then per CPU lost/duplicates/reordered, then the datagram-level counters."""
    per_cpu = " ".join(f"{c}:{t.lost}/{t.duplicates}/{t.reordered}" for c, t in sorted(stats.cpus.items()))
    unchecked = f" (+{stats.crc_unchecked} unchecked)" if stats.crc_unchecked else ""
    return (f"{pps:8.0f} pkt/s {mbps:7.2f} Mbps | cpu lost/dup/reord {per_cpu or '-'} | "
            f"crc {stats.crc_failures}{unchecked} trunc {stats.truncated} bad {stats.malformed} "
            f"refused {stats.refused} overflow {stats.socket_drops}")


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.POINTER(_Iovec)), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


_CMSG_HEADER = np.dtype([("len", "<u8"), ("level", "<i4"), ("type", "<i4")])
_TS_SPACE = socket.CMSG_SPACE(16)  # struct timespec: two int64


class MmsgBatch:
    """Preallocated buffers for recvmmsg: MMSG_SLOTS slots of RECORD_HEADER + 65507 bytes.

    Each datagram lands in its slot after room for its capture-log record header, so a received
    batch becomes capture-log records by filling the headers (vectorised) and writev'ing the
    slots.  Raises OSError where recvmmsg is not available.
    """

    def __init__(self, sock: socket.socket, slots: int = MMSG_SLOTS):
        self._libc = ctypes.CDLL(None, use_errno=True)
        self._recvmmsg = self._libc.recvmmsg  # AttributeError off Linux
        self._recvmmsg.argtypes = [ctypes.c_int, ctypes.POINTER(_Mmsghdr), ctypes.c_uint, ctypes.c_int,
                                   ctypes.c_void_p]
        self._recvmmsg.restype = ctypes.c_int
        self.fd = sock.fileno()
        rec = capture_log.RECORD_HEADER.size
        self.slot = rec + capture_log.MAX_DATAGRAM_BYTES
        self.n = slots
        self.data = bytearray(slots * self.slot)
        self.view = memoryview(self.data)
        base = ctypes.addressof((ctypes.c_char * len(self.data)).from_buffer(self.data))
        self.names = (ctypes.c_char * (16 * slots))()
        self.control_space = _TS_SPACE + socket.CMSG_SPACE(4)
        self.control = (ctypes.c_char * (self.control_space * slots))()
        self.iov = (_Iovec * slots)()
        self.msgs = (_Mmsghdr * slots)()
        for i in range(slots):
            self.iov[i].iov_base = base + i * self.slot + rec
            self.iov[i].iov_len = self.slot - rec
            h = self.msgs[i].msg_hdr
            h.msg_name = ctypes.addressof(self.names) + 16 * i
            h.msg_iov = ctypes.pointer(self.iov[i])
            h.msg_iovlen = 1
            h.msg_control = ctypes.addressof(self.control) + self.control_space * i
        # numpy views of the kernel-written fields (offsets from ctypes, not assumed)
        hdr_off = _Mmsghdr.msg_hdr.offset
        self._m = np.ndarray((slots,), dtype=np.dtype({
            "names": ["namelen", "controllen", "flags", "msg_len"],
            "formats": ["<u4", "<u8", "<i4", "<u4"],
            "offsets": [hdr_off + _Msghdr.msg_namelen.offset, hdr_off + _Msghdr.msg_controllen.offset,
                        hdr_off + _Msghdr.msg_flags.offset, _Mmsghdr.msg_len.offset],
            "itemsize": ctypes.sizeof(_Mmsghdr)}), buffer=self.msgs)
        self._ctl = np.frombuffer(self.control, dtype=np.uint8).reshape(slots, self.control_space)
        self._names = np.frombuffer(self.names, dtype=np.uint8).reshape(slots, 16)
        self._records = np.ndarray((slots,), dtype=np.dtype([("n", "<u4"), ("t", "<f8")]), buffer=self.data,
                                   strides=(self.slot,))

    def receive(self) -> int:
        """One recvmmsg call without waiting; the number of datagrams received (0: none queued)."""
        self._m["namelen"] = 16
        self._m["controllen"] = self.control_space
        k = self._recvmmsg(self.fd, self.msgs, self.n, socket.MSG_DONTWAIT, None)
        if k < 0:
            err = ctypes.get_errno()
            if err in (11, 4):  # EAGAIN/EWOULDBLOCK, EINTR
                return 0
            raise OSError(err, os.strerror(err))
        return k

    def unpack(self, k: int, t_fallback_s: float):
        """(lengths (k,), receive times (k,) s, source IPv4 as u32 network order (k,), drops or -1)."""
        lengths = self._m["msg_len"][:k].astype(np.int64)
        ctl = self._ctl[:k]
        c0 = ctl[:, :16].copy().view(_CMSG_HEADER).reshape(-1)
        ts = ctl[:, 16:32].copy().view("<i8")
        has_ts = (c0["level"] == socket.SOL_SOCKET) & (c0["type"] == SO_TIMESTAMPNS) \
            & (self._m["controllen"][:k] >= 32)
        t = np.where(has_ts, ts[:, 0] + ts[:, 1] * 1e-9, t_fallback_s)
        # the drop counter follows the timestamp, present only once the socket has dropped
        c1 = ctl[:, _TS_SPACE:_TS_SPACE + 16].copy().view(_CMSG_HEADER).reshape(-1)
        has_drops = (c1["level"] == socket.SOL_SOCKET) & (c1["type"] == SO_RXQ_OVFL) \
            & (self._m["controllen"][:k] >= _TS_SPACE + 20)
        drops = int(ctl[has_drops, _TS_SPACE + 16:_TS_SPACE + 20].copy().view("<u4").max()) if has_drops.any() else -1
        src = self._names[:k, 4:8].copy().view(">u4").reshape(-1)
        return lengths, t, src, drops

    def stamp(self, keep: np.ndarray, lengths: np.ndarray, t: np.ndarray) -> list:
        """Fill the record headers of slots `keep`; the record views for writev."""
        self._records["n"][keep] = lengths
        self._records["t"][keep] = t
        rec = capture_log.RECORD_HEADER.size
        return [self.view[i * self.slot:i * self.slot + rec + n] for i, n in zip(keep.tolist(), lengths.tolist())]


class Receiver:
    """Receive UDP on (bind, port) into a capture log until stop() (safe from a signal handler).

    allow : source IPv4 addresses whose datagrams are logged (None: everyone).  rcvbuf_bytes: the
    socket receive buffer asked for (SO_RCVBUFFORCE when permitted, else SO_RCVBUF, capped by
    the kernel's rmem_max).  use_recvmmsg: batch system calls and kernel timestamps where the
    platform has them (`batched` tells whether they are used).
    """

    def __init__(self, out_path, *, port: int, bind: str = "127.0.0.1", allow=None,
                 rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES, use_recvmmsg: bool = True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, rcvbuf_bytes)
            except (PermissionError, OSError, AttributeError):
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._ovfl = True
            except OSError:
                self._ovfl = False
            self._mmsg = None
            if use_recvmmsg:
                try:
                    self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                    self._mmsg = MmsgBatch(self.sock)
                except (OSError, AttributeError):
                    self._mmsg = None
            self.sock.bind((bind, port))
            self.sock.setblocking(False)
            self.writer = capture_log.CaptureLogWriter(out_path)
        except BaseException:
            self.sock.close()
            raise
        self.address = self.sock.getsockname()
        self.rcvbuf_bytes = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.allow = frozenset(allow) if allow else None
        self._allow_u32 = (np.array([int.from_bytes(socket.inet_aton(a), "big") for a in self.allow], dtype=np.uint32)
                           if self.allow else None)
        self.stats = LinkStats()
        self._stop = False

    def stop(self) -> None:
        self._stop = True

    def run(self, *, status_every_s: float = 1.0, status_out=sys.stderr, duration_s: float | None = None) -> dict:
        """Receive until stop() (or duration_s), then log what is still queued; returns the
        summary (LinkStats.summary, elapsed_s, mean_packets_per_s, rcvbuf_bytes, address)."""
        mv = memoryview(bytearray(BATCH_BYTES + capture_log.RECORD_HEADER.size + capture_log.MAX_DATAGRAM_BYTES))
        stats = self.stats
        t_start = time.time()
        t_status, last_packets, last_bytes = t_start, 0, 0
        try:
            while not self._stop:
                seen, full = self._drain(mv)
                if not seen:
                    try:
                        select.select([self.sock], [], [], 0.1)
                    except InterruptedError:
                        pass
                elif COALESCE_MIN <= seen and not full:  # a busy link: let the next batch gather
                    time.sleep(COALESCE_S)
                t = time.time()
                if duration_s is not None and t - t_start >= duration_s:
                    break
                if status_out is not None and t - t_status >= status_every_s:
                    dt = t - t_status
                    pps = (stats.packets - last_packets) / dt
                    mbps = (stats.bytes - last_bytes) * 8e-6 / dt
                    status_out.write("\r" + status_line(stats, pps, mbps))
                    status_out.flush()
                    t_status, last_packets, last_bytes = t, stats.packets, stats.bytes
            while self._drain(mv)[0]:
                pass
        finally:
            self.writer.close()
            self.sock.close()
        elapsed = time.time() - t_start
        out = stats.summary()
        out.update(elapsed_s=elapsed, rcvbuf_bytes=self.rcvbuf_bytes, address=list(self.address),
                   mean_packets_per_s=stats.packets / elapsed if elapsed > 0 else 0.0)
        if status_out is not None:
            status_out.write("\n" + status_line(stats, out["mean_packets_per_s"], stats.bytes * 8e-6 / max(elapsed, 1e-9))
                             + "\n")
        return out

    @property
    def batched(self) -> bool:
        return self._mmsg is not None

    def _drain(self, mv: memoryview) -> tuple[int, bool]:
        return self._drain_mmsg() if self._mmsg is not None else self._drain_loop(mv)

    def _drain_mmsg(self) -> tuple[int, bool]:
        """One recvmmsg batch: log it with one writev, then classify it; (datagrams, batch full)."""
        b = self._mmsg
        k = b.receive()
        if not k:
            return 0, False
        lengths, t, src, drops = b.unpack(k, time.time())
        if drops >= 0:
            self.stats.socket_drops = drops
        keep = np.arange(k)
        if self._allow_u32 is not None:
            allowed = np.isin(src, self._allow_u32)
            for ip in src[~allowed].tolist():
                self.stats.refuse(socket.inet_ntoa(int(ip).to_bytes(4, "big")))
            keep, lengths, t = keep[allowed], lengths[allowed], t[allowed]
        if len(keep):
            self.writer.write_vectors(b.stamp(keep, lengths, t))
            rec = capture_log.RECORD_HEADER.size
            self.stats.observe_batch(b.view, (keep * b.slot + rec).tolist(), lengths.tolist(), t,
                                     check_crc=k < b.n)  # a full batch: the socket queue is backing up
        return k, k == b.n

    def _drain_loop(self, mv: memoryview) -> tuple[int, bool]:
        """Receive until the socket is empty or the batch is full, log the batch, then update the
        statistics for it in one vectorised step; returns (datagrams seen, batch full)."""
        rec = capture_log.RECORD_HEADER.size
        pack_into = capture_log.RECORD_HEADER.pack_into
        recvfrom_into, now = self.sock.recvfrom_into, time.time
        allow, refuse = self.allow, self.stats.refuse
        starts: list[int] = []
        lengths: list[int] = []
        times: list[float] = []
        pos = seen = 0
        try:
            if self._ovfl:  # first datagram via recvmsg: it carries the kernel's drop counter
                n, anc, _flags, addr = self.sock.recvmsg_into([mv[rec:]], _OVFL_SPACE)
                t = now()
                seen += 1
                for level, kind, data in anc:
                    if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(data) >= 4:
                        self.stats.socket_drops = _U32.unpack_from(data)[0]
                if allow is not None and addr[0] not in allow:
                    refuse(addr[0])
                else:
                    pack_into(mv, 0, n, t)
                    starts.append(rec)
                    lengths.append(n)
                    times.append(t)
                    pos = rec + n
            if allow is None:  # recv_into: no source address to allocate
                recv_into = self.sock.recv_into
                while pos < BATCH_BYTES:
                    n = recv_into(mv[pos + rec:], capture_log.MAX_DATAGRAM_BYTES)
                    t = now()
                    seen += 1
                    pack_into(mv, pos, n, t)
                    pos += rec
                    starts.append(pos)
                    lengths.append(n)
                    times.append(t)
                    pos += n
            else:
                while pos < BATCH_BYTES:
                    n, addr = recvfrom_into(mv[pos + rec:], capture_log.MAX_DATAGRAM_BYTES)
                    t = now()
                    seen += 1
                    if addr[0] not in allow:
                        refuse(addr[0])
                        continue
                    pack_into(mv, pos, n, t)
                    pos += rec
                    starts.append(pos)
                    lengths.append(n)
                    times.append(t)
                    pos += n
        except (BlockingIOError, InterruptedError):
            pass
        if pos:
            self.writer.write_batch(mv[:pos], len(starts))
            self.stats.observe_batch(mv, starts, lengths, times, check_crc=pos < BATCH_BYTES)
        return seen, pos >= BATCH_BYTES
