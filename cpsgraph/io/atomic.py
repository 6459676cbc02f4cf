"""The one writer: outputs never lose a user's data and never appear half-written.

* :func:`prepare_output` refuses an output folder that would destroy something (a non-empty folder,
  a file, the current folder, a folder holding an input) unless ``overwrite`` is given, with one line;
* :func:`atomic_output_dir` writes everything into a scratch sibling ``.NAME.partial.XXXX`` and renames it
  into place only when complete; on any exception (Ctrl-C included) the scratch folder is removed;
* a scratch folder carries a lock file held (``flock``) by the writing process, so a folder left behind
  by a killed run is recognised as stale (ours, lock free) and removed by the next write in that folder,
  while a folder another process is still writing is left alone;
* :func:`atomic_path` does the same for one file; :func:`atomic_write_rows` and :func:`atomic_write_json`
  refuse to write a non-finite number;
* an input is never replaced: an output may not be an input, hold one, or (when it already exists and
  would be replaced) lie inside an input folder;
* a text cell a spreadsheet would run as a formula (OWASP "CSV injection": first character ``=``, ``+``,
  ``-``, ``@``, tab or CR) is written behind one ``'``; :func:`restore_cell` (used by every reader) undoes it.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from cpsgraph.errors import OutputError

# Inside every scratch folder while it is being written; never part of a finished output.
LOCK_NAME = ".cpsgraph-writing.lock"
_SCRATCH_KINDS = (".partial.", ".old.")


def _os_error(path: Path, exc: OSError) -> OutputError:
    return OutputError(f"{path}: cannot write ({exc.strerror or exc})")


def _holds(folder: Path, path: Path) -> bool:
    """``path`` is ``folder`` or lies inside it (both absolute, symlinks resolved)."""
    return path == folder or folder in path.parents


def _refuse_inside_inputs(out: Path, inputs: Iterable[str | os.PathLike[str]]) -> None:
    """An existing ``out`` (absolute) inside an input folder is refused: replacing it would replace part of
    the input (``solve LOG --out LOG/stations.csv --overwrite``).  A new one there destroys nothing."""
    if not (out.is_symlink() or out.exists()):
        return
    for given in inputs:
        source = Path(given).expanduser().resolve()
        if source.is_dir() and source in out.parents:
            raise OutputError(f"{out}: lies inside the input folder {given}; choose an output outside it")


def prepare_output(
    out: str | os.PathLike[str], overwrite: bool = False, inputs: Iterable[str | os.PathLike[str]] = ()
) -> Path:
    """Check that ``out`` may be written as a folder; return it absolute.  Removes stale scratch folders.

    Refused (one line, :class:`OutputError`): the current folder or one holding it, a folder holding one of
    ``inputs``, a parent that is not a folder or not writable; without ``overwrite`` also an existing file
    and a non-empty folder.
    """
    out, inputs = Path(out).expanduser().resolve(), list(inputs)  # read twice below: not a generator
    if _holds(out, Path.cwd().resolve()):
        raise OutputError(f"{out}: is the current folder or holds it; choose a new output folder")
    for given in inputs:
        source = Path(given).expanduser().resolve()
        if _holds(out, source):
            raise OutputError(f"{out}: holds the input {given}; choose another output folder")
    _refuse_inside_inputs(out, inputs)
    parent = out.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{out}: {parent} is a file, not a folder")
    if out.is_symlink() or out.exists():
        if not overwrite:
            if not out.is_dir():
                raise OutputError(f"{out}: exists and is a file; give --overwrite to replace it")
            if any(out.iterdir()):
                raise OutputError(f"{out}: folder is not empty; choose a new folder or give --overwrite")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _os_error(parent, exc) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: cannot write into {parent} (permission denied)")
    clean_stale_scratch(parent)
    return out


def prepare_output_file(
    out: str | os.PathLike[str], overwrite: bool = False, inputs: Iterable[str | os.PathLike[str]] = ()
) -> Path:
    """The single-file twin of :func:`prepare_output`: ``out`` may be written as one file (through
    :func:`atomic_path`).  Refused: a folder, one of ``inputs``, a missing or read-only parent folder;
    without ``overwrite`` also an existing file."""
    out, inputs = Path(out).expanduser().resolve(), list(inputs)  # read twice below: not a generator
    if out.is_dir():
        raise OutputError(f"{out}: is a folder; give a file name")
    for given in inputs:
        if out == Path(given).expanduser().resolve():
            raise OutputError(f"{out}: is an input ({given}); choose another output file")
    _refuse_inside_inputs(out, inputs)
    if (out.is_symlink() or out.exists()) and not overwrite:
        raise OutputError(f"{out}: exists; give --overwrite to replace it")
    if not out.parent.is_dir():
        raise OutputError(f"{out}: folder {out.parent} does not exist")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: cannot write into {out.parent} (permission denied)")
    return out


def _locked_scratch(parent: Path, prefix: str) -> tuple[Path, int]:
    """A new scratch folder holding our lock file, already locked (so never seen unlocked)."""
    scratch = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    fd = os.open(scratch / (LOCK_NAME + ".new"), os.O_CREAT | os.O_RDWR, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.rename(scratch / (LOCK_NAME + ".new"), scratch / LOCK_NAME)  # the lock moves with the inode
    return scratch, fd


def clean_stale_scratch(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove scratch folders in ``folder`` left by killed runs: only ours (name pattern and lock file),
    only those whose lock no process holds.  Returns what was removed."""
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for entry in entries:
        if not (entry.name.startswith(".") and any(k in entry.name for k in _SCRATCH_KINDS)):
            continue
        lock = entry / LOCK_NAME
        if entry.is_symlink() or not entry.is_dir() or not lock.is_file():
            continue
        try:
            fd = os.open(lock, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: a live writer
            os.close(fd)
            continue
        try:
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
        finally:
            os.close(fd)
    return removed


def _move_into_place(scratch: Path, out: Path, overwrite: bool) -> None:
    if out.is_symlink() or out.exists():
        if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
            out.rmdir()
        elif not overwrite:
            raise OutputError(f"{out}: appeared while writing; nothing written (give --overwrite to replace it)")
        else:
            trash, fd = _locked_scratch(out.parent, f".{out.name}.old.")
            try:
                os.rename(out, trash / "previous")
                os.rename(scratch, out)
                shutil.rmtree(trash, ignore_errors=True)
            finally:
                os.close(fd)
            return
    os.rename(scratch, out)


@contextlib.contextmanager
def atomic_output_dir(
    out_dir: str | os.PathLike[str], overwrite: bool = False, inputs: Iterable[str | os.PathLike[str]] = ()
) -> Iterator[Path]:
    """Yield a scratch folder; on success it becomes ``out_dir``, on any exception it is removed.

    ``out_dir`` is checked by :func:`prepare_output` first (refused unless new, empty or ``overwrite``).
    """
    out = prepare_output(out_dir, overwrite, inputs)
    try:
        scratch, fd = _locked_scratch(out.parent, f".{out.name}.partial.")
    except OSError as exc:
        raise _os_error(out.parent, exc) from None
    try:
        yield scratch
        try:
            (scratch / LOCK_NAME).unlink()  # still locked through fd; not part of the output
            _move_into_place(scratch, out, overwrite)
        except OSError as exc:
            raise _os_error(out, exc) from None
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix); on success move it onto ``path``."""
    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file")
    try:
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    except OSError as exc:
        raise _os_error(path, exc) from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        try:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
            os.replace(tmp, path)
        except OSError as exc:
            raise _os_error(path, exc) from None
    finally:
        tmp.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _is_number(value: object) -> bool:
    return isinstance(value, (float, np.floating, int, np.integer)) and not isinstance(value, bool)


# Cells already formatted as text that would read back as non-finite numbers.
_NON_FINITE_TEXT = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}


def _non_finite(value: object) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in _NON_FINITE_TEXT
    return _is_number(value) and not math.isfinite(float(value))  # type: ignore[arg-type]


def check_finite_rows(path: str | os.PathLike[str], header: list[str], rows: Iterable[Iterable[object]]) -> None:
    """Raise :class:`OutputError` naming the row and column of the first NaN or infinity (a number, or
    text that reads back as one)."""
    for i, row in enumerate(rows):
        for j, value in enumerate(row):
            if _non_finite(value):
                column = header[j] if j < len(header) else f"column {j + 1}"
                raise OutputError(f"{path}: row {i + 2}, {column} would be {value}; refusing to write it")


# OWASP "CSV injection": a cell whose first character is one of these is run as a formula by
# spreadsheets (tab and CR too: some strip them first).  Such a text cell is written behind one "'",
# and so is one already starting with quotes then a trigger, so that restore_cell is exact.
_FORMULA_CELL = re.compile(r"'*[=+\-@\t\r]")
# A text cell that is a plain decimal number (write_log formats its numbers as text) stays a number:
# a spreadsheet reads "-1.5" as minus one and a half, not as a formula.
_FORMULA_START = "'=+-@\t\r"  # the first characters _FORMULA_CELL can match
_NUMBER_TEXT = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def neutralise_cell(text: str) -> str:
    """``text`` as a CSV cell no spreadsheet runs as a formula (``=A`` -> ``'=A``; ``-1.5`` unchanged)."""
    if _FORMULA_CELL.match(text) and not _NUMBER_TEXT.fullmatch(text):
        return "'" + text
    return text


def restore_cell(text: str) -> str:
    """The text :func:`neutralise_cell` was given: one leading ``'`` dropped when quotes then a formula
    character follow (``'=A`` -> ``=A``, ``''=A`` -> ``'=A``); any other cell is returned as is."""
    if text.startswith("'") and _FORMULA_CELL.match(text, 1):
        return text[1:]
    return text


def _cell(value: object) -> object:
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return neutralise_cell(value) if isinstance(value, str) else value


def _checked_cells(path: str | os.PathLike[str], header: list[str], rows: list[list[object]]) -> list[list[object]]:
    """:func:`check_finite_rows` and :func:`_cell` in one pass, plain floats and texts first (the
    two passes took 1.5 s of the 5000-cycle ``cpsgraph solve``'s CSVs, one million cells)."""
    out = []
    for i, row in enumerate(rows):
        line: list[object] = []
        for j, value in enumerate(row):
            kind = type(value)
            if kind is float and math.isfinite(value):  # type: ignore[arg-type]
                line.append(repr(value))
            else:
                line.append(_checked_cell(path, header[j] if j < len(header) else f"column {j + 1}", i, value))
        out.append(line)
    return out


def _checked_cell(path: str | os.PathLike[str], column: str, i: int, value: object) -> object:
    """One cell of :func:`_checked_cells` (row ``i`` of the data) other than a finite float."""
    if type(value) is str and value.strip().lower() not in _NON_FINITE_TEXT:
        starts_plain = not value or value[0] not in _FORMULA_START
        return value if starts_plain else neutralise_cell(value)
    if _non_finite(value):
        raise OutputError(f"{path}: row {i + 2}, {column} would be {value}; refusing to write it")
    return _cell(value)


def _checked_column(path: str | os.PathLike[str], column: str, values: object, blank: bool) -> list[object]:
    """One column of :func:`atomic_write_columns`, checked and spelled as :func:`_checked_cells`
    would its cells.  A float array at once: its floats go to the writer, which spells a float with
    ``repr`` as :func:`_checked_cells` does; a non-finite one is refused (``blank``: written empty)."""
    if isinstance(values, np.ndarray) and values.dtype.kind == "f":
        out: list[object] = values.tolist()
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad) and not blank:
            raise OutputError(f"{path}: row {int(bad[0]) + 2}, {column} would be {out[bad[0]]}; refusing to write it")
        for i in bad.tolist():
            out[i] = ""
        return out
    seen: dict[str, object] = {}  # a text column repeats its names: each distinct one checked once
    cells = []
    for i, value in enumerate(values):  # type: ignore[call-overload]
        if type(value) is str:
            cell = seen.get(value)
            if cell is None:
                cell = seen[value] = _checked_cell(path, column, i, value)
            cells.append(cell)
        elif (type(value) is float and math.isfinite(value)) or type(value) is int:
            # as _checked_cell returns them (an int: observations.csv's row numbers, 60 000 cells and
            # 0.19 s through _checked_cell at 5000 cycles)
            cells.append(value)
        else:
            cells.append(_checked_cell(path, column, i, value))
    return cells


