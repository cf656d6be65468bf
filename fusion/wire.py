"""The garment's UDP wire format, version 1 (docs/wire-format.md is the normative description).

One datagram = one packet of one CPU: a 28-byte header, `n_samples` sample records, a CRC32.
Everything is little-endian and packed (no padding).

header (28 bytes)
    magic       4s   b"GTWR"
    version     u1   1
    cpu         u1   CPU id (garment.json)
    n_imu       u1   IMUs on this CPU (≤ 15)
    n_ir        u1   IR sensors on this CPU
    seq         u4   packet sequence number, 0 after every CPU boot, +1 per packet
    t0_cpu_us   u8   CPU clock (µs since its boot epoch) of the packet's first sample
    n_samples   u2   sample records that follow
    flags       u2   reserved, 0
    layout_crc  u4   CRC32 of the CPU's sensor ids (layout_crc()), so a mismatched garment is caught
sample record (6 + 4·(9·n_imu + n_ir) bytes)
    t_rel_us    u4   CPU clock of this sample minus t0_cpu_us, µs
    fresh       u2   bit i (< n_imu): IMU i's magnetometer reading is new at this sample;
                     bit 15: the IR readings are new at this sample
    imu         f4 (n_imu, 3, 3)  per IMU in wire order: acc [m/s²] x y z, mag [µT] x y z,
                     gyr [rad/s] x y z; NaN = the IMU did not answer
    ir          f4 (n_ir,)        IR distance [mm]; NaN = nothing in range,
                     IR_READ_FAILED_MM = the sensor did not answer
crc         u4   zlib CRC32 of every preceding byte of the datagram

Encoding and decoding are vectorised over packets with numpy structured dtypes; the only Python
loop is one `zlib.crc32` call per packet (the standard library's C implementation).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from gtcapture.errors import InputError

MAGIC = b"GTWR"
VERSION = 1
MAX_PAYLOAD_BYTES = 1600  # the paper's ≈1600-byte UDP payloads (400 four-byte floats)
MAX_IMUS_PER_CPU = 15  # bits 0..14 of `fresh`
IR_FRESH_BIT = 15
IR_READ_FAILED_MM = -1.0  # IR value meaning "sensor did not answer" (distances are ≥ 0)

HEADER_DTYPE = np.dtype([
    ("magic", "S4"), ("version", "u1"), ("cpu", "u1"), ("n_imu", "u1"), ("n_ir", "u1"),
    ("seq", "<u4"), ("t0_cpu_us", "<u8"), ("n_samples", "<u2"), ("flags", "<u2"),
    ("layout_crc", "<u4"),
])
HEADER_SIZE = HEADER_DTYPE.itemsize
_SAMPLE_PREFIX_SIZE = np.dtype([("t_rel_us", "<u4"), ("fresh", "<u2")]).itemsize
CRC_SIZE = 4


@lru_cache(maxsize=None)
def sample_dtype(n_imu: int, n_ir: int) -> np.dtype:
    """Structured dtype of one sample record of a CPU with n_imu IMUs and n_ir IR sensors."""
    fields = [("t_rel_us", "<u4"), ("fresh", "<u2"), ("imu", "<f4", (n_imu, 3, 3))]
    if n_ir:
        fields.append(("ir", "<f4", (n_ir,)))
    return np.dtype(fields)


@lru_cache(maxsize=None)
def packet_dtype(n_imu: int, n_ir: int, n_samples: int) -> np.dtype:
    """Structured dtype of a whole datagram (header, n_samples records, crc)."""
    return np.dtype([("header", HEADER_DTYPE), ("samples", sample_dtype(n_imu, n_ir), (n_samples,)),
                     ("crc", "<u4")])


def packet_size(n_imu: int, n_ir: int, n_samples: int) -> int:
    return HEADER_SIZE + n_samples * sample_dtype(n_imu, n_ir).itemsize + CRC_SIZE


def max_samples_per_packet(n_imu: int, n_ir: int, max_payload: int = MAX_PAYLOAD_BYTES) -> int:
    """The most sample records that fit one payload of at most max_payload bytes."""
    n = (max_payload - HEADER_SIZE - CRC_SIZE) // sample_dtype(n_imu, n_ir).itemsize
    if n < 1:
        raise InputError(f"a CPU with {n_imu} IMUs and {n_ir} IR sensors does not fit {max_payload}-byte packets")
    return int(n)


def layout_crc(imu_ids, ir_ids) -> int:
    """CRC32 identifying a CPU's sensor list: int16 IMU ids, -1, int16 IR ids (little-endian)."""
    ids = np.array(list(imu_ids) + [-1] + list(ir_ids), dtype="<i2")
    return zlib.crc32(ids.tobytes())


@dataclass(frozen=True)
class CpuLayout:
    """What a CPU puts on the wire: its id, its IMU ids and IR ids in wire order."""

    cpu: int
    imu_ids: tuple[int, ...]
    ir_ids: tuple[int, ...]

    @property
    def n_imu(self) -> int:
        return len(self.imu_ids)

    @property
    def n_ir(self) -> int:
        return len(self.ir_ids)

    @property
    def crc(self) -> int:
        return layout_crc(self.imu_ids, self.ir_ids)

    @property
    def samples_per_packet(self) -> int:
        return max_samples_per_packet(self.n_imu, self.n_ir)


def cpu_layouts(garment) -> dict[int, CpuLayout]:
    """{cpu id: CpuLayout} of a fusion.garment.Garment (IMUs via imus_of_cpu: the wire order)."""
    out = {}
    for c in garment.cpus:
        imus = tuple(m.id for m in garment.imus_of_cpu(c.id))
        irs = tuple(s.id for s in garment.ir_of_cpu(c.id))
        if len(imus) > MAX_IMUS_PER_CPU:
            raise InputError(f"cpu {c.id} has {len(imus)} IMUs; wire format v{VERSION} carries ≤ {MAX_IMUS_PER_CPU}")
        out[c.id] = CpuLayout(c.id, imus, irs)
    return out


def encode_packets(layout: CpuLayout, seq0: int, t_cpu_us: np.ndarray, fresh: np.ndarray, imu: np.ndarray,
                   ir: np.ndarray | None = None, samples_per_packet: int | None = None) -> list[bytes]:
    """Encode one CPU's consecutive samples into datagrams, seq0, seq0+1, ….

    t_cpu_us : (N,) int64, the CPU clock of each sample, µs, non-decreasing.
    fresh : (N,) uint16 freshness bits (module docstring).
    imu : (N, n_imu, 3, 3) float, [acc m/s², mag µT, gyr rad/s] × xyz.
    ir : (N, n_ir) float mm, or None when the CPU has no IR sensors.
    Returns ceil(N / samples_per_packet) datagrams; the last one may hold fewer samples.
    """
    t_cpu_us = np.asarray(t_cpu_us, dtype=np.int64)
    n = len(t_cpu_us)
    k = samples_per_packet or layout.samples_per_packet
    if imu.shape != (n, layout.n_imu, 3, 3):
        raise InputError(f"cpu {layout.cpu}: imu must be ({n}, {layout.n_imu}, 3, 3), got {imu.shape}")
    if layout.n_ir and (ir is None or ir.shape != (n, layout.n_ir)):
        raise InputError(f"cpu {layout.cpu}: ir must be ({n}, {layout.n_ir})")
    if n > 1 and np.any(np.diff(t_cpu_us) < 0):
        raise InputError(f"cpu {layout.cpu}: sample clock must be non-decreasing")
    if k < 1 or packet_size(layout.n_imu, layout.n_ir, k) > MAX_PAYLOAD_BYTES:
        raise InputError(f"{k} samples per packet do not fit {MAX_PAYLOAD_BYTES} bytes")
    out: list[bytes] = []
    n_full = n // k
    spans = [(0, n_full, k)] if n_full else []
    if n % k:
        spans.append((n_full * k, 1, n % k))
    seq = seq0
    for start, n_packets, size in spans:
        stop = start + n_packets * size
        pk = np.zeros(n_packets, dtype=packet_dtype(layout.n_imu, layout.n_ir, size))
        t = t_cpu_us[start:stop].reshape(n_packets, size)
        rel = t - t[:, :1]
        if rel.size and rel.max() > np.iinfo(np.uint32).max:
            raise InputError(f"cpu {layout.cpu}: a packet spans more than 2^32 µs")
        h = pk["header"]
        h["magic"] = MAGIC
        h["version"] = VERSION
        h["cpu"] = layout.cpu
        h["n_imu"] = layout.n_imu
        h["n_ir"] = layout.n_ir
        h["seq"] = seq + np.arange(n_packets)
        h["t0_cpu_us"] = t[:, 0]
        h["n_samples"] = size
        h["layout_crc"] = layout.crc
        s = pk["samples"]
        s["t_rel_us"] = rel
        s["fresh"] = fresh[start:stop].reshape(n_packets, size)
        s["imu"] = imu[start:stop].reshape(n_packets, size, layout.n_imu, 3, 3)
        if layout.n_ir:
            s["ir"] = ir[start:stop].reshape(n_packets, size, layout.n_ir)
        raw = pk.view(np.uint8).reshape(n_packets, -1)
        body = raw[:, :-CRC_SIZE]
        pk["crc"] = [zlib.crc32(row) for row in body]
        out.extend(bytes(row) for row in raw)
        seq += n_packets
    return out


