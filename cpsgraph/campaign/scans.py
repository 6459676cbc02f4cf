"""Read one 3-D scan per stop, points in the scanner frame: PLY, PCD, LAS/LAZ, E57 and raw slit scans.

A campaign folder's ``scans/<station>.<ext>`` holds one scan per stop that scanned.  Readers by suffix:

==============  ======================================  ====================================
suffix          library                                 optional per-point fields
==============  ======================================  ====================================
``.ply .pcd``   Open3D tensor I/O                       ``intensity``; ``time`` (or ``timestamp``)
``.las .laz``   laspy (+ lazrs for LAZ)                 ``intensity``; ``gps_time`` (formats 1, 3, 5-10)
``.e57``        pye57 (the file's first and only scan)  ``intensity`` (pye57 reads no time stamps)
``.slit.csv``   numpy; needs the rig's calibration      ``intensity``; ``time_s``
==============  ======================================  ====================================

E57 points are read *raw*, in the scan's own frame (the scanner frame); a pose stored in the file is
ignored here (the campaign's poses come from the adjustment).  Cartesian and spherical E57 scans are
read; points flagged invalid are dropped.

Raw slit-scan format (``<station>.slit.csv``): what a 2-D scanner on a yaw table logs, one row per
return, comma-separated with this header (``intensity`` and ``time_s`` may be left out)::

    table_angle_deg,beam_angle_deg,range_m,intensity,time_s
    0.0,0.0,2.184,812,0.000000
    0.0,0.5,2.190,809,0.000037

``table_angle_deg`` is the table encoder reading, ``beam_angle_deg`` the beam's angle within the slit
(LMS200: 0..180°, 90° horizontal), ``range_m`` the range.  The rig's
:class:`~cpsgraph.campaign.rig.YawTableCalibration` turns each row into a point; rows with ranges outside
the rig's ``[min_range_m, max_range_m]`` (no echo: the LMS200 reports 0 or its overflow code) and points
inside the rig's body mask (the robot itself) are dropped.

With a rig, points farther than its ``max_range_m`` are dropped from every format and counted
(``Scan.n_beyond_max_range``; a scan with none within range is not in the scanner frame and refused
saying so); PCD field names are read in any case (PDAL writes ``X Y Z``).

Every scan is read completely or refused: :class:`~cpsgraph.errors.MappingError`, one line naming the
file.  Refused by name: anything but a regular file (a folder, a device such as ``/dev/zero``, a fifo), a
dangling symlink (a drive not mounted) and a symlink loop; a PLY or PCD whose header declares more (or
fewer) points than the file holds (Open3D fills a truncated binary PLY's missing points from
uninitialised memory and reads it without complaint, so the header is checked against the file size
first: :func:`check_point_cloud_header`); a LAS/LAZ file whose points stop before its header's count.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cpsgraph._open3d import import_open3d
from cpsgraph.campaign.rig import RigConfig
from cpsgraph.errors import MappingError
from cpsgraph.geometry import FloatArray, transform_points
from cpsgraph.sensors.laser_scanner import LaserScannerConfig

if TYPE_CHECKING:
    import laspy

logger = logging.getLogger(__name__)

SLIT_SUFFIX = ".slit.csv"
SCAN_SUFFIXES = (SLIT_SUFFIX, ".ply", ".pcd", ".las", ".laz", ".e57")
SLIT_COLUMNS = ("table_angle_deg", "beam_angle_deg", "range_m", "intensity", "time_s")


@dataclass(frozen=True)
class Scan:
    """One stop's scan: scanner-frame points and optional per-point intensity (file units) and time (s)."""

    points_scanner_xyz: FloatArray  # (N, 3) float64, m
    intensity: np.ndarray | None = None  # (N,) float32, as stored in the file
    time_s: np.ndarray | None = None  # (N,) float64
    n_beyond_max_range: int = 0  # points farther than the rig's max_range_m from the scanner, dropped on reading

    def __len__(self) -> int:
        return len(self.points_scanner_xyz)


