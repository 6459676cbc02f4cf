"""Strict CSV tables: UTF-8 (BOM allowed), spreadsheet row numbers, ASCII numbers only; a text cell the
writer put behind a ``'`` (no formula in a spreadsheet: :func:`cpsgraph.io.atomic.neutralise_cell`) comes back
as it was written.

Every problem is one :class:`LogFormatError` line naming the file and row (the header is row 1).
Reading never depends on the locale: bytes are decoded as UTF-8 and numbers parsed by a fixed grammar.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cpsgraph.errors import LogFormatError
from cpsgraph.io.atomic import restore_cell


def fail(path: Path, message: str) -> LogFormatError:
    return LogFormatError(f"{path}: {message}")


# ASCII decimal with an optional exponent, nothing else: Python's float() also takes "1_3.0",
# full-width digits, "nan" and "inf", none of which a surveyor's spreadsheet means as a number.
_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
# The characters of that grammar and the line break that joins a column's cells.
_NUMBER_CHARS = re.compile(r"[0-9.eE+\-\n]*")
_NON_FINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}

Rows = list[tuple[int, list[str]]]


def _decode(path: Path, data: bytes) -> str:
    """UTF-8 text without its BOM (spreadsheet exports write one); a bad byte is reported with its row."""
    start = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        return data[start:].decode("utf-8")
    except UnicodeDecodeError as exc:
        offset = start + exc.start  # in the file, BOM included
        row = data.count(b"\n", 0, offset) + 1
        raise fail(path, f"row {row}: not UTF-8 text (byte 0x{data[offset]:02x})") from None


# Characters str.strip() removes from an ASCII cell besides the line ends (which are also every line
# break str.splitlines knows beyond csv's \r, \n, \r\n), the quote, and NUL (a csv error): with none of
# them a row is a line split at its commas, exactly as csv.reader reads it.
_NOT_PLAIN = (" ", "\t", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x1f", '"', "\x00")


def _plain_csv_rows(text: str) -> Rows | None:
    """The rows of a plain table (ASCII, no quotes, nothing to strip), or None for the general reader.

    Measured for the 4000 rows of a 1000-cycle shots.csv: 2.5 ms, against 5.2 ms for ``csv.reader``
    and 5.9 ms for the general loop (a ``next``, a ``try`` per row and a strip per cell).
    ``str.isascii`` is O(1) and each ``in`` one C scan."""
    if not text.isascii() or any(c in text for c in _NOT_PLAIN):
        return None
    lines = text.splitlines()
    if lines and max(map(len, lines)) > csv.field_size_limit():
        return None  # the general reader names the row with the over-long field
    return [(number, cells) for number, cells in enumerate((line.split(",") for line in lines), 1) if any(cells)]


def _csv_rows(path: Path, text: str) -> Rows:
    """Non-blank rows with spreadsheet numbering (header = row 1), cells stripped, and a cell written
    behind a ``'`` so that no spreadsheet runs it as a formula given back as written (``'=A`` -> ``=A``)."""
    plain = _plain_csv_rows(text)
    rows = plain if plain is not None else _general_csv_rows(path, text)
    if "'" not in text:  # one C scan: a log without quotes pays nothing more
        return rows
    return [(number, [restore_cell(cell) for cell in cells]) for number, cells in rows]


def _general_csv_rows(path: Path, text: str) -> Rows:
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: Rows = []
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return rows
        except csv.Error as exc:
            raise fail(path, f"row {reader.line_num}: {exc}") from None
        cells = [cell.strip() for cell in row]
        if any(cells):
            rows.append((reader.line_num, cells))


def read_table(path: Path, required: list[str], optional: list[str], must_exist: bool = True) -> tuple[list[str], Rows]:
    if not path.is_file():
        if must_exist:
            raise fail(path, "file not found")
        return [], []
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise fail(path, f"cannot read: {exc.strerror or exc}") from None
    rows = _csv_rows(path, _decode(path, data))
    if not rows:
        raise fail(path, "empty file (no header)")
    header = rows[0][1]
    missing = [c for c in required if c not in header]
    if missing:
        raise fail(path, f"missing column(s) {', '.join(missing)} (header is {','.join(header)})")
    extra = [c for c in header if c not in required and c not in optional]
    if extra:
        raise fail(path, f"unknown column(s) {', '.join(extra)}; expected {','.join(required + optional)}")
    if len(set(header)) != len(header):
        raise fail(path, "duplicated column in header")
    body = rows[1:]
    for row_number, cells in body:
        if len(cells) != len(header):
            raise fail(path, f"row {row_number}: {len(cells)} fields, header has {len(header)}")
    return header, body


def parse_number(text: str) -> float | None:
    """A strictly formatted finite number, or None (the caller names the file, row and column)."""
    if not _NUMBER.fullmatch(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def number(path: Path, row: int, column: str, text: str, *, allow_empty: bool = False) -> float | None:
    if text == "":
        if allow_empty:
            return None
        raise fail(path, f"row {row}: {column} is empty")
    value = parse_number(text)
    if value is None:
        if text.lower() in _NON_FINITE or _NUMBER.fullmatch(text):
            raise fail(path, f"row {row}: {column} is not finite: {text!r}")
        raise fail(path, f"row {row}: {column} is not a number: {text!r}")
    return value


def bulk_floats(body: Rows, index: int, allow_empty: bool = False) -> np.ndarray | None:
    """One numeric column in bulk (NaN marks an allowed empty cell), or None if any cell is bad.

    The strictness check is column-wise: the joined column is ASCII made of ``[0-9.eE+-]`` only (one
    C pass), and for such text Python's ``float`` grammar *is* ``_NUMBER`` (no ``_``, no whitespace,
    no nan/inf: their letters are excluded), so ``float`` refusing a cell is the grammar refusing it
    (tests/test_fast_path.py checks the two agree).  Measured per 4000 cells: 0.09 ms for the check
    instead of 0.47 ms for the grammar regex over the column, and 1.7 ms per 1000 cells one by one."""
    texts = [cells[index] for _, cells in body]
    if not texts:
        return np.zeros(0)
    joined = "\n".join(texts)
    if joined.count("\n") != len(texts) - 1:  # a quoted cell holding a line break is no number
        return None
    if not joined.isascii() or not _NUMBER_CHARS.fullmatch(joined):
        return None
    try:
        if allow_empty and "" in texts:
            values = np.array([float(t) if t != "" else math.nan for t in texts])
            finite = np.isfinite(values) | np.array([t == "" for t in texts], dtype=bool)
        else:
            values = np.array(list(map(float, texts)))  # "" fails here: empty is not allowed
            finite = np.isfinite(values)  # "1e999" matches the grammar but overflows
    except ValueError:
        return None
    return values if finite.all() else None


def float_column(path: Path, body: Rows, index: int, column: str, allow_empty: bool = False) -> np.ndarray:
    """One numeric column in bulk; NaN marks an allowed empty cell.  On any bad cell, the per-row
    parser names the first offending row."""
    values = bulk_floats(body, index, allow_empty)
    if values is not None:
        return values
    for row, cells in body:
        number(path, row, column, cells[index], allow_empty=allow_empty)
    raise fail(path, f"column {column} could not be read")  # pragma: no cover - the loop raises


def first_bad(path: Path, row_numbers: list[int], bad: np.ndarray, message: Callable[[int], str]) -> None:
    if bad.any():
        i = int(np.argmax(bad))
        raise fail(path, f"row {row_numbers[i]}: {message(i)}")


def sigma_cell(path: Path, row: int, column: str, text: str) -> float | None:
    value = number(path, row, column, text, allow_empty=True)
    if value is not None and value < 0:
        raise fail(path, f"row {row}: {column} is negative: {text}")
    return value


def name_cell(path: Path, row: int, column: str, text: str) -> str:
    if text == "":
        raise fail(path, f"row {row}: {column} is empty")
    return text
