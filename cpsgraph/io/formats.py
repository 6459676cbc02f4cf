"""Map and trajectory files: PLY (binary; written with numpy, read with Open3D), LAS 1.4 (laspy), TUM (for evo).

Every writer is atomic: it writes a temporary file in the target's folder, then ``os.replace``s it,
so a reader never sees a half-written file and a failed write leaves the old file intact.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cpsgraph._open3d import import_open3d
from cpsgraph.campaign.scans import check_point_cloud_header, regular_file_size
from cpsgraph.errors import MappingError, OutputError
from cpsgraph.geometry import FloatArray, as_pose_matrix
from cpsgraph.io.atomic import atomic_path

logger = logging.getLogger(__name__)

LAS_SCALE_M = 1.0e-4  # 0.1 mm integer steps: far below the scanner's 10 mm


def _points(points_xyz: FloatArray) -> FloatArray:
    points = np.asarray(points_xyz, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MappingError(f"points must have shape (N, 3), got {points.shape}")
    return points


def write_ply(path: str | Path, points_xyz: FloatArray) -> None:
    """Binary little-endian PLY point cloud (float64 xyz), the layout Open3D writes and reads.

    Written straight from the array (no Open3D copy: a 22 M-point voxel map would take 0.5 GB more).
    """
    points = np.ascontiguousarray(_points(points_xyz), dtype="<f8")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment Created by cpsgraph\n"
        f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )
    with atomic_path(path) as tmp, write_errors(path), tmp.open("wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(memoryview(points).cast("B"))  # no copy; unlike ndarray.tofile, a full disk is ENOSPC


@contextlib.contextmanager
def write_errors(path: str | Path) -> Iterator[None]:
    """A failed write (a full disk: an OSError without a file name) as one line naming ``path``."""
    try:
        yield
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None


def read_ply(path: str | Path) -> FloatArray:
    """(N, 3) points of a PLY point cloud, read completely or refused (the header checked against the
    file's size first, as for a scan: :func:`cpsgraph.campaign.scans.check_point_cloud_header`)."""
    path = Path(path)
    n_declared = check_point_cloud_header(path, regular_file_size(path))
    points = np.asarray(import_open3d().io.read_point_cloud(str(path)).points, dtype=np.float64)
    if len(points) != n_declared:
        raise MappingError(f"{path}: Open3D read {len(points)} points but the header declares {n_declared}")
    return points


def write_mesh_ply(path: str | Path, mesh: Any) -> None:
    """A legacy ``open3d.geometry.TriangleMesh`` as binary PLY."""
    o3d = import_open3d()
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise MappingError(f"{path}: Open3D could not write the mesh")


def write_las(path: str | Path, points_xyz: FloatArray) -> None:
    """LAS 1.4, point format 6, scale 1e-4 m, offset at the cloud's floor (metres, world frame)."""
    import laspy

    points = _points(points_xyz)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, LAS_SCALE_M)
    header.offsets = np.floor(points.min(axis=0)) if len(points) else np.zeros(3)
    span_m = np.ptp(points, axis=0) if len(points) else np.zeros(3)
    if np.any(span_m / LAS_SCALE_M >= 2**31 - 1):
        raise MappingError(f"{path}: cloud spans {span_m.max():.0f} m, too large for LAS at {LAS_SCALE_M} m scale")
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    with atomic_path(path) as tmp, write_errors(path):
        try:
            las.write(str(tmp))
        except RuntimeError as exc:  # lazrs
            raise OutputError(f"{path}: cannot write ({exc})") from None


def read_las(path: str | Path) -> FloatArray:
    """(N, 3) scaled xyz of a LAS/LAZ file (metres)."""
    import laspy

    try:
        las = laspy.read(str(path))
    except (OSError, laspy.errors.LaspyException) as exc:
        raise MappingError(f"{path}: cannot read LAS ({exc})") from None
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)


def write_tum(path: str | Path, timestamps_s: Sequence[float] | FloatArray, poses: Sequence[Any]) -> None:
    """TUM trajectory ``t tx ty tz qx qy qz qw`` per line (evo: ``evo_traj tum file``).

    ``poses`` are 4x4 ``T_world_body`` matrices or ``gtsam.Pose3``.
    """
    stamps = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    if len(stamps) != len(poses):
        raise MappingError(f"{path}: {len(stamps)} timestamps but {len(poses)} poses")
    matrices = np.array([as_pose_matrix(T) for T in poses]).reshape(-1, 4, 4)
    if not np.all(np.isfinite(stamps)) or not np.all(np.isfinite(matrices)):
        raise MappingError(f"{path}: non-finite timestamp or pose")
    quats_xyzw = Rotation.from_matrix(matrices[:, :3, :3]).as_quat() if len(matrices) else np.empty((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, q in zip(stamps, matrices, quats_xyzw, strict=True):
        values = [*T[:3, 3], *q]
        lines.append(f"{t:.9f} " + " ".join(f"{v:.12g}" for v in values))
    with atomic_path(path) as tmp, write_errors(path):
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def read_tum(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """(timestamps (N,), poses (N, 4, 4)) from a TUM file; ``#`` lines and blank lines are skipped."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise MappingError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise MappingError(f"{path}: byte {exc.start} is not UTF-8 text (a TUM file is text)") from None
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.replace(",", " ").split()
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise MappingError(f"{path}:{line_no}: not a number in {stripped!r}") from None
        if len(values) != 8:
            raise MappingError(f"{path}:{line_no}: expected 8 values (t tx ty tz qx qy qz qw), got {len(values)}")
        rows.append(values)
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if len(data):
        try:
            poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
        except ValueError as exc:  # a zero-norm quaternion
            raise MappingError(f"{path}: invalid quaternion ({exc})") from None
        poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses
