"""Wire format v1: layout, round trips, damage classification, sequence tracking."""

import struct
import zlib

import numpy as np
import pytest

from fusion import wire
from fusion.garment import load_garment
from gtcapture.errors import InputError

GARMENT = load_garment()
LAYOUTS = wire.cpu_layouts(GARMENT)


def _random_stream(layout, n, rng, t0_us=5_000_000):
    t = t0_us + np.cumsum(rng.integers(1300, 1330, n)).astype(np.int64)
    imu = rng.normal(0, 10, (n, layout.n_imu, 3, 3)).astype(np.float32)
    ir = rng.uniform(0, 200, (n, layout.n_ir)).astype(np.float32) if layout.n_ir else None
    fresh = rng.integers(0, 1 << 16, n).astype(np.uint16)
    return t, fresh, imu, ir


@pytest.mark.parametrize("cpu", sorted(LAYOUTS))
def test_round_trip_is_bit_exact(cpu, rng):
    layout = LAYOUTS[cpu]
    n = 5 * layout.samples_per_packet + 2
    t, fresh, imu, ir = _random_stream(layout, n, rng)
    imu[3, 0, 1, 2] = np.nan
    packets = wire.encode_packets(layout, 7, t, fresh, imu, ir)
    assert len(packets) == 6
    dec = wire.decode_datagrams(packets, LAYOUTS)
    assert np.all(dec.status == wire.STATUS_OK)
    np.testing.assert_array_equal(dec.seq, 7 + np.arange(6))
    s = dec.samples[cpu]
    np.testing.assert_array_equal(s["t_cpu_us"], t)
    np.testing.assert_array_equal(s["fresh"], fresh)
    assert s["imu"].tobytes() == imu.tobytes()  # NaN-aware bitwise equality
    if layout.n_ir:
        np.testing.assert_array_equal(s["ir"], ir)
    np.testing.assert_array_equal(s["packet"], np.repeat(np.arange(6), [layout.samples_per_packet] * 5 + [2]))


def test_every_cpu_fills_at_most_1600_bytes():
    n_floats = 0
    for layout in LAYOUTS.values():
        k = layout.samples_per_packet
        assert wire.packet_size(layout.n_imu, layout.n_ir, k) <= wire.MAX_PAYLOAD_BYTES
        assert wire.packet_size(layout.n_imu, layout.n_ir, k + 1) > wire.MAX_PAYLOAD_BYTES
        n_floats += layout.n_imu * 9 + layout.n_ir
    # the garment's 38 IMUs and 8 IR sensors all appear on the wire exactly once
    assert sorted(i for lay in LAYOUTS.values() for i in lay.imu_ids) == list(range(len(GARMENT.imus)))
    assert n_floats == 9 * len(GARMENT.imus) + len(GARMENT.ir_sensors)


def test_bytes_are_where_the_document_says(rng):
    """An independent struct-based reader of docs/wire-format.md agrees with the numpy encoder."""
    layout = LAYOUTS[5]
    t, fresh, imu, ir = _random_stream(layout, 2, rng)
    (pk,) = wire.encode_packets(layout, 42, t, fresh, imu, ir)
    magic, ver, cpu, n_imu, n_ir, seq, t0, n_s, flags, lcrc = struct.unpack_from("<4sBBBBIQHHI", pk, 0)
    assert (magic, ver, cpu, n_imu, n_ir, seq, t0, n_s, flags) == (b"GTWR", 1, 5, 4, 4, 42, t[0], 2, 0)
    assert lcrc == zlib.crc32(struct.pack("<9h", *layout.imu_ids, -1, *layout.ir_ids))
    rec = 6 + 4 * (9 * n_imu + n_ir)
    for k in range(2):
        off = 28 + k * rec
        rel, fr = struct.unpack_from("<IH", pk, off)
        vals = struct.unpack_from(f"<{9 * n_imu + n_ir}f", pk, off + 6)
        assert rel == t[k] - t[0] and fr == fresh[k]
        np.testing.assert_array_equal(np.array(vals[:36], np.float32).reshape(4, 3, 3), imu[k])
        np.testing.assert_array_equal(np.array(vals[36:], np.float32), ir[k])
    assert len(pk) == 28 + 2 * rec + 4
    assert struct.unpack_from("<I", pk, len(pk) - 4)[0] == zlib.crc32(pk[:-4])


def test_damaged_datagrams_are_classified_never_raised(rng):
    layout = LAYOUTS[1]
    t, fresh, imu, ir = _random_stream(layout, 3 * layout.samples_per_packet, rng)
    good = wire.encode_packets(layout, 0, t, fresh, imu, ir)
    flipped = bytearray(good[1])
    flipped[100] ^= 0x40
    other = wire.CpuLayout(1, (0, 1, 2, 3, 4, 5), ())  # same size, different sensor ids
    foreign = wire.encode_packets(other, 0, t[:2], fresh[:2], imu[:2], None)[0]
    bad_magic = b"XXXX" + good[2][4:]
    datagrams = [good[0], bytes(flipped), good[2][:-1], b"", b"\x00" * 10, bad_magic, foreign,
                 rng.bytes(1600), good[2]]
    dec = wire.decode_datagrams(datagrams, LAYOUTS)
    assert dec.status.tolist() == [wire.STATUS_OK, wire.STATUS_CRC, wire.STATUS_TRUNCATED, wire.STATUS_MALFORMED,
                                   wire.STATUS_MALFORMED, wire.STATUS_MALFORMED, wire.STATUS_LAYOUT,
                                   wire.STATUS_MALFORMED, wire.STATUS_OK]
    assert len(dec.samples[1]["t_cpu_us"]) == 2 * layout.samples_per_packet


