"""Reading BVH files (the format: gtcapture/bvh.py's docstring and docs/bvh.md).

The parser is hand-written (line based) because no maintained library reads names with spaces,
position channels on every joint and reports the file line of an error.  It reads in three
steps: the HIERARCHY (a recursive descent over joint blocks), the MOTION header (frame count
and frame time), the frame lines.  Every error is a FormatError naming the file and line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gtcapture.bvh import POSITION_CHANNELS, ROTATION_CHANNELS, Bvh, BvhSkeleton
from gtcapture.errors import FormatError


class _Lines:
    """Non-blank lines with their 1-based numbers; names the file in errors."""

    def __init__(self, text: str, source: str):
        self.source = source
        raw = text.splitlines()  # handles LF, CRLF and lone CR line ends
        self.items = [(i + 1, s.strip()) for i, s in enumerate(raw) if s.strip()]
        self.pos = 0
        self.last_line = len(raw)

    def error(self, message: str, line: int | None = None) -> FormatError:
        return FormatError(message, source=self.source, line=line)

    def next(self, expecting: str) -> tuple[int, str]:
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of file, expected {expecting}", self.last_line)
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, token: str, what: str) -> None:
        ln, tok = self.next(f"{token!r} {what}")
        if tok != token:
            raise self.error(f"expected {token!r} {what}, found {tok[:40]!r}", ln)


def _floats(tokens: list[str], lines: _Lines, line: int, what: str) -> np.ndarray:
    values = []
    for t in tokens:
        try:
            values.append(float(t))
        except ValueError:
            raise lines.error(f"{what}: {t!r} is not a number", line) from None
    out = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise lines.error(f"{what}: NaN or infinite value", line)
    return out


def _split_header(text: str, keyword: str) -> tuple[str, bool]:
    """'JOINT name {' → ('name', True): the name is the rest of the line, maybe with spaces."""
    rest = text[len(keyword):].strip()
    opens = rest.endswith("{")
    if opens:
        rest = rest[:-1].rstrip()
    return rest, opens


@dataclass
class _Hierarchy:
    """The joints read so far, in file order (parents before children)."""

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[np.ndarray | None] = field(default_factory=list)
    channels: list[tuple[str, ...]] = field(default_factory=list)
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    def add(self, name: str, parent: int) -> int:
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append(None)
        self.channels.append(())
        return len(self.names) - 1

    def skeleton(self) -> BvhSkeleton:
        return BvhSkeleton(tuple(self.names), np.array(self.parents), np.array(self.offsets), tuple(self.channels),
                           self.end_sites)


def _channels(words: list[str], name: str, lines: _Lines, ln: int) -> tuple[str, ...]:
    """'CHANNELS n c1 … cn' of joint `name` → (c1, …, cn), checked."""
    if len(words) < 2 or not words[1].isdigit():
        raise lines.error(f"CHANNELS of {name!r} must start with a count", ln)
    n = int(words[1])
    chans = tuple(words[2:])
    if len(chans) != n:
        raise lines.error(f"CHANNELS of {name!r} says {n} but lists {len(chans)}", ln)
    for c in chans:
        if c not in POSITION_CHANNELS + ROTATION_CHANNELS:
            raise lines.error(f"unknown channel {c!r} on {name!r}; known: "
                              f"{', '.join(POSITION_CHANNELS + ROTATION_CHANNELS)}", ln)
    if len(set(chans)) != n:
        raise lines.error(f"repeated channel in CHANNELS of {name!r}", ln)
    return chans


def _end_site(h: _Hierarchy, j: int, tok: str, lines: _Lines, ln: int) -> None:
    """An 'End Site { OFFSET x y z }' block inside joint j, from its header line `tok`."""
    name = h.names[j]
    rest, has_open = _split_header(tok, "End")
    if rest != "Site":
        raise lines.error(f"expected 'End Site', found {tok[:40]!r}", ln)
    if j in h.end_sites:
        raise lines.error(f"second End Site in joint {name!r}", ln)
    if not has_open:
        lines.expect("{", "after End Site")
    ln2, tok2 = lines.next("OFFSET of End Site")
    w2 = tok2.split()
    if w2[0] != "OFFSET" or len(w2) != 4:
        raise lines.error(f"End Site of {name!r} needs 'OFFSET x y z', found {tok2[:40]!r}", ln2)
    h.end_sites[j] = _floats(w2[1:], lines, ln2, f"End Site OFFSET of {name!r}")
    lines.expect("}", f"closing End Site of {name!r}")


def _joint(h: _Hierarchy, name: str, parent: int, header_line: int, has_open: bool, lines: _Lines) -> None:
    """A joint block (its header read): OFFSET, CHANNELS, nested JOINT and End Site blocks, '}'."""
    if not has_open:
        lines.expect("{", f"after joint {name!r}")
    j = h.add(name, parent)
    while True:
        ln, tok = lines.next(f"'}}' closing joint {name!r} opened on line {header_line}")
        words = tok.split()
        key = words[0]
        if key == "OFFSET":
            if len(words) != 4:
                raise lines.error(f"OFFSET of {name!r} needs 3 numbers, got {len(words) - 1}", ln)
            h.offsets[j] = _floats(words[1:], lines, ln, f"OFFSET of {name!r}")
        elif key == "CHANNELS":
            h.channels[j] = _channels(words, name, lines, ln)
        elif key == "JOINT":
            child, child_open = _split_header(tok, "JOINT")
            if not child:
                raise lines.error("JOINT without a name", ln)
            if child in h.names:
                raise lines.error(f"duplicate joint name {child!r}", ln)
            _joint(h, child, j, ln, child_open, lines)
        elif key == "End":
            _end_site(h, j, tok, lines, ln)
        elif tok == "}":
            if h.offsets[j] is None:
                raise lines.error(f"joint {name!r} (line {header_line}) has no OFFSET", ln)
            return
        elif key in ("MOTION", "ROOT"):
            raise lines.error(f"unbalanced braces: {key} inside joint {name!r} opened on line {header_line}", ln)
        else:
            raise lines.error(f"unexpected {tok[:40]!r} in joint {name!r}", ln)


def _hierarchy(lines: _Lines) -> BvhSkeleton:
    """HIERARCHY and its ROOT blocks, up to and including the MOTION line."""
    line, s = lines.next("HIERARCHY")
    if s != "HIERARCHY":
        raise lines.error(f"expected HIERARCHY, found {s[:40]!r}", line)
    h = _Hierarchy()
    line, s = lines.next("ROOT")
    while s != "MOTION":
        if s.split()[0] != "ROOT":
            raise lines.error("unbalanced braces: '}' with no open joint" if s == "}"
                              else f"expected ROOT or MOTION, found {s[:40]!r}", line)
        root, root_open = _split_header(s, "ROOT")
        if not root:
            raise lines.error("ROOT without a name", line)
        if root in h.names:
            raise lines.error(f"duplicate joint name {root!r}", line)
        _joint(h, root, -1, line, root_open, lines)
        line, s = lines.next("MOTION")
    if not h.names:
        raise lines.error("no ROOT joint before MOTION", line)
    return h.skeleton()


def _motion_header(lines: _Lines) -> tuple[int, float]:
    """'Frames: F' and 'Frame Time: dt' → (F, dt seconds)."""
    line, s = lines.next("'Frames: N'")
    key, _, value = s.partition(":")
    if key.strip() != "Frames" or not value.strip().isdigit():
        raise lines.error(f"expected 'Frames: <count>', found {s[:40]!r}", line)
    n_frames = int(value)
    line, s = lines.next("'Frame Time: dt'")
    key, _, value = s.partition(":")
    if key.split() != ["Frame", "Time"]:
        raise lines.error(f"expected 'Frame Time: <seconds>', found {s[:40]!r}", line)
    frame_time = _floats(value.split(), lines, line, "Frame Time")
    if frame_time.shape != (1,) or frame_time[0] <= 0:
        raise lines.error(f"Frame Time must be one positive number of seconds, found {value.strip()!r}", line)
    return n_frames, float(frame_time[0])


def _frames(lines: _Lines, n_frames: int, n_channels: int) -> np.ndarray:
    """The remaining lines as (n_frames, n_channels) float64 channel values."""
    data = lines.items[lines.pos:]
    if len(data) != n_frames:
        where = data[n_frames][0] if len(data) > n_frames else lines.last_line
        raise lines.error(f"'Frames: {n_frames}' but the file has {len(data)} motion lines"
                          + (" (truncated MOTION section?)" if len(data) < n_frames else ""), where)
    motion = np.empty((n_frames, n_channels), dtype=np.float64)
    for f, (ln, row) in enumerate(data):
        tokens = row.split()
        if len(tokens) != n_channels:
            raise lines.error(f"frame {f} has {len(tokens)} values, the hierarchy has {n_channels} channels", ln)
        motion[f] = _floats(tokens, lines, ln, f"frame {f}")
    return motion


def parse_bvh(text: str, source: str = "<string>") -> Bvh:
    """Parse BVH text (see read_bvh); `source` names it in errors."""
    lines = _Lines(text, source)
    skeleton = _hierarchy(lines)
    n_frames, frame_time_s = _motion_header(lines)
    return Bvh(skeleton, frame_time_s, _frames(lines, n_frames, skeleton.n_channels))


def read_bvh(path: str | os.PathLike) -> Bvh:
    """Read a BVH file.  Raises FormatError naming the file and line for a malformed file."""
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    return parse_bvh(text, source=str(path))