def scan_suffix(path: str | Path) -> str | None:
    """The recognised scan suffix of ``path`` (lower case), or None."""
    name = Path(path).name.lower()
    return next((suffix for suffix in SCAN_SUFFIXES if name.endswith(suffix)), None)


def find_scans(scans_dir: str | Path) -> dict[str, Path]:
    """``{station: file}`` for every recognised scan file in ``scans_dir`` (sorted by station)."""
    folder = Path(scans_dir)
    if not folder.is_dir():
        raise MappingError(f"{folder}: scans folder does not exist")
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        suffix = scan_suffix(path)
        if suffix is None:
            continue
        regular_file_size(path)  # a folder, a device or a broken link named like a scan is refused, not skipped
        station = path.name[: -len(suffix)]
        if station in found:
            raise MappingError(f"{folder}: two scans for station {station!r} ({found[station].name}, {path.name})")
        found[station] = path
    return found


def read_scan(path: str | Path, rig: RigConfig | None = None) -> Scan:
    """Read one scan by its suffix; a raw slit scan needs ``rig`` (its calibration)."""
    path = Path(path)
    suffix = scan_suffix(path)
    if suffix is None:
        raise MappingError(f"{path}: unknown scan format (expected one of {', '.join(SCAN_SUFFIXES)})")
    size_bytes = regular_file_size(path)
    if suffix == SLIT_SUFFIX:
        if rig is None:
            raise MappingError(f"{path}: a raw slit scan needs the rig's yaw-table calibration (rig.yaml)")
        scan = read_slit_scan(path, rig)
    elif suffix in (".ply", ".pcd"):
        scan = _read_open3d(path, size_bytes)
    elif suffix in (".las", ".laz"):
        scan = _read_las(path, size_bytes)
    else:
        scan = _read_e57(path)
    if not np.all(np.isfinite(scan.points_scanner_xyz)):
        raise MappingError(f"{path}: non-finite point coordinates")
    if rig is not None and suffix != SLIT_SUFFIX:  # a slit scan is range-gated row by row on reading
        scan = within_max_range(scan, rig.scanner.max_range_m, str(path))
    logger.debug("%s: %d points", path, len(scan))
    return scan


_FILE_KINDS = {
    stat.S_IFDIR: "a folder",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFIFO: "a fifo",
    stat.S_IFSOCK: "a socket",
}


def regular_file_size(path: Path) -> int:
    """Size in bytes of the regular file ``path`` (a symlink followed); anything else refused by name."""
    try:
        info = path.stat()
    except FileNotFoundError:
        if path.is_symlink():
            raise MappingError(f"{path}: dangling symlink to {os.readlink(path)} (a drive not mounted?)") from None
        raise MappingError(f"{path}: no such file") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise MappingError(f"{path}: symlink loop") from None
        raise MappingError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(info.st_mode):
        kind = _FILE_KINDS.get(stat.S_IFMT(info.st_mode), "not a file")
        raise MappingError(f"{path}: is {kind}, not a scan file")
    return info.st_size


def within_max_range(scan: Scan, max_range_m: float, source: str) -> Scan:
    """``scan`` without its points farther than ``max_range_m`` from the scanner origin (counted in
    ``n_beyond_max_range``): the rig's range applies to every format, not only to raw slit scans.

    A scan with no point within range is not in the scanner frame (a georeferenced export, UTM or a
    site grid: its points are kilometres from the origin); that is one line saying so."""
    range_m = np.linalg.norm(scan.points_scanner_xyz, axis=1)
    beyond = range_m > max_range_m
    n_beyond = int(np.count_nonzero(beyond))
    if n_beyond == 0:
        return scan
    if n_beyond == len(scan):
        centre = ", ".join(f"{v:.6g}" for v in scan.points_scanner_xyz.mean(axis=0))
        raise MappingError(
            f"{source}: not in the scanner frame: every point lies beyond the rig's max_range_m "
            f"{max_range_m:g} m (nearest {range_m.min():.6g} m, centroid ({centre}) m: a georeferenced scan?); "
            "scans/ holds each scan in its own scanner frame (docs/scan-formats.md)"
        )
    keep = ~beyond
    logger.debug("%s: %d points beyond max_range_m %g m dropped", source, n_beyond, max_range_m)
    return Scan(
        scan.points_scanner_xyz[keep],
        None if scan.intensity is None else scan.intensity[keep],
        None if scan.time_s is None else scan.time_s[keep],
        scan.n_beyond_max_range + n_beyond,
    )