def atomic_write_rows(path: str | os.PathLike[str], header: list[str], rows: list[list[object]]) -> None:
    """One CSV file (header + rows; floats written with ``repr``), through :func:`atomic_path`.
    A NaN or infinite number is refused (row numbers as in a spreadsheet: header = row 1); a text cell
    a spreadsheet would run as a formula is written behind a ``'`` (:func:`neutralise_cell`)."""
    cells = _checked_cells(path, header, rows)
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(cells)


def atomic_write_columns(
    path: str | os.PathLike[str],
    header: list[str],
    columns: list[object],
    blank_non_finite: Iterable[str] = (),
) -> None:
    """:func:`atomic_write_rows` of data held column by column (one sequence or float array per
    header name), the same bytes and the same refusals; the columns named in ``blank_non_finite``
    write a non-finite number empty.  A float array is checked at once and a text column once per
    distinct text (the cell-by-cell check was 0.3 s of the 12 000 rows of a 1000-cycle
    observations.csv)."""
    blank = set(blank_non_finite)
    if len(columns) != len(header) or len({len(c) for c in columns}) > 1:  # type: ignore[arg-type]
        raise OutputError(f"{path}: {len(columns)} columns of unequal length for {len(header)} names")
    checked = [_checked_column(path, name, values, name in blank) for name, values in zip(header, columns, strict=True)]
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(zip(*checked, strict=True))


def _first_non_finite(data: object, where: str = "") -> str | None:
    if isinstance(data, dict):
        for key, value in data.items():
            found = _first_non_finite(value, f"{where}.{key}" if where else str(key))
            if found:
                return found
    elif isinstance(data, (list, tuple)):
        for k, value in enumerate(data):
            found = _first_non_finite(value, f"{where}[{k}]")
            if found:
                return found
    elif _is_number(data) and not math.isfinite(float(data)):  # type: ignore[arg-type]
        return f"{where or '<root>'} = {data}"
    return None


def atomic_write_json(path: str | os.PathLike[str], data: object, indent: int | None = 2) -> None:
    """JSON through :func:`atomic_path`; NaN/infinity (invalid JSON) is refused naming the key."""
    bad = _first_non_finite(data)
    if bad:
        raise OutputError(f"{path}: {bad} is not a finite number; refusing to write it (use null for 'undefined')")
    text = json.dumps(data, indent=indent, allow_nan=False)
    atomic_write_text(path, text + "\n" if indent is not None else text)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """A UTF-8 text file through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
