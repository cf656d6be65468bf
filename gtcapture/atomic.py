"""Atomic file writes: write a temporary file beside the target, fsync, then rename.

A crash never leaves a half-written file under the final name.  `overwrite=False` refuses to
replace an existing file, so nothing recorded is lost silently.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates 0600 files; a finished output gets the mode an ordinary open() would give it
# (0666 less the umask), so the other users of a shared dataset can read it.
_FILE_MODE = 0o666 & ~_umask()


@contextmanager
def replacing(path: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside `path` for a writer that needs a file name (a library that
    writes the file itself); when the block ends normally the file is fsynced and takes the final
    name, otherwise it is removed.  Raises FileExistsError if `path` exists and not overwrite."""
    path = Path(path)
    if not overwrite and path.exists():
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _FILE_MODE)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:  # link fails if the name exists, even if another writer created it after our check
            os.link(tmp, path)
            os.unlink(tmp)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> Path:
    """Write `data` to `path` atomically; raises FileExistsError if it exists and not overwrite."""
    with replacing(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str, *, overwrite: bool = True) -> Path:
    return write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_json(path: str | os.PathLike, obj, *, overwrite: bool = True) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n", overwrite=overwrite)


def write_npz(path: str | os.PathLike, *, overwrite: bool = True, **arrays: np.ndarray) -> Path:
    """Write arrays to a compressed .npz atomically."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return write_bytes(path, buf.getvalue(), overwrite=overwrite)