def _column(values: np.ndarray | None, n: int, dtype: type) -> np.ndarray | None:
    return None if values is None else np.ascontiguousarray(np.asarray(values).reshape(n), dtype=dtype)


def _read_open3d(path: Path, size_bytes: int) -> Scan:
    n_declared = check_point_cloud_header(path, size_bytes)
    o3d = import_open3d()
    with (
        _lower_case_pcd_fields(path) as readable,
        o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error),
    ):
        cloud = o3d.t.io.read_point_cloud(str(readable))
    attributes = {name: cloud.point[name].numpy() for name in cloud.point}
    if "positions" not in attributes or len(attributes["positions"]) == 0:
        raise MappingError(f"{path}: no points (empty or not a point cloud Open3D can read)")
    points = np.asarray(attributes["positions"], dtype=np.float64).reshape(-1, 3)
    n = len(points)
    if n != n_declared:
        raise MappingError(f"{path}: Open3D read {n} points but the header declares {n_declared}")
    time = attributes.get("time", attributes.get("timestamp"))
    return Scan(points, _column(attributes.get("intensity"), n, np.float32), _column(time, n, np.float64))


@contextlib.contextmanager
def _lower_case_pcd_fields(path: Path) -> Iterator[Path]:
    """``path``, or for a PCD whose FIELDS are not all lower case (PDAL writes ``X Y Z``, Open3D then
    fails to parse the header and reads no points) a temporary copy with its FIELDS line lower-cased.
    Lower-casing keeps every byte offset: the binary body is copied unchanged."""
    if not path.name.lower().endswith(".pcd"):
        yield path
        return
    with path.open("rb") as handle:
        head = handle.read(_HEADER_MAX_BYTES)
    found = re.search(rb"^FIELDS[ \t][^\n]*", head, flags=re.MULTILINE | re.IGNORECASE)
    if found is None or found.group(0)[6:] == found.group(0)[6:].lower():
        yield path
        return
    start, end = found.span()
    with tempfile.TemporaryDirectory(prefix="cpsgraph-pcd-") as folder:
        copy = Path(folder) / "scan.pcd"
        try:
            with path.open("rb") as source, copy.open("wb") as target:
                source.seek(end)
                target.write(head[:start] + b"FIELDS" + found.group(0)[6:].lower())
                shutil.copyfileobj(source, target, 1 << 20)
        except OSError as exc:  # the temporary copy (a full /tmp) is named by what it was for
            raise MappingError(f"{path}: cannot read its upper-case FIELDS ({exc.strerror or exc})") from None
        yield copy


# ----------------------------------------------------------------------------- PLY / PCD headers

_HEADER_MAX_BYTES = 65536  # a PLY or PCD header is a few hundred bytes
_PLY_TYPE_BYTES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


@dataclass(frozen=True)
class _Element:
    """One PLY element (or a PCD's points): its count, the bytes of a binary row, and whether rows vary."""

    name: str
    count: int
    row_bytes: int  # fixed part of a binary row (a list property counts its length field only)
    has_list: bool = False


