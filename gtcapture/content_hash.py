"""Content digests of files and directories, and the stage keys built from them.

A digest names what a file holds, not where or when it was written: copying a dataset (rsync
without -t, a fresh clone, a tar extract) keeps every digest.  A ``.npz`` file's digest covers its
arrays (name, dtype, shape, bytes) and not the zip container, whose members carry the time they
were written (a damaged one's digest is of its bytes).  A directory's digest covers the relative
path and digest of every file under it.

Hashing a 75 s trial's depth streams reads gigabytes, so `DigestCache` keeps digests in a JSON
file keyed by path and reuses one while the file's size, inode and mtime (for a directory: those
of every file under it) are unchanged.

A stage key is the SHA-256 of a JSON document of the stage's parts (input digests, settings,
code version); `changed_parts` names the parts that differ between two such documents.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from gtcapture import atomic

CHUNK_BYTES = 1 << 20


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's content (of its arrays for a readable ``.npz``)."""
    path = Path(path)
    h = hashlib.sha256()
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                for name in sorted(z.files):
                    a = np.ascontiguousarray(z[name])
                    h.update(json.dumps([name, a.dtype.str, a.shape]).encode())
                    h.update(a.tobytes())
            return h.hexdigest()
        except (ValueError, OSError, EOFError):  # not an array archive (damaged?): its bytes
            h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(CHUNK_BYTES):
            h.update(block)
    return h.hexdigest()


def _files_under(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file())


def stat_fingerprint(path: str | os.PathLike) -> list:
    """What the cache compares: [size, inode, mtime_ns] of a file; for a directory the
    [relative path, size, inode, mtime_ns] of every file under it."""
    path = Path(path)
    if path.is_dir():
        out = []
        for p in _files_under(path):
            s = p.stat()
            out.append([p.relative_to(path).as_posix(), s.st_size, s.st_ino, s.st_mtime_ns])
        return out
    s = path.stat()
    return [s.st_size, s.st_ino, s.st_mtime_ns]


def tree_digest(path: str | os.PathLike, digest=file_digest) -> str:
    """SHA-256 over (relative path, digest) of every file under directory `path`."""
    path = Path(path)
    h = hashlib.sha256()
    for p in _files_under(path):
        h.update(f"{p.relative_to(path).as_posix()}\0{digest(p)}\n".encode())
    return h.hexdigest()


class DigestCache:
    """Digests of files and directories under `root`, kept in the JSON file `path` between runs.

    `digest(p)` returns the cached digest while `stat_fingerprint(p)` is unchanged and hashes
    the content otherwise; "missing" for a path that does not exist.  `save()` writes the cache
    atomically (call it from one process only).
    """

    def __init__(self, root: str | os.PathLike, path: str | os.PathLike | None = None):
        self.root = Path(root).resolve()
        self.path = None if path is None else Path(path)
        self._entries: dict[str, dict] = {}
        self._dirty = False
        if self.path is not None and self.path.is_file():
            try:
                self._entries = json.loads(self.path.read_text(encoding="utf-8"))["entries"]
            except (json.JSONDecodeError, KeyError, TypeError):
                self._entries = {}  # a damaged cache only costs a rehash

    def _name(self, path: Path) -> str:
        path = Path(path).resolve()
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return path.as_posix()

    def digest(self, path: str | os.PathLike) -> str:
        path = Path(path)
        if not path.exists():
            return "missing"
        name, fingerprint = self._name(path), stat_fingerprint(path)
        entry = self._entries.get(name)
        if entry is not None and entry["stat"] == fingerprint:
            return entry["sha256"]
        value = tree_digest(path, self.digest) if path.is_dir() else file_digest(path)
        self.put(path, fingerprint, value)
        return value

    def put(self, path: str | os.PathLike, fingerprint: list, sha256: str) -> None:
        """Remember a digest computed elsewhere (e.g. by the worker that wrote the file)."""
        self._entries[self._name(Path(path))] = {"stat": fingerprint, "sha256": sha256}
        self._dirty = True

    def save(self) -> None:
        if self.path is not None and self._dirty:
            atomic.write_json(self.path, {"format": "gtcapture-digest-cache", "entries": self._entries})
            self._dirty = False


def stage_key(parts: dict) -> str:
    """SHA-256 hex of the parts as canonical JSON (sorted keys, no whitespace)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def changed_parts(old: dict | None, new: dict, prefix: str = "") -> list[str]:
    """Dotted names of the leaves of `new` that differ from (or are absent in) `old`, and of
    the leaves of `old` that `new` lacks."""
    old = old or {}
    out = []
    for k in sorted(set(old) | set(new)):
        name = f"{prefix}{k}"
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += changed_parts(a, b, name + ".")
        elif a != b:
            out.append(name)
    return out
