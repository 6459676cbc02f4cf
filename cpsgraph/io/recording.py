"""A rerun recording (``.rrd``) of a campaign: scene, stops with covariances, shots, scans, map.

Uses an explicit ``rr.RecordingStream("cpsgraph")`` saved to a file, so nothing global leaks into
a notebook's own rerun session.  Timeline ``cps_step`` (sequence) is the CPS step index.

Entity layout::

    world/scene                  Mesh3D, static
    world/stops/<name>           Transform3D + TransformAxes3D at the stop's step
    world/covariance/<name>      Ellipsoids3D (``ellipsoid_sigma``-sigma, world xyz) at the step
    world/trajectory/<robot>     LineStrips3D, static: the stops of one robot in step order
    world/shots                  LineStrips3D at each step: total-station sight lines
    world/scans/scan_<i>         Points3D at the scan's step (one entity per scan: they accumulate)
    world/map                    Points3D, static: the assembled map

Read back (rerun-sdk 0.41): ``rr.chunk.RrdReader(path).stream()`` yields ``rr.chunk.Chunk``s with
``.entity_path``; ``.collect()`` gathers them.

Coordinates: rerun stores positions, translations and mesh vertices in single precision (float32: a
step of 0.25 m at a northing of 4 000 000 m, 0.5 m at ECEF's 6.4e6 m).  So every world position is
written *origin-shifted*: ``stored = world - origin_xyz_m``, with the origin (:func:`recording_origin`)
the centre of the campaign's stops rounded to :data:`ORIGIN_STEP_M` (a local campaign near the world
origin keeps an origin of zero: the recording shows its world coordinates as they are).  The stored
numbers then stay within the campaign's extent plus 50 m, where float32 steps are 4 um at 50 m and
61 um at 1 km.  The origin itself is a recording property, in double precision:
``/__properties/world_origin`` with ``origin_xyz_m`` (float64 x, y, z, m), ``crs`` (the campaign's
coordinate reference system, empty: local ENU) and ``note`` (the rule in words); ``rerun`` shows it
among the recording's properties, :func:`read_recording_origin` reads it back.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections import defaultdict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from cpsgraph.errors import MappingError, OutputError
from cpsgraph.geometry import FloatArray, as_pose_matrix
from cpsgraph.io.atomic import atomic_path

logger = logging.getLogger(__name__)

TIMELINE = "cps_step"
ORIGIN_ENTITY = "world_origin"  # recording property: /__properties/world_origin
# The origin is rounded to 100 m: the stored numbers read as offsets from a round point, a campaign
# within 50 m of the world origin keeps an origin of zero, and two campaigns that differ by a shift of
# whole 100 m store the same float32 numbers.
ORIGIN_STEP_M = 100.0


def entity_name(name: str) -> str:
    """A stop or robot name as one entity-path part (``parent/3`` -> ``parent_3``)."""
    cleaned = re.sub(r"[^A-Za-z0-9_\-]", "_", name)
    return cleaned or "_"


def _robot_of(stop_name: str) -> str:
    """``"parent/3"``, ``"parent_3"`` or ``"parent"`` -> ``"parent"`` (trajectory grouping)."""
    return re.split(r"[/:]|_(?=\d+$)", stop_name, maxsplit=1)[0]


def _ellipsoid(covariance_xyz: FloatArray, n_sigma: float) -> tuple[FloatArray, FloatArray]:
    """Half sizes (3,) and rotation quaternion (x, y, z, w) of an ``n_sigma`` covariance ellipsoid."""
    from scipy.spatial.transform import Rotation

    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (covariance_xyz + covariance_xyz.T))
    if np.linalg.det(eigenvectors) < 0.0:
        eigenvectors[:, 0] *= -1.0
    half_sizes = n_sigma * np.sqrt(np.clip(eigenvalues, 0.0, None))
    return half_sizes, Rotation.from_matrix(eigenvectors).as_quat()


# Encoding the last chunks and the footer takes milliseconds; a minute means rerun is stuck.
FLUSH_TIMEOUT_S = 60.0


def recording_origin(
    stops: Sequence[dict[str, Any]], scene_mesh: Any | None = None, map_points: FloatArray | None = None
) -> FloatArray:
    """The world point subtracted from every position of a recording (module docstring): the centre of
    the stops' bounding box (else of the scene mesh, else of the map) rounded to :data:`ORIGIN_STEP_M`."""
    positions: FloatArray | None = None
    if stops:
        positions = np.array([as_pose_matrix(stop["T_world_body"])[:3, 3] for stop in stops if "T_world_body" in stop])
    if (positions is None or not len(positions)) and scene_mesh is not None and len(scene_mesh.vertices):
        positions = np.asarray(scene_mesh.vertices, dtype=np.float64)
    if (positions is None or not len(positions)) and map_points is not None and len(map_points):
        positions = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    if positions is None or not len(positions) or not np.all(np.isfinite(positions)):
        return np.zeros(3)
    centre = 0.5 * (positions.min(axis=0) + positions.max(axis=0))
    return np.round(centre / ORIGIN_STEP_M) * ORIGIN_STEP_M + 0.0  # + 0.0: no -0.0 in the property