def check_point_cloud_header(path: Path, size_bytes: int) -> int:
    """The number of points a PLY or PCD header declares, checked against what the file holds.

    Refused (one line): a header that is not PLY/PCD, no points declared, a body shorter (truncated) or
    longer than the header's elements.  ASCII bodies are checked by their count of non-empty lines.
    """
    try:
        with path.open("rb") as handle:
            head = handle.read(min(size_bytes, _HEADER_MAX_BYTES))
    except OSError as exc:  # no read permission, an I/O error on a failing drive
        raise MappingError(f"{path}: cannot read ({exc.strerror or exc})") from None
    is_ply = path.name.lower().endswith(".ply")
    header_bytes, kind, elements = (_ply_header if is_ply else _pcd_header)(path, head)
    noun = "vertices" if is_ply else "points"
    points = next((e for e in elements if e.name in ("vertex", "points")), None)
    if points is None or points.count == 0:
        raise MappingError(f"{path}: no points (the header declares no {noun})")
    if points.row_bytes == 0:
        raise MappingError(f"{path}: no points (the header's {noun} have no properties)")
    expected, held, holds = _body_sizes(path, size_bytes, header_bytes, kind, elements, points)
    if held < expected:
        raise MappingError(f"{path}: truncated: header says {points.count} {noun}, the file holds {holds}")
    if held > expected and not any(e.has_list for e in elements):
        unit = "lines" if kind == "ascii" else "bytes"
        raise MappingError(
            f"{path}: {held - expected} {unit} after the header's {points.count} {noun}: "
            "not the file its header describes"
        )
    return points.count


def _body_sizes(
    path: Path, size_bytes: int, header_bytes: int, kind: str, elements: list[_Element], points: _Element
) -> tuple[int, int, str]:
    """(body size the header declares, body size the file holds, what it holds) in lines (ASCII) or bytes."""
    if kind == "ascii":
        held = _count_data_lines(path, header_bytes)
        before = sum(e.count for e in elements[: elements.index(points)])
        return sum(e.count for e in elements), held, str(min(points.count, max(0, held - before)))
    held = size_bytes - header_bytes
    if kind == "binary_compressed":  # PCD: two uint32 sizes, then the compressed points
        compressed, uncompressed = _compressed_sizes(path, header_bytes)
        if held < 8:
            return 8, held, "none of them"
        if uncompressed != points.count * points.row_bytes:
            raise MappingError(
                f"{path}: header says {points.count} points of {points.row_bytes} bytes, "
                f"the compressed data {uncompressed} bytes"
            )
        declared = 8 + compressed
        return declared, held, f"{max(0, held - 8)} of its {compressed} compressed bytes"
    before = sum(e.count * e.row_bytes for e in elements[: elements.index(points)])
    holds = min(points.count, max(0, held - before) // points.row_bytes)
    return sum(e.count * e.row_bytes for e in elements), held, str(holds)


def _header_lines(path: Path, head: bytes, last: bytes) -> tuple[int, list[list[str]]]:
    """(header length in bytes, its lines as words) up to and including the line starting with ``last``."""
    lines: list[list[str]] = []
    offset = 0
    while True:
        end = head.find(b"\n", offset)
        if end < 0:
            raise MappingError(f"{path}: no points (not a point cloud file: no {last.decode()} line in its header)")
        line = head[offset:end]
        offset = end + 1
        try:
            words = line.decode("ascii").split()
        except UnicodeDecodeError:
            raise MappingError(f"{path}: no points (not a point cloud file: binary data in its header)") from None
        lines.append(words)
        if line.strip().split(b" ")[0] == last:
            return offset, lines


def _ply_header(path: Path, head: bytes) -> tuple[int, str, list[_Element]]:
    if not head.startswith(b"ply"):
        raise MappingError(f"{path}: no points (not a PLY file: it does not start with 'ply')")
    header_bytes, lines = _header_lines(path, head, b"end_header")
    kind, elements = "", []
    for words in lines[1:-1]:
        try:
            if words and words[0] == "format":
                kind = words[1]
            elif words and words[0] == "element":
                elements.append(_Element(words[1], int(words[2]), 0))
            elif words and words[0] == "property":
                e = elements[-1]
                if words[1] == "list":
                    elements[-1] = _Element(e.name, e.count, e.row_bytes + _PLY_TYPE_BYTES[words[2]], True)
                else:
                    elements[-1] = _Element(e.name, e.count, e.row_bytes + _PLY_TYPE_BYTES[words[1]], e.has_list)
        except (IndexError, KeyError, ValueError):
            raise MappingError(f"{path}: no points (not a PLY header: {' '.join(words)!r})") from None
    if kind not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MappingError(f"{path}: no points (not a PLY header: format {kind or 'missing'!r})")
    return header_bytes, "ascii" if kind == "ascii" else "binary", elements


def _pcd_header(path: Path, head: bytes) -> tuple[int, str, list[_Element]]:
    header_bytes, lines = _header_lines(path, head, b"DATA")
    fields = {words[0]: words[1:] for words in lines if words and not words[0].startswith("#")}
    try:
        sizes, counts = fields["SIZE"], fields.get("COUNT", ["1"] * len(fields["SIZE"]))
        row_bytes = sum(int(size) * int(count) for size, count in zip(sizes, counts, strict=True))
        n_points = (
            int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        )
        kind = fields["DATA"][0]
    except (KeyError, IndexError, ValueError):
        raise MappingError(f"{path}: no points (not a PCD header: SIZE, COUNT, POINTS or DATA malformed)") from None
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise MappingError(f"{path}: no points (not a PCD header: DATA {kind!r})")
    return header_bytes, kind, [_Element("points", n_points, row_bytes)]


def _compressed_sizes(path: Path, header_bytes: int) -> tuple[int, int]:
    """A binary_compressed PCD body's (compressed, uncompressed) sizes in bytes (0, 0 when cut off)."""
    with path.open("rb") as handle:
        handle.seek(header_bytes)
        sizes = handle.read(8)
    if len(sizes) < 8:
        return 0, 0
    compressed, uncompressed = np.frombuffer(sizes, dtype="<u4")
    return int(compressed), int(uncompressed)


_NOT_A_NUMBER_BYTE = re.compile(rb"[^0-9eE+\-.\s]")


def _count_data_lines(path: Path, header_bytes: int) -> int:
    """Non-empty lines of an ASCII body, every byte of which must belong to a decimal number: Open3D
    read "1 2 \xff" as the point (1, 2, 0) and a word as 0 (a point invented, not refused)."""
    with path.open("rb") as handle:
        handle.seek(header_bytes)
        body = handle.read()
    bad = _NOT_A_NUMBER_BYTE.search(body)
    if bad is not None:
        line = body.count(b"\n", 0, bad.start()) + 1
        raise MappingError(
            f"{path}: data line {line} holds {bad.group()!r}, not a number (an ASCII body is decimal numbers only)"
        )
    return sum(1 for line in body.splitlines() if line.strip())


def _read_las(path: Path, size_bytes: int) -> Scan:
    import laspy

    try:
        with quiet_laspy_reader(), laspy.open(str(path)) as reader:
            header = reader.header
            _check_las_size(path, size_bytes, header)
            las = reader.read()
    except (OSError, ValueError, laspy.errors.LaspyException) as exc:
        raise MappingError(f"{path}: cannot read LAS/LAZ ({exc})") from None
    except RuntimeError as exc:  # lazrs.LazrsError: "IoError: failed to fill whole buffer" on a truncated LAZ
        raise MappingError(f"{path}: cannot read LAZ: truncated or corrupt compressed points ({exc})") from None
    if len(las.points) != las.header.point_count:  # laspy reads a LAS cut at a record boundary silently
        raise MappingError(
            f"{path}: truncated: header says {las.header.point_count} points, the file holds {len(las.points)}"
        )
    points = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    if len(points) == 0:
        raise MappingError(f"{path}: no points")
    names = set(las.point_format.dimension_names)
    time = np.asarray(las.gps_time) if "gps_time" in names else None
    return Scan(
        points, _column(np.asarray(las.intensity), len(points), np.float32), _column(time, len(points), np.float64)
    )


@contextlib.contextmanager
def quiet_laspy_reader() -> Iterator[None]:
    """laspy's reader logs an ERROR line of its own before it raises (a truncated LAZ: "IoError: failed
    to fill whole buffer" once per backend tried); the error is reported once, as our one line."""
    reader_logger = logging.getLogger("laspy.lasreader")
    was_disabled, reader_logger.disabled = reader_logger.disabled, True
    try:
        yield
    finally:
        reader_logger.disabled = was_disabled


def _check_las_size(path: Path, size_bytes: int, header: laspy.LasHeader) -> None:
    """An uncompressed LAS cut short: its point records end before the header's count (laspy would read
    the whole records it finds, or fail on a partial one with "buffer size must be a multiple ...")."""
    if header.are_points_compressed:
        return
    record_bytes = header.point_format.size
    start, count = header.offset_to_point_data, header.point_count
    if size_bytes < start + count * record_bytes:
        holds = max(0, size_bytes - start) // record_bytes
        raise MappingError(f"{path}: truncated: header says {count} points, the file holds {holds}")


def _read_e57(path: Path) -> Scan:
    import pye57

    try:
        e57 = pye57.E57(str(path))
    except pye57.libe57.E57Exception as exc:
        raise MappingError(
            f"{path}: cannot read E57 ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from None
    try:
        if e57.scan_count != 1:
            raise MappingError(f"{path}: holds {e57.scan_count} scans; a campaign scan file holds exactly one")
        data = e57.read_scan_raw(0, ignore_unsupported_fields=True)
    except (pye57.libe57.E57Exception, ValueError, RuntimeError) as exc:
        raise MappingError(f"{path}: cannot read E57 scan 0 ({exc})") from None
    finally:
        e57.close()
    return _e57_scan(path, data)


def points_from_e57_fields(source: Path | str, data: dict[str, np.ndarray]) -> tuple[FloatArray, np.ndarray | None]:
    """pye57's raw field dict -> ((N, 3) points, (N,) intensity or None): cartesian or spherical, invalid dropped."""
    if all(f"cartesian{axis}" in data for axis in "XYZ"):
        points = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]]).astype(np.float64)
        invalid = data.get("cartesianInvalidState")
    elif all(f"spherical{f}" in data for f in ("Range", "Azimuth", "Elevation")):
        r, az, el = (np.asarray(data[f"spherical{f}"], dtype=np.float64) for f in ("Range", "Azimuth", "Elevation"))
        points = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
        invalid = data.get("sphericalInvalidState")
    else:
        raise MappingError(f"{source}: E57 scan has neither cartesian nor spherical coordinates")
    keep = np.ones(len(points), dtype=bool) if invalid is None else np.asarray(invalid) == 0
    if not np.any(keep):
        raise MappingError(f"{source}: no valid points")
    intensity = data.get("intensity")
    return points[keep], None if intensity is None else np.asarray(intensity)[keep]


