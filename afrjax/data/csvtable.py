"""CSV files as afrjax writes and reads them: ``# key: value`` lines, a header row, rows.

The one owner of the CSV layout shared by event logs, time-based measurements and the
estimates file: :func:`csv_text` writes it, :func:`read_csv_table` reads it with one-line
:class:`~afrjax.errors.AfrjaxError` messages that name the file and the line, and
:func:`parse_number` reads one cell.
"""
from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

from ..errors import AfrjaxError


def format_number(x) -> str:
    """A float cell that reads back exactly (``repr``; ``nan`` for NaN)."""
    x = float(x)
    return "nan" if math.isnan(x) else repr(x)


def format_column(values, *, integer: bool = False) -> list[str]:
    """Cells of a column: :func:`format_number` of every value (``str(int(v))`` for an
    integer column), in one pass over a Python list instead of a call per value (an
    estimate of 10,000 events has 80,000 cells)."""
    import numpy as np

    if integer:
        return list(map(str, np.asarray(values).astype(np.int64).tolist()))
    return list(map(repr, np.asarray(values, dtype=float).tolist()))  # repr(nan) is "nan"


def csv_text(header: Sequence[str], rows: Iterable[Sequence[str]], meta: dict | None = None) -> str:
    """The CSV text: one ``# key: value`` line per ``meta`` entry, the header, the rows
    (cells already formatted)."""
    buf = io.StringIO()
    for k, v in (meta or {}).items():
        buf.write(f"# {k}: {str(v).replace(chr(10), ' ')}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(header))
    w.writerows(rows)
    return buf.getvalue()


class CsvTable(NamedTuple):
    """A CSV file's text split up. **Fields:** ``name`` (the path as given); ``meta``: the
    ``# key: value`` lines before the header; ``header``: column names (stripped);
    ``header_line``: its line number (1-based); ``rows``: ``(line number, cells)`` of every
    non-blank, non-comment row after the header, each with as many cells as the header."""

    name: str
    meta: dict[str, str]
    header: list[str]
    header_line: int
    rows: list[tuple[int, list[str]]]

    def column(self, name: str) -> list[tuple[int, str]]:
        """``(line number, stripped cell)`` of column ``name`` in every row."""
        j = self.header.index(name)
        return [(ln, r[j].strip()) for ln, r in self.rows]


def _is_skipped(line: str) -> bool:
    return not line.strip() or line.lstrip().startswith("#")


def csv_header(path: str | os.PathLike) -> list[str]:
    """The header row of a CSV file (``[]`` if it has none); reads no further."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            for line in fh:
                if not _is_skipped(line):
                    return [h.strip() for h in next(csv.reader([line]))]
    except UnicodeDecodeError:
        raise AfrjaxError(f"{path}: not a text (CSV) file") from None
    return []


def read_csv_table(path: str | os.PathLike) -> CsvTable:
    """Read a CSV file into a :class:`CsvTable`, checking its shape: a header with distinct
    names, at least one row, the same number of cells in every row."""
    p, name = Path(path), str(path)
    if not p.is_file():
        raise AfrjaxError(f"{name}: no such file")
    try:
        lines = p.read_text(encoding="utf-8-sig").splitlines()  # Excel writes a BOM
    except UnicodeDecodeError:
        raise AfrjaxError(f"{name}: not a text (CSV) file") from None
    meta: dict[str, str] = {}
    i = 0
    while i < len(lines) and _is_skipped(lines[i]):
        body = lines[i].lstrip()[1:].strip()
        if ":" in body:
            k, v = body.split(":", 1)
            meta[k.strip()] = v.strip()
        i += 1
    if i >= len(lines):
        raise AfrjaxError(f"{name}: empty file (no header row)")
    header = [h.strip() for h in next(csv.reader([lines[i]]))]
    header_line = i + 1
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise AfrjaxError(f"{name}, line {header_line}: column {dup!r} appears twice")
    rows = [(header_line + 1 + j, r) for j, (line, r) in
            enumerate(zip(lines[i + 1:], csv.reader(lines[i + 1:]))) if not _is_skipped(line)]
    if not rows:
        raise AfrjaxError(f"{name}: no data rows after the header")
    for line_no, r in rows:
        if len(r) != len(header):
            raise AfrjaxError(f"{name}, line {line_no}: expected {len(header)} cells, got {len(r)}")
    return CsvTable(name, meta, header, header_line, rows)


def parse_number(cell: str, name: str, line_no: int, col: str) -> float:
    """A cell as a float, or a one-line error naming file, line and column."""
    try:
        return float(cell)
    except ValueError:
        raise AfrjaxError(f"{name}, line {line_no}, column {col!r}: {cell!r} is not a number") from None