def test_random_mutations_never_pass_as_valid(rng):
    layout = LAYOUTS[8]
    t, fresh, imu, ir = _random_stream(layout, 60, rng)
    good = wire.encode_packets(layout, 0, t, fresh, imu, ir)
    mutated = []
    for i in range(2000):
        b = bytearray(good[i % len(good)])
        kind = i % 3
        if kind == 0:
            for w in rng.integers(0, len(b), rng.integers(1, 6)):
                b[w] ^= int(rng.integers(1, 256))
        elif kind == 1:
            b = b[:int(rng.integers(0, len(b)))]
        else:
            b = b + rng.bytes(int(rng.integers(1, 50)))
        mutated.append(bytes(b))
    dec = wire.decode_datagrams(mutated, LAYOUTS)
    ok = dec.status == wire.STATUS_OK
    assert all(mutated[i] in good for i in np.flatnonzero(ok))  # only an unchanged packet decodes
    assert ok.sum() < 10


def test_encoder_refuses_bad_shapes(rng):
    layout = LAYOUTS[0]
    t, fresh, imu, ir = _random_stream(layout, 4, rng)
    with pytest.raises(InputError):
        wire.encode_packets(layout, 0, t, fresh, imu[:, :1], None)
    with pytest.raises(InputError):
        wire.encode_packets(layout, 0, t[::-1], fresh, imu, None)
    with pytest.raises(InputError):
        wire.encode_packets(layout, 0, t, fresh, imu, None, samples_per_packet=layout.samples_per_packet + 1)


def test_sequence_tracker_counts_duplicates_reorders_losses_and_boots():
    tr = wire.SequenceTracker(window=64)
    arrivals = [0, 1, 2, 4, 3, 3, 7, 8, 5, 9]  # 3 dup; 3 and 5 reordered; 6 lost
    kinds = [tr.observe(s, 100.0)[1] for s in arrivals]
    assert kinds.count("duplicate") == 1 and tr.duplicates == 1
    assert tr.reordered == 2 and tr.lost == 1
    # a reboot: the clock restarts, host − cpu jumps by the uptime; seq restarts at 0
    b, kind = tr.observe(0, 160.0)
    assert (b, kind) == (1, "new") and tr.boots_seen == 2
    assert tr.observe(1, 160.0) == (1, "new")
    assert tr.observe(10, 100.001) == (0, "new")  # a late packet of the old boot still finds it
    assert tr.lost == 1
    # a window's worth of sequence numbers later the bitmap has wrapped without false duplicates
    for s in range(11, 11 + 200):
        if s != 15:
            assert tr.observe(s, 100.0)[1] == "new"
    assert tr.lost == 2
    # older than the window: cannot be checked for duplicates, taken as a late new packet
    assert tr.observe(15, 100.0)[1] == "stale"
    assert tr.lost == 1 and tr.reordered == 3


def test_bulk_sequence_updates_agree_with_one_at_a_time(rng):
    seqs = list(range(3000))
    for i in rng.choice(3000, 150, replace=False):  # losses
        seqs[i] = -1
    seqs = [s for s in seqs if s >= 0]
    for i in rng.choice(len(seqs) - 3, 60, replace=False):  # swaps (reorders)
        seqs[i], seqs[i + 2] = seqs[i + 2], seqs[i]
    for i in sorted(rng.choice(len(seqs), 40, replace=False), reverse=True):  # duplicates
        seqs.insert(i + 1, seqs[i])
    offs = [50.0] * len(seqs)
    seqs += list(range(500))  # a reboot: host − cpu jumps
    offs += [80.0] * 500
    one, bulk = wire.SequenceTracker(), wire.SequenceTracker()
    for s, o in zip(seqs, offs):
        one.observe(s, o)
    seqs, offs = np.array(seqs), np.array(offs)
    cut = np.sort(rng.choice(np.arange(1, len(seqs)), 200, replace=False))
    for a, b in zip(np.r_[0, cut], np.r_[cut, len(seqs)]):
        bulk.observe_many(seqs[a:b], offs[a:b])
    assert (one.lost, one.duplicates, one.reordered, one.boots_seen) == \
        (bulk.lost, bulk.duplicates, bulk.reordered, bulk.boots_seen) == (150, 40, one.reordered, 2)
    assert one.reordered > 0


def test_boot_matching_looks_at_a_few_boots_however_many_late_packets_made_their_own(monkeypatch, rng):
    """Each packet delayed past reboot_jump_s starts a one-packet "boot"; matching a packet to a
    boot must not scan them all (that made ingest quadratic in the number of late packets)."""
    reads = [0]

    class CountingBoot(wire._Boot):
        __slots__ = ("_off",)

        @property
        def off(self):
            reads[0] += 1
            return self._off

        @off.setter
        def off(self, v):
            self._off = v

    monkeypatch.setattr(wire, "_Boot", CountingBoot)
    tr = wire.SequenceTracker(max_boots=1 << 30)
    n_late = 3000
    late_offsets = 100.0 + 1.5 * (1 + rng.permutation(n_late))  # each > 1 s from the others
    for i, off in enumerate(late_offsets):
        assert tr.observe(2 * i, 100.0)[0] == 0  # the steady stream, its own boot
        tr.observe(2 * i + 1, float(off))  # a late packet of it, too late to match
    assert tr.boots_seen == n_late + 1
    reads[0] = 0
    for i in range(1000):  # alternating late/steady: every steady packet misses the last boot
        tr.observe(10 ** 5 + i, 100.0)
        tr.observe(10 ** 5 + i, float(late_offsets[i]))  # joins its late boot, a duplicate seq elsewhere
    assert reads[0] / 2000 < 20
    assert tr.boots_seen == n_late + 1