# -- decoding -----------------------------------------------------------------------------------
STATUS_OK = 0
STATUS_MALFORMED = 1  # shorter than a header, wrong magic or version, or a field out of range
STATUS_TRUNCATED = 2  # length differs from the one the header declares
STATUS_CRC = 3  # structurally sound, CRC mismatch
STATUS_LAYOUT = 4  # valid CRC but the sensor layout does not match the garment
STATUS_NAMES = ("ok", "malformed", "truncated", "crc", "layout")


@dataclass
class DecodedPackets:
    """The decoded contents of many datagrams (only the valid ones carry samples).

    status : (P,) uint8 per datagram, STATUS_*; header fields below are meaningful where the
        header parsed (status != STATUS_MALFORMED), zero elsewhere.
    cpu, seq, t0_cpu_us, n_samples : (P,) header fields.
    samples : {cpu: dict of arrays over that CPU's samples of valid packets, in datagram order}:
        "packet" (S,) int64 datagram index, "t_cpu_us" (S,) int64, "fresh" (S,) uint16,
        "imu" (S, n_imu, 3, 3) float32, "ir" (S, n_ir) float32.
    """

    status: np.ndarray
    cpu: np.ndarray
    seq: np.ndarray
    t0_cpu_us: np.ndarray
    n_samples: np.ndarray
    samples: dict[int, dict[str, np.ndarray]]


