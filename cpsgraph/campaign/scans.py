"""Read one 3-D scan per stop, points in the scanner frame: PLY, PCD, LAS/LAZ, E57 and raw slit scans.

A campaign folder's ``scans/<station>.<ext>`` holds one scan per stop that scanned.  Readers by suffix:

==============  ======================================  ====================================
suffix          library                                 optional per-point fields
==============  ======================================  ====================================
``.ply .pcd``   Open3D tensor I/O                       ``intensity``; ``time`` (or ``timestamp``); colour
``.las .laz``   laspy (+ lazrs for LAZ)                 ``intensity``; ``gps_time``; RGB; return numbers
``.e57``        pye57 (one scan, or one setup of many)  ``intensity``; RGB (pye57 reads no time stamps)
``.slit.csv``   numpy; needs the rig's calibration      ``intensity``; ``time_s``
==============  ======================================  ====================================

Colour is kept as LAS stores it, 16 bits per channel (``Scan.rgb``, uint16): 8-bit colour (PLY's
uchar, E57's usual 0..255 ``colorLimits``) is scaled by 65535 / its maximum (x257 for 8 bits), float
colour in 0..1 (Open3D) by 65535.  Return numbers (LAS only) are kept where the file has valid ones
(1..15), else every point is a single return when written.

E57 points are read *raw*, in the scan's own frame (the scanner frame); the pose stored in the file
(``Scan.T_stored_scanner``: the scanner in the file's project frame, as the scanner's own registration
put it) is returned beside them, and ``cpsgraph map`` reports it against the solved pose
(:mod:`cpsgraph.mapping.registration_check`).  Cartesian and spherical E57 scans are read; points flagged
invalid are dropped.  A project E57 with several setups (what Cyclone, RealWorks, FARO Scene and
Riegl export) is read setup by setup: :class:`ScanSource` names the file and the setup, and
:func:`e57_setups` lists them (name and pose, no points read).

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
import dataclasses
import errno
import logging
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterator, Mapping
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
    """One stop's scan: scanner-frame points and optional per-point intensity (file units), time (s),
    colour (16 bits per channel), return numbers, and the pose the file stores for it."""

    points_scanner_xyz: FloatArray  # (N, 3) float64, m
    intensity: np.ndarray | None = None  # (N,) float32, as stored in the file
    time_s: np.ndarray | None = None  # (N,) float64
    n_beyond_max_range: int = 0  # points farther than the rig's max_range_m from the scanner, dropped on reading
    rgb: np.ndarray | None = None  # (N, 3) uint16, 0..65535 (LAS's colour)
    return_number: np.ndarray | None = None  # (N,) uint8, 1..15 (LAS)
    number_of_returns: np.ndarray | None = None  # (N,) uint8, 1..15
    T_stored_scanner: FloatArray | None = None  # (4, 4) the scanner in the file's project frame (E57 pose)

    def __len__(self) -> int:
        return len(self.points_scanner_xyz)

    def subset(self, keep: np.ndarray, n_dropped: int = 0) -> Scan:
        """The scan's points ``keep`` (a boolean mask or indices), ``n_dropped`` more counted beyond range."""

        def take(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None else values[keep]

        return Scan(
            self.points_scanner_xyz[keep],
            take(self.intensity),
            take(self.time_s),
            self.n_beyond_max_range + n_dropped,
            take(self.rgb),
            take(self.return_number),
            take(self.number_of_returns),
            self.T_stored_scanner,
        )


@dataclass(frozen=True)
class ScanSource:
    """One setup (scan) of a project E57 that holds several: the file, the setup's index and name."""

    path: Path
    setup: int
    setup_name: str

    def __str__(self) -> str:
        return f"{self.path} setup {self.setup_name!r}"


ScanInput = str | os.PathLike[str] | ScanSource


@dataclass(frozen=True)
class E57Setup:
    """A scan of an E57 file, from its header: index, name, stored pose (``T_stored_scanner``), colour."""

    index: int
    name: str
    T_stored_scanner: FloatArray | None  # None: the file stores no pose
    has_colour: bool


def scan_suffix(path: str | Path) -> str | None:
    """The recognised scan suffix of ``path`` (lower case), or None."""
    name = Path(path).name.lower()
    return next((suffix for suffix in SCAN_SUFFIXES if name.endswith(suffix)), None)


def find_scans(scans_dir: str | Path, setup_stops: Mapping[str, str] | None = None) -> dict[str, Path | ScanSource]:
    """``{station: file}`` for every recognised scan file in ``scans_dir`` (sorted by station).

    A file's station is its name without the suffix; an E57 with several setups gives one
    :class:`ScanSource` per setup instead, its station the setup's name or ``setup_stops[name]``
    (``campaign.yaml`` ``setups:``).  Two scans of one station are refused, naming both."""
    folder = Path(scans_dir)
    if not folder.is_dir():
        raise MappingError(f"{folder}: scans folder does not exist")
    setup_stops = dict(setup_stops or {})
    found: dict[str, Path | ScanSource] = {}

    def add(station: str, source: Path | ScanSource) -> None:
        if station in found:
            raise MappingError(
                f"{folder}: two scans for station {station!r} ({_named(found[station])}, {_named(source)})"
            )
        found[station] = source

    for path in sorted(folder.iterdir()):
        suffix = scan_suffix(path)
        if suffix is None:
            continue
        regular_file_size(path)  # a folder, a device or a broken link named like a scan is refused, not skipped
        setups = e57_setups(path) if suffix == ".e57" else []
        if len(setups) > 1:
            for setup in setups:
                add(setup_stops.get(setup.name, setup.name), ScanSource(path, setup.index, setup.name))
        else:
            add(path.name[: -len(suffix)], path)
    return dict(sorted(found.items()))


def _named(source: Path | ScanSource) -> str:
    return source.path.name + f" setup {source.setup_name!r}" if isinstance(source, ScanSource) else source.name


def e57_setups(path: str | Path) -> list[E57Setup]:
    """The scans of an E57 file from its headers (no points read): name, stored pose, colour."""
    import pye57

    e57 = _open_e57(Path(path))
    try:
        setups = []
        for index in range(e57.scan_count):
            header = e57.get_header(index)
            name = str(header["name"].value()) if header.node.isDefined("name") else f"scan {index}"
            T = None
            if header.has_pose():
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = header.rotation_matrix, header.translation
            setups.append(E57Setup(index, name, T, "colorRed" in header.point_fields))
        return setups
    except (pye57.libe57.E57Exception, ValueError, RuntimeError) as exc:
        raise MappingError(f"{path}: cannot read E57 scan headers ({_first_line(exc)})") from None
    finally:
        e57.close()


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _open_e57(path: Path) -> object:
    import pye57

    try:
        return pye57.E57(str(path))
    except pye57.libe57.E57Exception as exc:
        raise MappingError(f"{path}: cannot read E57 ({_first_line(exc)})") from None


def scan_has_colour(source: ScanInput) -> bool:
    """Whether a scan file carries colour, from its header (no points read): LAS point formats with RGB,
    E57 ``colorRed``, PLY ``red``, PCD ``rgb``/``rgba``."""
    if isinstance(source, ScanSource):
        return e57_setups(source.path)[source.setup].has_colour
    path = Path(source)
    suffix = scan_suffix(path)
    if suffix in (".las", ".laz"):
        import laspy

        try:
            with quiet_laspy_reader(), laspy.open(str(path)) as reader:
                return "red" in reader.header.point_format.dimension_names
        except (OSError, ValueError, RuntimeError, laspy.errors.LaspyException) as exc:
            raise MappingError(f"{path}: cannot read LAS/LAZ ({exc})") from None
    if suffix == ".e57":
        return any(setup.has_colour for setup in e57_setups(path))
    if suffix in (".ply", ".pcd"):
        try:
            with path.open("rb") as handle:
                head = handle.read(_HEADER_MAX_BYTES).split(b"end_header" if suffix == ".ply" else b"\nDATA", 1)[0]
        except OSError as exc:
            raise MappingError(f"{path}: cannot read ({exc.strerror or exc})") from None
        words = set(head.lower().split())
        return b"red" in words if suffix == ".ply" else bool(words & {b"rgb", b"rgba"})
    return False


def read_scan(
    source: ScanInput, rig: RigConfig | None = None, T_scanner_file: FloatArray | None = None, frame: str = "scanner"
) -> Scan:
    """Read one scan by its suffix (or one setup of a project E57); a raw slit scan needs ``rig``.

    ``T_scanner_file``: the file's points are in another frame (``campaign.yaml`` ``scans_frame:
    project``): they are moved to the scanner frame with it before the rig's range gate, whose message
    then names ``frame``."""
    if isinstance(source, ScanSource):
        scan = _read_e57(source.path, source.setup, str(source))
        return _gated(scan, rig, T_scanner_file, frame, str(source))
    path = Path(source)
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
        scan = _read_e57(path, None, str(path))
    if suffix == SLIT_SUFFIX:  # a slit scan is range-gated row by row on reading
        return scan
    return _gated(scan, rig, T_scanner_file, frame, str(path))


def _gated(scan: Scan, rig: RigConfig | None, T_scanner_file: FloatArray | None, frame: str, source: str) -> Scan:
    """Finite points, moved to the scanner frame (``T_scanner_file``), within the rig's range."""
    if not np.all(np.isfinite(scan.points_scanner_xyz)):
        raise MappingError(f"{source}: non-finite point coordinates")
    if T_scanner_file is not None:
        T = np.asarray(T_scanner_file, dtype=np.float64)
        scan = dataclasses.replace(
            scan, points_scanner_xyz=transform_points(scan.points_scanner_xyz, T[:3, :3], T[:3, 3])
        )
    if rig is not None:
        scan = within_max_range(scan, rig.scanner.max_range_m, source, frame)
    logger.debug("%s: %d points", source, len(scan))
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


def within_max_range(scan: Scan, max_range_m: float, source: str, frame: str = "scanner") -> Scan:
    """``scan`` without its points farther than ``max_range_m`` from the scanner origin (counted in
    ``n_beyond_max_range``): the rig's range applies to every format, not only to raw slit scans.

    A scan with no point within range is not in the scanner frame (a georeferenced export, UTM or a
    site grid: its points are kilometres from the origin); that is one line saying so.  ``frame``:
    "project" when the scan was moved from ``campaign.yaml``'s project frame with the solved pose (its
    points then lie far from the solved scanner: a scan in its own scanner frame, or the wrong
    ``project_to_local``)."""
    xyz = scan.points_scanner_xyz
    range_m = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))  # np.linalg.norm to 1 ulp, in 40 % of its time
    beyond = range_m > max_range_m
    n_beyond = int(np.count_nonzero(beyond))
    if n_beyond == 0:
        return scan
    if n_beyond == len(scan):
        centre = ", ".join(f"{v:.6g}" for v in scan.points_scanner_xyz.mean(axis=0))
        if frame == "project":
            raise MappingError(
                f"{source}: not in the project frame: every point lies beyond the rig's max_range_m "
                f"{max_range_m:g} m from the solved scanner position (nearest {range_m.min():.6g} m, centroid "
                f"({centre}) m in the scanner frame): a scan in its own scanner frame (campaign.yaml scans_frame: "
                "scanner), or a wrong project_to_local?"
            )
        raise MappingError(
            f"{source}: not in the scanner frame: every point lies beyond the rig's max_range_m "
            f"{max_range_m:g} m (nearest {range_m.min():.6g} m, centroid ({centre}) m: a georeferenced scan?); "
            "scans/ holds each scan in its own scanner frame, or say campaign.yaml scans_frame: project with "
            "its project_to_local (docs/scan-formats.md)"
        )
    logger.debug("%s: %d points beyond max_range_m %g m dropped", source, n_beyond, max_range_m)
    return scan.subset(~beyond, n_beyond)