def _e57_scan(path: Path | str, data: dict[str, np.ndarray]) -> Scan:
    points, intensity = points_from_e57_fields(path, data)
    return Scan(points, _column(intensity, len(points), np.float32))


def read_slit_scan(path: str | Path, rig: RigConfig) -> Scan:
    """A raw slit-scan CSV (module docstring) -> scanner-frame points with the rig's calibration."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as handle:
            header = [name.strip() for name in handle.readline().strip().split(",")]
    except OSError as exc:
        raise MappingError(f"{path}: cannot read ({exc.strerror})") from None
    missing = [name for name in SLIT_COLUMNS[:3] if name not in header]
    unknown = [name for name in header if name not in SLIT_COLUMNS]
    if missing or unknown:
        problem = f"missing column(s) {', '.join(missing)}" if missing else f"unknown column(s) {', '.join(unknown)}"
        raise MappingError(f"{path}: header: {problem} (expected {','.join(SLIT_COLUMNS)})")
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise MappingError(f"{path}: {_loadtxt_problem(str(exc), header)}") from None
    if table.shape[1] != len(header):
        raise MappingError(f"{path}: {table.shape[1]} values per row but {len(header)} header columns")
    if not np.all(np.isfinite(table)):
        row = int(np.flatnonzero(~np.all(np.isfinite(table), axis=1))[0]) + 2
        raise MappingError(f"{path}: line {row}: non-finite value")
    columns = {name: table[:, i] for i, name in enumerate(header)}
    return slit_samples_to_scan(rig, columns, source=str(path))


def _loadtxt_problem(message: str, header: list[str]) -> str:
    """numpy's "could not convert string 'x' to float64 at row 1, column 3." -> file line and column name."""
    found = re.search(r"string '(.*)' to \w+ at row (\d+), column (\d+)", message)
    if found is None:
        return message.rstrip(".")
    value, row, column = found.group(1), int(found.group(2)), int(found.group(3))
    name = header[column - 1] if 0 < column <= len(header) else f"column {column}"
    return f"line {row + 2}: {name}: not a number: {value!r}"  # numpy counts data rows from 0; line 1 = header