def classify(buf, offsets: np.ndarray, lengths: np.ndarray, *, check_crc: bool = True
             ) -> tuple[np.ndarray, np.ndarray]:
    """Validate P datagrams in `buf` at offsets (P,) with lengths (P,), without a garment.

    Returns (status (P,) uint8 of STATUS_OK/MALFORMED/TRUNCATED/CRC, header (P,) HEADER_DTYPE,
    zeroed where malformed).  Vectorised but for one zlib.crc32 per size-consistent datagram;
    check_crc=False skips that (those datagrams are then OK unverified: the receiver's choice
    when it is behind).
    """
    data = np.frombuffer(buf, dtype=np.uint8)
    offsets = np.asarray(offsets, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    p = len(offsets)
    status = np.full(p, STATUS_MALFORMED, dtype=np.uint8)
    hdr = np.zeros(p, dtype=HEADER_DTYPE)
    long_enough = np.flatnonzero(lengths >= HEADER_SIZE + CRC_SIZE)
    if len(long_enough):
        idx = offsets[long_enough, None] + np.arange(HEADER_SIZE)
        hdr[long_enough] = data[idx].view(HEADER_DTYPE).reshape(-1)
    sound = ((hdr["magic"] == MAGIC) & (hdr["version"] == VERSION) & (hdr["n_imu"] <= MAX_IMUS_PER_CPU)
             & (hdr["n_samples"] >= 1) & (lengths >= HEADER_SIZE + CRC_SIZE))
    rec = _SAMPLE_PREFIX_SIZE + 4 * (9 * hdr["n_imu"].astype(np.int64) + hdr["n_ir"].astype(np.int64))
    expected = HEADER_SIZE + hdr["n_samples"].astype(np.int64) * rec + CRC_SIZE
    status[sound] = STATUS_TRUNCATED
    sized = np.flatnonzero(sound & (expected == lengths))
    if not check_crc:
        status[sized] = STATUS_OK
    elif len(sized):
        view = memoryview(data)
        ends = offsets[sized] + lengths[sized] - CRC_SIZE
        computed = np.array([zlib.crc32(view[o:e]) for o, e in zip(offsets[sized].tolist(), ends.tolist())],
                            dtype=np.int64)
        stored = data[ends[:, None] + np.arange(CRC_SIZE)].view("<u4").reshape(-1)
        status[sized] = np.where(computed == stored, STATUS_OK, STATUS_CRC)
    hdr[status == STATUS_MALFORMED] = np.zeros(1, dtype=HEADER_DTYPE)
    return status, hdr


def decode_buffer(buf, offsets: np.ndarray, lengths: np.ndarray,
                  layouts: dict[int, CpuLayout] | None = None) -> DecodedPackets:
    """Decode P datagrams stored in one bytes-like `buf` at offsets (P,) with lengths (P,).

    Never raises on bad datagrams: each gets a status (classify).  With `layouts`, a valid
    packet whose CPU or layout CRC is not in the garment gets STATUS_LAYOUT; without, each CPU's
    commonest layout is taken as its own.
    """
    data = np.frombuffer(buf, dtype=np.uint8)
    offsets = np.asarray(offsets, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    status, hdr = classify(data, offsets, lengths)
    ok = np.flatnonzero(status == STATUS_OK)
    key = np.stack([hdr["cpu"][ok], hdr["n_imu"][ok], hdr["n_ir"][ok], hdr["layout_crc"][ok]], axis=1).astype(np.int64)
    if layouts is not None:
        known = np.array([(c, lay.n_imu, lay.n_ir, lay.crc) for c, lay in layouts.items()], dtype=np.int64)
    else:
        uniq, counts = np.unique(key, axis=0, return_counts=True)
        best = {}
        for row, count in zip(uniq, counts):
            if count > best.get(int(row[0]), (0, None))[0]:
                best[int(row[0])] = (count, row)
        known = np.array([row for _, row in best.values()], dtype=np.int64).reshape(-1, 4)
    match = (key[:, None, :] == known[None, :, :]).all(axis=2).any(axis=1)
    status[ok[~match]] = STATUS_LAYOUT
    samples = _decode_samples(data, offsets, lengths, hdr, status == STATUS_OK)
    return DecodedPackets(status, hdr["cpu"].astype(np.int64), hdr["seq"].astype(np.int64),
                          hdr["t0_cpu_us"].astype(np.int64), hdr["n_samples"].astype(np.int64), samples)


def _decode_samples(data, offsets, lengths, hdr, ok) -> dict[int, dict[str, np.ndarray]]:
    """Group valid datagrams by (cpu, n_samples) and view each group as packet_dtype (layouts
    are already consistent per CPU)."""
    per_cpu: dict[int, list] = {}
    ok_idx = np.flatnonzero(ok)
    if not len(ok_idx):
        return {}
    cpu_of = hdr["cpu"][ok_idx].astype(np.int64)
    key = (cpu_of << 16) | hdr["n_samples"][ok_idx].astype(np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    view = memoryview(data)
    for g, k in enumerate(uniq.tolist()):
        members = ok_idx[inverse == g]
        cpu, n_s = k >> 16, k & 0xFFFF
        n_imu, n_ir = int(hdr["n_imu"][members[0]]), int(hdr["n_ir"][members[0]])
        size = int(lengths[members[0]])
        # memcpy of each datagram into one contiguous block (C speed), then one structured view
        raw = np.frombuffer(b"".join([view[o:o + size] for o in offsets[members].tolist()]), dtype=np.uint8)
        pk = raw.view(packet_dtype(int(n_imu), int(n_ir), int(n_s))).reshape(-1)
        s = pk["samples"]
        t = pk["header"]["t0_cpu_us"].astype(np.int64)[:, None] + s["t_rel_us"].astype(np.int64)
        part = {"packet": np.repeat(members, n_s), "t_cpu_us": t.reshape(-1),
                "fresh": s["fresh"].reshape(-1),
                "imu": s["imu"].reshape(-1, int(n_imu), 3, 3),
                "ir": (s["ir"].reshape(-1, int(n_ir)) if n_ir else np.zeros((len(members) * int(n_s), 0), np.float32))}
        per_cpu.setdefault(int(cpu), []).append(part)
    out = {}
    for cpu, parts in per_cpu.items():
        if len(parts) == 1:
            out[cpu] = parts[0]
            continue
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        order = np.argsort(merged["packet"], kind="stable")
        out[cpu] = {k: v[order] for k, v in merged.items()}
    return out


def decode_datagrams(datagrams: list[bytes], layouts: dict[int, CpuLayout] | None = None) -> DecodedPackets:
    """Decode a list of datagrams (joins them into one buffer; see decode_buffer)."""
    lengths = np.array([len(d) for d in datagrams], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(datagrams) else np.zeros(0, np.int64)
    return decode_buffer(b"".join(datagrams), offsets, lengths, layouts)


# -- sequence numbers -----------------------------------------------------------------------------
class _Boot:
    __slots__ = ("id", "off", "min", "max", "unique", "seen")

    def __init__(self, boot_id: int, off: float, seq: int, window: int):
        self.id, self.off, self.min, self.max, self.unique = boot_id, off, seq, seq, 1
        self.seen = bytearray(window)
        self.seen[seq % window] = 1

    @property
    def lost(self) -> int:
        # a stale packet (older than the window) is taken as new; had it been a duplicate,
        # unique would exceed the span: a loss count never goes below zero
        return max(0, self.max - self.min + 1 - self.unique)


class SequenceTracker:
    """Duplicates, reorders and losses of one CPU's packets from (seq, host − cpu offset) pairs.

    A CPU reboot restarts its clock, so host − cpu of its packets jumps by the uptime; a packet
    joins a boot whose last offset it matches within `reboot_jump_s` (the last boot matched is
    tried first), else it starts a new boot.  Memory is bounded: each boot remembers the last
    `window` sequence numbers in a bitmap, and at most `max_boots` boots are kept (the oldest
    are forgotten, their losses kept).

    observe(seq, offset_s) → (boot index, kind), kind one of "new", "duplicate", "reorder"
    (a new packet whose seq is below one already seen), "stale" (older than the window: not
    checkable for duplicates, taken as new and counted as a reorder).
    """

    def __init__(self, *, window: int = 4096, reboot_jump_s: float = 1.0, max_boots: int = 8):
        self.window = window
        self.reboot_jump_s = reboot_jump_s
        self.max_boots = max_boots
        self.boots: list[_Boot] = []
        self.boots_seen = 0
        self.duplicates = 0
        self.reordered = 0
        self._lost_forgotten = 0
        self._last: _Boot | None = None
        # boots by offset bucket (width reboot_jump_s): a match lies in its own or a neighbouring
        # bucket, so matching looks at a few boots however many (late-packet) boots there are
        self._buckets: dict[int, list[_Boot]] = {}

    def _bucket(self, offset_s: float) -> int:
        return math.floor(offset_s / self.reboot_jump_s)

    def _boot_for(self, offset_s: float) -> _Boot | None:
        b = self._last
        if b is not None and abs(offset_s - b.off) <= self.reboot_jump_s:
            return b
        best, dist = None, self.reboot_jump_s
        k = self._bucket(offset_s)
        for members in (self._buckets.get(k - 1, ()), self._buckets.get(k, ()), self._buckets.get(k + 1, ())):
            for b in members:
                d = abs(offset_s - b.off)
                if d <= dist:
                    best, dist = b, d
        return best

    def _move(self, b: _Boot, offset_s: float) -> None:
        """Set b's offset, keeping the bucket index true."""
        old, new = self._bucket(b.off), self._bucket(offset_s)
        b.off = offset_s
        if old != new:
            self._buckets[old].remove(b)
            self._buckets.setdefault(new, []).append(b)

    def observe(self, seq: int, offset_s: float) -> tuple[int, str]:
        b = self._boot_for(offset_s)
        if b is None:
            if len(self.boots) == self.max_boots:
                gone = self.boots.pop(0)
                self._buckets[self._bucket(gone.off)].remove(gone)
                self._lost_forgotten += gone.lost
            b = _Boot(self.boots_seen, offset_s, seq, self.window)
            self.boots.append(b)
            self._buckets.setdefault(self._bucket(offset_s), []).append(b)
            self.boots_seen += 1
            self._last = b
            return b.id, "new"
        self._last = b
        self._move(b, offset_s)
        seen, w = b.seen, self.window
        if seq > b.max:
            if seq == b.max + 1:  # the common case
                seen[seq % w] = 1
            elif seq - b.max >= w:
                seen[:] = bytes(w)
                seen[seq % w] = 1
            else:  # forget the slots that held seq − w … (the previous round), mark this one
                lo, hi = (b.max + 1) % w, (seq + 1) % w
                if lo < hi:
                    seen[lo:hi] = bytes(hi - lo)
                else:
                    seen[lo:] = bytes(w - lo)
                    seen[:hi] = bytes(hi)
                seen[seq % w] = 1
            b.max = seq
            b.unique += 1
            return b.id, "new"
        if b.max - seq >= w:
            self.reordered += 1
            b.unique += 1
            b.min = min(b.min, seq)
            return b.id, "stale"
        if seen[seq % w]:
            self.duplicates += 1
            return b.id, "duplicate"
        seen[seq % w] = 1
        b.unique += 1
        if seq < b.min:
            b.min = seq
        self.reordered += 1
        return b.id, "reorder"

    def observe_many(self, seqs: np.ndarray, offsets_s: np.ndarray) -> None:
        """observe() for packets in arrival order; a run that continues the last boot's sequence
        without a jump (the common case) is taken in one step."""
        b, k = self._last, len(seqs)
        if (b is not None and k and seqs[0] == b.max + 1 and k < self.window
                and np.all(np.diff(seqs) == 1) and np.all(np.abs(offsets_s - b.off) <= self.reboot_jump_s)):
            np.frombuffer(b.seen, dtype=np.uint8)[seqs % self.window] = 1
            b.max += k
            b.unique += k
            self._move(b, float(offsets_s[-1]))
            return
        for seq, off in zip(seqs.tolist(), offsets_s.tolist()):
            self.observe(seq, off)

    @property
    def lost(self) -> int:
        """Holes in the sequence numbers of every boot (packets never received intact)."""
        return self._lost_forgotten + sum(b.lost for b in self.boots)

    def seq_ranges(self) -> list[list[int]]:
        return [[b.min, b.max] for b in self.boots]
