"""Campaign-folder inputs written by cpsgraph (the simulator's campaign, tests): ``rig.yaml`` and one scan per stop.

Readers live in :mod:`cpsgraph.campaign.rig` and :mod:`cpsgraph.campaign.scans`; every writer here goes
through :func:`cpsgraph.io.atomic.atomic_path`.  :func:`write_scan` writes the format its suffix names
(``.ply``/``.pcd`` with Open3D's tensor I/O, ``.las``/``.laz`` with laspy, ``.e57`` with pye57), in the
scanner frame, with the scan's intensity and time where the format carries them (LAZ intensity is
uint16: :func:`cpsgraph.io.laz.las_intensity` scales 0..1 intensities by 65535).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from cpsgraph._open3d import import_open3d
from cpsgraph.campaign.rig import RigConfig
from cpsgraph.campaign.scans import (
    SLIT_COLUMNS,
    SLIT_SUFFIX,
    Scan,
    check_point_cloud_header,
    regular_file_size,
    scan_suffix,
)
from cpsgraph.errors import MappingError, OutputError
from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import atomic_path
from cpsgraph.io.e57 import open_e57_writer
from cpsgraph.io.formats import write_errors
from cpsgraph.io.laz import las_intensity, open_laz_writer


def write_rig(path: str | Path, rig: RigConfig) -> None:
    """Write ``rig`` as YAML (every field spelled out), atomically; :func:`~cpsgraph.campaign.rig.read_rig` reads it."""
    text = yaml.safe_dump(rig.model_dump(mode="json"), sort_keys=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_scan(path: str | Path, scan: Scan) -> None:
    """One scanner-frame scan in the format of ``path``'s suffix (not ``.slit.csv``: see :func:`write_slit_scan`)."""
    path = Path(path)
    suffix = scan_suffix(path)
    if suffix is None or suffix == SLIT_SUFFIX:
        raise MappingError(f"{path}: write_scan writes .ply, .pcd, .las, .laz or .e57")
    points = np.asarray(scan.points_scanner_xyz, dtype=np.float64)
    if suffix == ".ply":
        _write_ply_scan(path, scan, points)
    elif suffix == ".pcd":
        _write_open3d(path, scan, points)
    elif suffix in (".las", ".laz"):
        if suffix == ".las":
            raise MappingError(f"{path}: write scans as .laz (compressed); .las is read")
        with open_laz_writer(path) as laz:
            laz.append(points, 0, las_intensity(scan.intensity), scan.time_s)
    else:
        with open_e57_writer(path) as e57:
            e57.append(path.name[: -len(suffix)], points, np.eye(4), scan.intensity)


def _write_ply_scan(path: Path, scan: Scan, points: FloatArray) -> None:
    """Binary little-endian PLY with the properties Open3D writes (``double x y z``, ``float intensity``,
    ``double time``), written here: on a full disk Open3D's RPly printed one line per failed block on
    stderr and reported success, leaving a truncated scan (measured: 1700 of 10000 vertices)."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if scan.intensity is not None:
        fields.append(("intensity", "<f4"))
    if scan.time_s is not None:
        fields.append(("time", "<f8"))
    rows = np.empty(len(points), dtype=fields)
    rows["x"], rows["y"], rows["z"] = points[:, 0], points[:, 1], points[:, 2]
    if scan.intensity is not None:
        rows["intensity"] = np.asarray(scan.intensity, dtype=np.float32).reshape(len(points))
    if scan.time_s is not None:
        rows["time"] = np.asarray(scan.time_s, dtype=np.float64).reshape(len(points))
    ply_type = {"<f8": "double", "<f4": "float"}
    header = "ply\nformat binary_little_endian 1.0\ncomment Created by cpsgraph\n" + f"element vertex {len(points)}\n"
    header += "".join(f"property {ply_type[kind]} {name}\n" for name, kind in fields) + "end_header\n"
    with atomic_path(path) as tmp, write_errors(path), tmp.open("wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(memoryview(rows.view(np.uint8)))


def _write_open3d(path: Path, scan: Scan, points: FloatArray) -> None:
    o3d = import_open3d()
    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(points)
    if scan.intensity is not None:
        cloud.point.intensity = o3d.core.Tensor(np.asarray(scan.intensity, dtype=np.float32).reshape(-1, 1))
    if scan.time_s is not None:
        cloud.point.time = o3d.core.Tensor(np.asarray(scan.time_s, dtype=np.float64).reshape(-1, 1))
    with atomic_path(path) as tmp, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if not o3d.t.io.write_point_cloud(str(tmp), cloud, write_ascii=False):  # it says no more than False
            raise OutputError(f"{path}: Open3D could not write the scan (disk full or not writable?)")
        try:  # the file must hold every point (Open3D's PLY writer once reported success on a short write)
            check_point_cloud_header(tmp, regular_file_size(tmp))
        except MappingError as exc:
            raise OutputError(f"{path}: written incompletely ({str(exc).split(': ', 1)[-1]})") from None


def write_slit_scan(
    path: str | Path,
    table_angle_deg: FloatArray,
    beam_angle_deg: FloatArray,
    range_m: FloatArray,
    intensity: np.ndarray | None = None,
    time_s: np.ndarray | None = None,
) -> None:
    """Write a raw slit-scan CSV (module docstring), atomically; ranges to 0.01 mm, angles to 1e-6 deg."""
    columns = [np.asarray(table_angle_deg, float), np.asarray(beam_angle_deg, float), np.asarray(range_m, float)]
    names, formats = list(SLIT_COLUMNS[:3]), ["%.6f", "%.6f", "%.5f"]
    for name, values, fmt in (("intensity", intensity, "%.6g"), ("time_s", time_s, "%.6f")):
        if values is not None:
            columns.append(np.asarray(values, float))
            names.append(name)
            formats.append(fmt)
    if len({len(c) for c in columns}) != 1:
        raise MappingError(f"{path}: slit-scan columns differ in length")
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.column_stack(columns), fmt=formats, delimiter=",", header=",".join(names), comments="")