def slit_samples_to_scan(rig: RigConfig, columns: dict[str, np.ndarray], source: str = "<slit scan>") -> Scan:
    """Raw samples (the CSV's columns by name) -> :class:`Scan`: range gate, calibration, body mask."""
    scanner = rig.scanner
    range_m = np.asarray(columns["range_m"], dtype=np.float64)
    keep = (range_m >= scanner.min_range_m) & (range_m <= scanner.max_range_m)
    n_beyond = int(np.count_nonzero(range_m > scanner.max_range_m))  # the LMS200's overflow code included
    points = rig.yaw_table.points_scanner(
        np.asarray(columns["table_angle_deg"])[keep], np.asarray(columns["beam_angle_deg"])[keep], range_m[keep]
    )
    kept = np.flatnonzero(keep)
    if scanner.body_mask is not None and len(points):
        T = rig.T_body_scanner
        points_body = transform_points(points, T[:3, :3], T[:3, 3])
        lo, hi = np.asarray(scanner.body_mask.min_xyz_m), np.asarray(scanner.body_mask.max_xyz_m)
        outside = ~np.all((points_body >= lo) & (points_body <= hi), axis=1)
        points, kept = points[outside], kept[outside]
    if len(points) == 0:
        raise MappingError(
            f"{source}: no returns within {scanner.min_range_m}-{scanner.max_range_m} m outside the body mask"
        )
    optional = {name: np.asarray(columns[name])[kept] if name in columns else None for name in ("intensity", "time_s")}
    return Scan(
        points,
        _column(optional["intensity"], len(points), np.float32),
        _column(optional["time_s"], len(points), np.float64),
        n_beyond,
    )


def slit_angles_deg(rig: RigConfig, ray_index: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """(table encoder reading, beam angle) in degrees of rows of ``LaserScannerConfig.directions_scanner()``.

    What the instrument logs for those rays under the rig's calibration (the inverse of
    :meth:`YawTableCalibration.points_scanner`'s angles); used to write a simulated scan as raw data.
    """
    scanner: LaserScannerConfig = rig.scanner
    n_beams_full = (
        int(np.floor((scanner.slit_max_elevation_deg - scanner.slit_min_elevation_deg) / scanner.slit_step_deg + 1e-9))
        + 1
    )
    n_beams = len(range(0, n_beams_full, scanner.decimation))
    index = np.asarray(ray_index, dtype=np.int64)
    table_k, beam_j = np.divmod(index, n_beams)
    psi_deg = scanner.table_step_deg * scanner.decimation * table_k
    elevation_deg = scanner.slit_min_elevation_deg + scanner.slit_step_deg * scanner.decimation * beam_j
    calibration = rig.yaw_table
    return psi_deg / calibration.encoder_scale + calibration.encoder_zero_deg, elevation_deg + calibration.beam_zero_deg