def read_recording_origin(path: str | Path) -> tuple[FloatArray, str]:
    """``(origin_xyz_m, crs)`` of a recording written here (zero and "" for one without the property)."""
    import rerun as rr

    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == f"/__properties/{ORIGIN_ENTITY}":
            batch = chunk.to_record_batch()
            origin = np.array(batch.column("origin_xyz_m").to_pylist()[-1], dtype=np.float64)
            crs = batch.column("crs").to_pylist()[-1][0] if "crs" in batch.schema.names else ""
            return origin, crs
    return np.zeros(3), ""


def write_recording(
    path: str | Path,
    scene_mesh: Any | None,
    stops: Sequence[dict[str, Any]],
    shots: Sequence[tuple[int, FloatArray, FloatArray]],
    scans_world: Sequence[tuple[int, FloatArray]],
    map_points: FloatArray | None,
    *,
    ellipsoid_sigma: float = 3.0,
    axis_length_m: float = 0.5,
    origin_xyz_m: FloatArray | None = None,
    crs: str = "",
) -> None:
    """Write one ``.rrd`` file (atomically).

    ``stops``: dicts ``{name, step, T_world_body (4x4 or Pose3), covariance_xyz (3x3, m^2) or None}``;
    ``shots``: ``(step, from_xyz, to_xyz)`` in the world frame; ``scans_world``: ``(step, points (N, 3))``.
    Every position is stored minus ``origin_xyz_m`` (default :func:`recording_origin`), which is kept in
    double precision as the recording property ``world_origin`` with ``crs`` (module docstring).

    rerun encodes into memory (``binary_stream``) and this function writes the bytes: ``rr.save``'s
    file sink wrote from a background thread, logged ENOSPC there and left the final flush waiting for
    ever, deaf to Ctrl-C and SIGTERM (issue 16).  Here a failed write raises :class:`OutputError`.  The
    encoded recording is held in memory until written: about the size of the clouds given (already in memory).
    """
    import rerun as rr

    origin = recording_origin(stops, scene_mesh, map_points) if origin_xyz_m is None else np.asarray(origin_xyz_m)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(origin)):
        raise MappingError(f"{path}: non-finite recording origin {origin.tolist()}")
    rec = rr.RecordingStream("cpsgraph")
    rec.set_log_time_enabled(False)  # only the cps_step timeline: no wall-clock noise in the file
    stream = rec.binary_stream()
    with atomic_path(path) as tmp, _output_file(path, tmp) as handle:
        try:
            rec.send_property(
                ORIGIN_ENTITY,
                rr.AnyValues(
                    origin_xyz_m=origin,
                    crs=str(crs),
                    note="world position = stored position + origin_xyz_m (float64); stored positions are float32",
                ),
            )
            _log_scene(rec, scene_mesh, origin)
            _log_stops(rec, path, stops, ellipsoid_sigma, axis_length_m, origin)
            _log_shots(rec, shots, origin)
            for i, (step, points) in enumerate(scans_world):
                rec.set_time(TIMELINE, sequence=int(step))
                rec.log(f"world/scans/scan_{i:03d}", rr.Points3D(_shifted(points, origin), radii=0.02))
            if map_points is not None:
                rec.log("world/map", rr.Points3D(_shifted(map_points, origin), radii=0.02), static=True)
            handle.write(_finish(path, stream))  # one read: the bytes of several reads failed rerun's CRC check
        finally:
            rec.disconnect()
    logger.info(
        "wrote rerun recording %s (%d stops, %d shots, %d scans)", path, len(stops), len(shots), len(scans_world)
    )


