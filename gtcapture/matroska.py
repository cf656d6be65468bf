"""Matroska (EBML) reading: the parts of a .mkv file a depth recording needs.

Read directly from the bytes (no FFmpeg, no SDK), following the Matroska element
specification (RFC 9559): an element is an ID (1–4 bytes, its length marker kept), a size
(a variable-length integer of 1–8 bytes, marker removed; all ones = unknown size) and a body.
`scan` walks the file once, skipping frame payloads, and returns the segment's info
(TimestampScale, DateUTC), its tracks, attachments, tags and an index of every block (track,
timestamp, payload offset and length); the payloads are sliced from the memory-mapped file
only when asked for.  A file cut short (a recorder that was killed) is detected during the scan:
the index then ends at the last complete block and `truncated_at` says where the cut is.

Lacing (several frames in one block) is not supported: video recorders write one frame per
block; a laced block raises FormatError naming its place.
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

from gtcapture.errors import FormatError, InputError

# Element IDs (RFC 9559), with their length-marker bits, as they appear in the file.
EBML = 0x1A45DFA3
DOC_TYPE = 0x4282
SEGMENT = 0x18538067
INFO = 0x1549A966
TIMESTAMP_SCALE = 0x2AD7B1
DATE_UTC = 0x4461
TRACKS = 0x1654AE6B
TRACK_ENTRY = 0xAE
TRACK_NUMBER = 0xD7
TRACK_UID = 0x73C5
TRACK_NAME = 0x536E
CODEC_ID = 0x86
CODEC_PRIVATE = 0x63A2
VIDEO = 0xE0
PIXEL_WIDTH = 0xB0
PIXEL_HEIGHT = 0xBA
ATTACHMENTS = 0x1941A469
ATTACHED_FILE = 0x61A7
FILE_NAME = 0x466E
FILE_DATA = 0x465C
TAGS = 0x1254C367
TAG = 0x7373
TARGETS = 0x63C0
TAG_TRACK_UID = 0x63C5
SIMPLE_TAG = 0x67C8
TAG_NAME = 0x45A3
TAG_STRING = 0x4487
CLUSTER = 0x1F43B675
CLUSTER_TIMESTAMP = 0xE7
SIMPLE_BLOCK = 0xA3
BLOCK_GROUP = 0xA0
BLOCK = 0xA1
# The segment's own children: an unknown-sized cluster ends where one of these begins.
_SEGMENT_CHILDREN = {0x114D9B74, INFO, TRACKS, ATTACHMENTS, TAGS, CLUSTER, 0x1C53BB6B, 0x1043A770}
_UNKNOWN = -1
# Matroska's epoch for DateUTC: 2001-01-01T00:00:00 UTC, in nanoseconds.
_MATROSKA_EPOCH = datetime(2001, 1, 1, tzinfo=UTC)


@dataclass(frozen=True)
class Track:
    number: int
    uid: int
    name: str
    codec_id: str
    codec_private: bytes
    pixel_width: int | None
    pixel_height: int | None


@dataclass(frozen=True)
class Block:
    """One frame: its track, timestamp in ticks of the segment's TimestampScale, payload place."""

    track: int
    timestamp: int
    offset: int
    length: int


@dataclass
class MatroskaFile:
    """The scanned file.  `timestamp_scale_ns`: nanoseconds per timestamp tick; `date_utc`: the
    segment's recording date (None when absent); `tags`: [(TagTrackUID or 0, name, string)];
    `blocks`: every complete block in file order; `truncated_at`: the byte offset of the cut in a
    file that ends inside an element (None for a whole file)."""

    path: Path
    data: mmap.mmap | bytes
    timestamp_scale_ns: int = 1_000_000
    date_utc: datetime | None = None
    tracks: list[Track] = field(default_factory=list)
    attachments: dict[str, bytes] = field(default_factory=dict)
    tags: list[tuple[int, str, str]] = field(default_factory=list)
    blocks: list[Block] = field(default_factory=list)
    truncated_at: int | None = None

    def payload(self, block: Block) -> bytes:
        return self.data[block.offset:block.offset + block.length]

    def tag(self, name: str) -> str | None:
        """The string of the first tag with this name (any target), or None."""
        return next((s for _, n, s in self.tags if n == name), None)