def _column(values: np.ndarray | None, n: int, dtype: type) -> np.ndarray | None:
    return None if values is None else np.ascontiguousarray(np.asarray(values).reshape(n), dtype=dtype)


def _read_open3d(path: Path, size_bytes: int) -> Scan:
    n_declared = check_point_cloud_header(path, size_bytes)
    o3d = import_open3d()  # imported first whatever the file: a signal during this import is tested to stop `map`
    plain = _plain_xyz_ply(path, n_declared)
    if plain is not None:
        return Scan(plain, None, None)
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
    colours = attributes.get("colors")
    return Scan(
        points,
        _column(attributes.get("intensity"), n, np.float32),
        _column(time, n, np.float64),
        rgb=None if colours is None else rgb16(colours.reshape(n, -1)[:, :3]),
    )


_PLAIN_XYZ_PLY = {  # the whole header but its count: what write_ply and Open3D write for xyz alone
    f"ply\nformat binary_little_endian 1.0\n{comment}element vertex {{n}}\n"
    f"property {kind} x\nproperty {kind} y\nproperty {kind} z\nend_header\n": dtype
    for kind, dtype in (("double", "<f8"), ("float", "<f4"))
    for comment in ("", "comment Created by cpsgraph\n")
}


def _plain_xyz_ply(path: Path, n: int) -> FloatArray | None:
    """The points of a binary PLY holding x, y, z alone (the simulator's and ``write_ply``'s scans), read
    straight into an array: the same values as Open3D's reader, a quarter of its time (measured:
    9 ms instead of 39 ms for a 260 k-point scan of the indoor hall).  None for any other PLY (Open3D
    reads those).  The header was checked against the file size (:func:`check_point_cloud_header`)."""
    if not path.name.lower().endswith(".ply"):
        return None
    with path.open("rb") as handle:
        head = handle.read(_HEADER_MAX_BYTES)
    for layout, dtype in _PLAIN_XYZ_PLY.items():
        header = layout.format(n=n).encode("ascii")
        if head.startswith(header):
            try:
                values = np.fromfile(path, dtype=dtype, count=3 * n, offset=len(header))
            except OSError as exc:
                raise MappingError(f"{path}: cannot read ({exc.strerror or exc})") from None
            if len(values) != 3 * n:
                raise MappingError(f"{path}: truncated: header says {n} vertices, the file holds {len(values) // 3}")
            return values.reshape(n, 3).astype(np.float64, copy=False)
    return None