@contextlib.contextmanager
def _output_file(path: str | Path, tmp: Path) -> Iterator[BinaryIO]:
    """``tmp`` open for writing; a failed write or close (disk full) is one line naming ``path``."""
    try:
        with tmp.open("wb") as handle:
            yield handle
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _finish(path: str | Path, stream: Any) -> bytes:
    """The stream's last bytes (its final chunks and footer), waiting at most :data:`FLUSH_TIMEOUT_S`."""
    try:
        return stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
    except (RuntimeError, TimeoutError) as exc:
        raise OutputError(f"{path}: rerun did not finish the recording ({exc})") from None


def _shifted(points_world_xyz: FloatArray, origin_xyz_m: FloatArray) -> np.ndarray:
    """World points minus the origin, in double, then float32 (what rerun stores)."""
    return (np.asarray(points_world_xyz, dtype=np.float64).reshape(-1, 3) - origin_xyz_m).astype(np.float32)


def _log_scene(rec: Any, scene_mesh: Any | None, origin_xyz_m: FloatArray) -> None:
    import rerun as rr

    if scene_mesh is None or not len(scene_mesh.triangles):
        return
    if not scene_mesh.has_vertex_normals():
        scene_mesh.compute_vertex_normals()
    rec.log(
        "world/scene",
        rr.Mesh3D(
            vertex_positions=_shifted(np.asarray(scene_mesh.vertices), origin_xyz_m),
            triangle_indices=np.asarray(scene_mesh.triangles, dtype=np.uint32),
            vertex_normals=np.asarray(scene_mesh.vertex_normals, dtype=np.float32),
            albedo_factor=[180, 180, 190, 255],
        ),
        static=True,
    )


def _log_stops(
    rec: Any,
    path: str | Path,
    stops: Sequence[dict[str, Any]],
    ellipsoid_sigma: float,
    axis_length_m: float,
    origin_xyz_m: FloatArray,
) -> None:
    """Each stop's pose and covariance ellipsoid at its step; each robot's trajectory, static."""
    import rerun as rr

    tracks: dict[str, list[tuple[int, FloatArray]]] = defaultdict(list)
    for stop in stops:
        try:
            name, step, T = str(stop["name"]), int(stop["step"]), as_pose_matrix(stop["T_world_body"])
        except KeyError as exc:
            raise MappingError(f"{path}: a stop lacks the key {exc}") from None
        entity = entity_name(name)
        position = T[:3, 3] - origin_xyz_m
        tracks[_robot_of(name)].append((step, position))
        rec.set_time(TIMELINE, sequence=step)
        rec.log(
            f"world/stops/{entity}",
            rr.Transform3D(translation=position, mat3x3=T[:3, :3]),
            rr.TransformAxes3D(axis_length_m),
        )
        covariance = stop.get("covariance_xyz")
        if covariance is not None:
            half_sizes, quat_xyzw = _ellipsoid(np.asarray(covariance, dtype=np.float64), ellipsoid_sigma)
            rec.log(
                f"world/covariance/{entity}",
                rr.Ellipsoids3D(centers=[position], half_sizes=[half_sizes], quaternions=[quat_xyzw], labels=[name]),
            )
    for robot, track in tracks.items():
        positions = np.array([p for _, p in sorted(track, key=lambda sp: sp[0])])
        rec.log(f"world/trajectory/{entity_name(robot)}", rr.LineStrips3D([positions]), static=True)


def _log_shots(rec: Any, shots: Sequence[tuple[int, FloatArray, FloatArray]], origin_xyz_m: FloatArray) -> None:
    import rerun as rr

    shots_by_step: dict[int, list[FloatArray]] = defaultdict(list)
    for step, from_xyz, to_xyz in shots:
        shots_by_step[int(step)].append(_shifted(np.array([from_xyz, to_xyz], dtype=np.float64), origin_xyz_m))
    for step, strips in sorted(shots_by_step.items()):
        rec.set_time(TIMELINE, sequence=step)
        rec.log("world/shots", rr.LineStrips3D(strips, colors=[[255, 80, 40]]))