class _Truncated(Exception):
    def __init__(self, offset: int):
        self.offset = offset


def _vint(data, pos: int, end: int, *, keep_marker: bool) -> tuple[int, int]:
    """A variable-length integer at pos: (value, position after it).  keep_marker for IDs."""
    if pos >= end:
        raise _Truncated(pos)
    first = data[pos]
    if first == 0:
        raise ValueError(f"invalid variable-length integer (byte 0x00) at byte {pos}")
    length = 9 - first.bit_length()
    if pos + length > end:
        raise _Truncated(pos)
    value = first if keep_marker else first & ((1 << (8 - length)) - 1)
    all_ones = value == (1 << (8 - length)) - 1
    for b in data[pos + 1:pos + length]:
        value = (value << 8) | b
        all_ones &= b == 0xFF
    if not keep_marker and all_ones:
        value = _UNKNOWN
    return value, pos + length


def _header(data, pos: int, end: int) -> tuple[int, int, int]:
    """(element id, body start, body end or _UNKNOWN) of the element at pos."""
    eid, pos = _vint(data, pos, end, keep_marker=True)
    size, pos = _vint(data, pos, end, keep_marker=False)
    return eid, pos, (_UNKNOWN if size == _UNKNOWN else pos + size)


def _children(data, start: int, end: int):
    """(id, body start, body end) of each child of a known-sized master element."""
    pos = start
    while pos < end:
        eid, body, body_end = _header(data, pos, end)
        if body_end == _UNKNOWN or body_end > end:
            raise _Truncated(pos)
        yield eid, body, body_end
        pos = body_end


def _uint(data, start: int, end: int) -> int:
    return int.from_bytes(data[start:end], "big")


def _text(data, start: int, end: int) -> str:
    return bytes(data[start:end]).rstrip(b"\x00").decode("utf-8", errors="replace")


def _read_track(data, start: int, end: int) -> Track:
    f = {"number": 0, "uid": 0, "name": "", "codec_id": "", "codec_private": b"", "w": None, "h": None}
    for eid, b, e in _children(data, start, end):
        if eid == TRACK_NUMBER:
            f["number"] = _uint(data, b, e)
        elif eid == TRACK_UID:
            f["uid"] = _uint(data, b, e)
        elif eid == TRACK_NAME:
            f["name"] = _text(data, b, e)
        elif eid == CODEC_ID:
            f["codec_id"] = _text(data, b, e)
        elif eid == CODEC_PRIVATE:
            f["codec_private"] = bytes(data[b:e])
        elif eid == VIDEO:
            for vid, vb, ve in _children(data, b, e):
                if vid == PIXEL_WIDTH:
                    f["w"] = _uint(data, vb, ve)
                elif vid == PIXEL_HEIGHT:
                    f["h"] = _uint(data, vb, ve)
    return Track(f["number"], f["uid"], f["name"], f["codec_id"], f["codec_private"], f["w"], f["h"])


def _read_tags(data, start: int, end: int, out: list) -> None:
    for eid, b, e in _children(data, start, end):
        if eid != TAG:
            continue
        uid, simple = 0, []
        for cid, cb, ce in _children(data, b, e):
            if cid == TARGETS:
                uid = next((_uint(data, tb, te) for tid, tb, te in _children(data, cb, ce) if tid == TAG_TRACK_UID), 0)
            elif cid == SIMPLE_TAG:
                kv = {sid: _text(data, sb, se) for sid, sb, se in _children(data, cb, ce) if sid in (TAG_NAME, TAG_STRING)}
                simple.append((kv.get(TAG_NAME, ""), kv.get(TAG_STRING, "")))
        out.extend((uid, name, string) for name, string in simple)


def _block(data, start: int, end: int, cluster_ts: int, where: str) -> Block:
    track, pos = _vint(data, start, end, keep_marker=False)
    if pos + 3 > end:
        raise _Truncated(start)
    rel = int.from_bytes(data[pos:pos + 2], "big", signed=True)
    flags = data[pos + 2]
    if flags & 0x06:
        raise FormatError(f"laced block (several frames in one block) at byte {start}, {where}: not supported")
    return Block(track, cluster_ts + rel, pos + 3, end - (pos + 3))


