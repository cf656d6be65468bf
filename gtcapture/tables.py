"""CSV tables: the one writer and reader every stage uses for its .csv files.

A table is a header of column names and rows of cells.  Floats are written with a format per
column (default four decimals, enough for degrees and millimetres in reports; pass "{!r}" for an
exact round trip of a float64); NaN is written as an empty cell and read back as NaN.  Writes are
atomic (gtcapture.atomic), so a crash never leaves a half-written table under its final name.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from gtcapture import atomic
from gtcapture.errors import FormatError, InputError

DEFAULT_FLOAT_FORMAT = "{:.4f}"


def _cell(value, float_format: str) -> str:
    if isinstance(value, (float, np.floating)):
        return "" if math.isnan(value) else float_format.format(float(value))
    if isinstance(value, np.integer):
        return str(int(value))
    return str(value)


def format_csv(header: Sequence[str], rows: Iterable[Sequence], *,
               float_format: str | Sequence[str] = DEFAULT_FLOAT_FORMAT) -> str:
    """CSV text of a header and rows; `float_format` is one format for every column or one per column."""
    formats = [float_format] * len(header) if isinstance(float_format, str) else list(float_format)
    if len(formats) != len(header):
        raise InputError(f"{len(formats)} float formats for {len(header)} columns")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        if len(row) != len(header):
            raise InputError(f"a row of {len(row)} cells under a header of {len(header)} columns")
        w.writerow([_cell(v, f) for v, f in zip(row, formats)])
    return buf.getvalue()


def write_csv(path: str | os.PathLike, header: Sequence[str], rows: Iterable[Sequence], *,
              float_format: str | Sequence[str] = DEFAULT_FLOAT_FORMAT, overwrite: bool = True) -> Path:
    """Write a table atomically (see format_csv); overwrite=False refuses to replace a file."""
    return atomic.write_text(path, format_csv(header, rows, float_format=float_format), overwrite=overwrite)


def read_csv_rows(path: str | os.PathLike, *, required: Sequence[str] = (), what: str = "table"
                  ) -> tuple[list[str], list[list[str]]]:
    """Read a table's header and rows of text cells.

    Raises InputError when the file is missing and FormatError naming the file and line when it
    is empty, the header lacks a `required` column, or a row's length differs from the header's.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing {what}", source=str(path))
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise FormatError(f"empty {what}: expected a header line", source=str(path), line=1)
    header = rows[0]
    missing = [c for c in required if c not in header]
    if missing:
        raise FormatError(f"header lacks the columns {missing}", source=str(path), line=1)
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise FormatError(f"{len(row)} cells under a header of {len(header)} columns", source=str(path),
                              line=line_no)
    return header, rows[1:]


def parse_number(cell: str) -> float:
    """A table cell as a float: empty (or "nan") is NaN; raises ValueError for anything else."""
    return float(cell) if cell.strip() else math.nan


def read_csv_numeric(path: str | os.PathLike, *, required: Sequence[str] = (), what: str = "table"
                     ) -> dict[str, np.ndarray]:
    """Read a numeric table → {column: (N,) float64}, empty cells as NaN (errors as read_csv_rows,
    and FormatError naming the line when a cell is not a number)."""
    header, rows = read_csv_rows(path, required=required, what=what)
    values = np.empty((len(rows), len(header)))
    for k, row in enumerate(rows):
        try:
            values[k] = [parse_number(c) for c in row]
        except ValueError:
            raise FormatError(f"a cell is not a number: {row!r}", source=str(path), line=k + 2) from None
    return {name: values[:, k] for k, name in enumerate(header)}
