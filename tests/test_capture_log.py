"""Capture log: exact round trip, torn tails, appending, refusing foreign files."""

import struct

import numpy as np
import pytest

from fusion import capture_log
from gtcapture.errors import FormatError, InputError


def _datagrams(rng, n=50):
    return [rng.bytes(int(k)) for k in rng.integers(0, 1600, n)] + [b"", rng.bytes(capture_log.MAX_DATAGRAM_BYTES)]


def test_round_trip_exact(tmp_path, rng):
    data = _datagrams(rng)
    t = 1.7e9 + np.cumsum(rng.uniform(0, 0.01, len(data)))
    path = capture_log.write_capture_log(tmp_path / "packets.bin", t, data)
    log = capture_log.read_capture_log(path)
    assert len(log) == len(data) and log.torn_tail_bytes == 0 and log.torn_reason is None
    assert [log.datagram(i) for i in range(len(log))] == data
    np.testing.assert_array_equal(log.t_host_s, t)
    # the layout is the documented one: 16-byte header, then u32 length + f64 time + bytes
    raw = path.read_bytes()
    assert raw[:8] == b"GTCAPLOG" and struct.unpack_from("<HHI", raw, 8) == (1, 16, 0)
    assert struct.unpack_from("<Id", raw, 16) == (len(data[0]), t[0])
    assert raw[28:28 + len(data[0])] == data[0]


def test_every_cut_keeps_every_complete_record(tmp_path, rng):
    data = [rng.bytes(int(k)) for k in rng.integers(1, 40, 6)]
    t = np.arange(len(data), dtype=float)
    full = capture_log.file_header() + capture_log.encode_records(t, data)
    ends = np.cumsum([16] + [12 + len(d) for d in data])  # file offsets after each record
    for cut in range(16, len(full) + 1):
        log = capture_log.parse_capture_log(full[:cut])
        n_complete = int(np.searchsorted(ends, cut, side="right")) - 1
        assert len(log) == n_complete
        assert [log.datagram(i) for i in range(len(log))] == data[:n_complete]
        assert log.torn_tail_bytes == cut - ends[n_complete]
        assert (log.torn_reason is None) == (log.torn_tail_bytes == 0)


def test_writer_appends_and_cuts_a_torn_tail(tmp_path, rng):
    path = tmp_path / "w" / "packets.bin"
    with capture_log.CaptureLogWriter(path) as w:
        w.append(1.0, b"first")
        w.append(2.0, b"second")
    with path.open("ab") as f:  # a record the writer never finished
        f.write(struct.pack("<Id", 100, 3.0) + b"x" * 10)
    assert capture_log.read_capture_log(path).torn_tail_bytes == 22
    with capture_log.CaptureLogWriter(path) as w:
        w.append(4.0, b"third")
        assert w.records == 1
    log = capture_log.read_capture_log(path)
    assert [log.datagram(i) for i in range(len(log))] == [b"first", b"second", b"third"]
    assert log.torn_tail_bytes == 0 and log.t_host_s.tolist() == [1.0, 2.0, 4.0]
    kept = list(path.parent.glob("packets.bin.torn-at-*"))  # the cut bytes are kept beside the log
    assert len(kept) == 1 and kept[0].read_bytes() == struct.pack("<Id", 100, 3.0) + b"x" * 10


def test_damage_inside_the_log_is_never_cut(tmp_path, rng):
    path = tmp_path / "packets.bin"
    data = [bytes(rng.integers(0, 256, 30000, dtype=np.uint8)) for _ in range(6)]
    capture_log.write_capture_log(path, np.arange(6.0), data)
    raw = bytearray(path.read_bytes())
    first = capture_log.FILE_HEADER.size + capture_log.RECORD_HEADER.size + len(data[0])
    raw[first:first + 4] = struct.pack("<I", 10**6)  # record 2's length byte flipped
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="damaged at byte"):
        capture_log.CaptureLogWriter(path)
    assert path.read_bytes() == bytes(raw)  # intact records after the damage are still there


def test_one_writer_at_a_time(tmp_path):
    path = tmp_path / "packets.bin"
    with capture_log.CaptureLogWriter(path):
        with pytest.raises(InputError, match="another process"):
            capture_log.CaptureLogWriter(path)
    capture_log.CaptureLogWriter(path).close()  # released on close


def test_foreign_and_missing_files_are_refused(tmp_path):
    with pytest.raises(InputError, match="missing"):
        capture_log.read_capture_log(tmp_path / "none.bin")
    other = tmp_path / "notes.txt"
    other.write_bytes(b"hello, this is not a capture log at all")
    with pytest.raises(FormatError, match="not a capture log"):
        capture_log.read_capture_log(other)
    with pytest.raises(FormatError):
        capture_log.CaptureLogWriter(other)
    assert other.read_bytes().startswith(b"hello")  # never touched
    with pytest.raises(InputError):
        capture_log.write_capture_log(tmp_path / "x.bin", [1.0], [b"a", b"b"])


def test_garbled_length_stops_the_walk(tmp_path):
    raw = capture_log.file_header() + capture_log.encode_records([1.0], [b"ok"]) + struct.pack("<Id", 10**6, 2.0)
    log = capture_log.parse_capture_log(raw)
    assert len(log) == 1 and log.torn_tail_bytes == 12 and "not a record" in log.torn_reason


def test_vectored_writes_make_the_same_file(tmp_path, rng):
    data = _datagrams(rng, 20)
    t = np.arange(len(data), dtype=float)
    with capture_log.CaptureLogWriter(tmp_path / "v.bin") as w:
        w.write_vectors([struct.pack("<Id", len(d), ti) + d for ti, d in zip(t, data)])
        assert w.records == len(data)
    expected = capture_log.write_capture_log(tmp_path / "a.bin", t, data)
    assert (tmp_path / "v.bin").read_bytes() == expected.read_bytes()