def rgb16(colours: np.ndarray, maximum: float | None = None) -> np.ndarray:
    """(N, 3) colour -> LAS's 16 bits per channel: integers scaled by 65535 / ``maximum`` (default: the
    type's, 255 for uint8: x257), floats (Open3D's 0..1) by 65535."""
    values = np.asarray(colours)
    if maximum is None:
        maximum = float(np.iinfo(values.dtype).max) if np.issubdtype(values.dtype, np.integer) else 1.0
    scaled = np.rint(np.asarray(values, dtype=np.float64) * (65535.0 / maximum))
    return np.clip(scaled, 0, 65535).astype(np.uint16)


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
    rgb = np.column_stack([las.red, las.green, las.blue]).astype(np.uint16) if "red" in names else None
    return_number, number_of_returns = np.asarray(las.return_number), np.asarray(las.number_of_returns)
    valid_returns = bool(
        np.all((return_number >= 1) & (return_number <= number_of_returns) & (number_of_returns <= 15))
    )  # LAS 1.0-1.3 writers often leave both 0: then none are kept (written as single returns)
    return Scan(
        points,
        _column(np.asarray(las.intensity), len(points), np.float32),
        _column(time, len(points), np.float64),
        rgb=rgb,
        return_number=return_number.astype(np.uint8) if valid_returns else None,
        number_of_returns=number_of_returns.astype(np.uint8) if valid_returns else None,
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


def _read_e57(path: Path, setup: int | None, source: str) -> Scan:
    """Scan ``setup`` of an E57 (None: the file's only one; several are refused then: they are setups,
    read by :class:`ScanSource`), with its colour and stored pose."""
    import pye57

    e57 = _open_e57(path)
    try:
        if setup is None and e57.scan_count != 1:
            raise MappingError(f"{path}: holds {e57.scan_count} scans; a campaign scan file holds exactly one")
        index = 0 if setup is None else setup
        header = e57.get_header(index)
        data = e57.read_scan_raw(index, ignore_unsupported_fields=True)
        T_stored = None
        if header.has_pose():
            T_stored = np.eye(4)
            T_stored[:3, :3], T_stored[:3, 3] = header.rotation_matrix, header.translation
        colour_max = _e57_colour_maximum(header)
    except (pye57.libe57.E57Exception, ValueError, RuntimeError) as exc:
        raise MappingError(f"{source}: cannot read E57 scan ({_first_line(exc)})") from None
    finally:
        e57.close()
    return scan_from_e57_fields(source, data, T_stored, colour_max)


def _e57_colour_maximum(header: object) -> float:
    """The scan's ``colorLimits`` red maximum (E57's colour range; 255 when not stated)."""
    node = header.node  # type: ignore[attr-defined]
    if node.isDefined("colorLimits") and node["colorLimits"].isDefined("colorRedMaximum"):
        maximum = float(node["colorLimits"]["colorRedMaximum"].value())
        return maximum if maximum > 0 else 255.0
    return 255.0


def points_from_e57_fields(source: Path | str, data: dict[str, np.ndarray]) -> tuple[FloatArray, np.ndarray | None]:
    """pye57's raw field dict -> ((N, 3) points, (N,) intensity or None): cartesian or spherical, invalid dropped."""
    points, keep = _e57_points(source, data)
    intensity = data.get("intensity")
    return points[keep], None if intensity is None else np.asarray(intensity)[keep]


def _e57_points(source: Path | str, data: dict[str, np.ndarray]) -> tuple[FloatArray, np.ndarray]:
    """(All points, which are valid) of pye57's raw fields, cartesian or spherical."""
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
    return points, keep


def scan_from_e57_fields(
    source: Path | str, data: dict[str, np.ndarray], T_stored: FloatArray | None = None, colour_max: float = 255.0
) -> Scan:
    points, keep = _e57_points(source, data)
    n = int(np.count_nonzero(keep))
    intensity = data.get("intensity")
    rgb = None
    if all(f"color{c}" in data for c in ("Red", "Green", "Blue")):
        rgb = rgb16(np.column_stack([data["colorRed"], data["colorGreen"], data["colorBlue"]])[keep], colour_max)
    return Scan(
        points[keep],
        _column(None if intensity is None else np.asarray(intensity)[keep], n, np.float32),
        rgb=rgb,
        T_stored_scanner=T_stored,
    )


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