def _scan_cluster(mf: MatroskaFile, data, start: int, end: int, unknown_size: bool) -> int:
    """Index the blocks of one cluster; returns where the cluster ends."""
    ts = 0
    pos = start
    while pos < end:
        eid, body, body_end = _header(data, pos, end)
        if unknown_size and eid in _SEGMENT_CHILDREN:
            return pos
        if body_end == _UNKNOWN or body_end > end:
            raise _Truncated(pos)
        where = f"block {len(mf.blocks)}"
        if eid == CLUSTER_TIMESTAMP:
            ts = _uint(data, body, body_end)
        elif eid == SIMPLE_BLOCK:
            mf.blocks.append(_block(data, body, body_end, ts, where))
        elif eid == BLOCK_GROUP:
            for cid, cb, ce in _children(data, body, body_end):
                if cid == BLOCK:
                    mf.blocks.append(_block(data, cb, ce, ts, where))
        pos = body_end
    return pos


def _scan_segment(mf: MatroskaFile, data, start: int, end: int) -> None:
    pos = start
    while pos < end:
        eid, body, body_end = _header(data, pos, end)
        if eid == CLUSTER:
            pos = _scan_cluster(mf, data, body, end if body_end == _UNKNOWN else min(body_end, end),
                                body_end == _UNKNOWN)
            if body_end != _UNKNOWN and body_end > end:
                raise _Truncated(pos)
            continue
        if body_end == _UNKNOWN or body_end > end:
            raise _Truncated(pos)
        if eid == INFO:
            for cid, cb, ce in _children(data, body, body_end):
                if cid == TIMESTAMP_SCALE:
                    mf.timestamp_scale_ns = _uint(data, cb, ce)
                elif cid == DATE_UTC:
                    ns = int.from_bytes(data[cb:ce], "big", signed=True)
                    mf.date_utc = _MATROSKA_EPOCH + timedelta(microseconds=ns / 1000)
        elif eid == TRACKS:
            mf.tracks.extend(_read_track(data, b, e) for tid, b, e in _children(data, body, body_end)
                             if tid == TRACK_ENTRY)
        elif eid == ATTACHMENTS:
            for aid, ab, ae in _children(data, body, body_end):
                if aid == ATTACHED_FILE:
                    kv = {k: (b, e) for k, b, e in _children(data, ab, ae) if k in (FILE_NAME, FILE_DATA)}
                    if FILE_NAME in kv and FILE_DATA in kv:
                        mf.attachments[_text(data, *kv[FILE_NAME])] = bytes(data[slice(*kv[FILE_DATA])])
        elif eid == TAGS:
            _read_tags(data, body, body_end, mf.tags)
        pos = body_end


def scan(path: str | Path) -> MatroskaFile:
    """Scan a Matroska file (see the module docstring).  Raises InputError for a missing file and
    FormatError naming the file when it is not Matroska or its structure is broken."""
    path = Path(path)
    if not path.is_file():
        raise InputError("missing recording", source=str(path))
    with path.open("rb") as f:
        size = path.stat().st_size
        data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    mf = MatroskaFile(path, data)
    try:
        eid, body, body_end = _header(data, 0, size)
        if eid != EBML:
            raise FormatError("not a Matroska file (no EBML header)", source=str(path))
        doc_type = next((_text(data, b, e) for i, b, e in _children(data, body, body_end) if i == DOC_TYPE), "")
        if doc_type not in ("matroska", "webm"):
            raise FormatError(f"EBML document type is {doc_type!r}, expected 'matroska'", source=str(path))
        eid, body, seg_end = _header(data, body_end, size)
        if eid != SEGMENT:
            raise FormatError("no Matroska Segment after the EBML header", source=str(path))
    except _Truncated:
        raise FormatError(f"not a Matroska file: {size} bytes end inside the EBML header", source=str(path)) from None
    except ValueError as e:
        if isinstance(e, FormatError):
            raise
        raise FormatError(f"not a Matroska file ({e})", source=str(path)) from None
    try:
        _scan_segment(mf, data, body, size if seg_end == _UNKNOWN else min(seg_end, size))
        if seg_end != _UNKNOWN and seg_end > size:
            raise _Truncated(size)
    except _Truncated as t:
        mf.truncated_at = t.offset
    except ValueError as e:
        if isinstance(e, FormatError):
            raise
        raise FormatError(f"broken EBML structure: {e}", source=str(path)) from None
    return mf
