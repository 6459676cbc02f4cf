"""The map stage: a campaign's scans into the world, scan by scan -> voxel map, ``map.laz``, ``map.e57``, ``map.ply``.

The one home of ``cpsgraph map``'s "scans to world" stage (:mod:`cpsgraph.pipeline` calls it; the
benchmark ``benchmarks/bench_map_stream.py`` measures it).  For each stop, in order: read its scan file
(:func:`cpsgraph.campaign.scans.read_scan`), move the points to the world with ``T_world_body @
T_body_scanner``, hand them to the workers: the tiled voxel map
(:class:`~cpsgraph.mapping.voxels.StreamingVoxelMap`, out of core with ``spill_dir``), the LAZ (world
frame, scan id, intensity, colour, returns, time), the E57 (scanner frame + pose ``T_world_scanner``)
and an optional ``evaluate`` (the accuracy against a simulated truth), then drop them.  The voxel map
and ``evaluate`` are threads of their own fed through a queue of two scans; ``map.laz`` and ``map.e57``
are written by a child process (:mod:`cpsgraph.mapping.writer_process`, fed through two shared-memory
blocks) on a campaign of at least :data:`PROCESS_MIN_SCAN_BYTES` of scan files, else by two more
threads.  So at most a few scans' points are in memory at once whatever the campaign's size.  Then
:func:`write_voxel_map` merges the voxel map tile by tile into ``map.ply`` (an ``executor`` may merge
the tiles elsewhere: ``--executor ray``), so neither the map nor the raw points are ever whole in memory.

Why a process for the writers: every stage holds the GIL most of its time, so threads in one process
run one after the other (measured: a pure-Python spinner beside each stage in a thread kept 10 % of
its speed beside the read, 15 % beside the LAZ append, 21 % beside the E57 append, 38 % beside the
voxeliser; lazrs compresses and decompresses in its own thread pool while the calling thread waits
holding the GIL).  CPU time per raw point on the benchmark's rooms: read 0.43 us, LAZ 0.31 us, E57
0.18 us, voxelise 0.15 us, transform 0.04 us; the child takes the LAZ and the E57 (0.49 us) off the
caller's 0.62 us.  An error in a worker (or the child) is raised in the caller at the next scan (or at
the end); the output files then never appear (:mod:`cpsgraph.io.atomic`).

Coordinates: everything is double precision from the scan file to the outputs, at any coordinate size
(docs/scale.md).  ``map.laz``'s offset and scale are chosen before the first scan from where the points
can lie: the scanned stops' scanner positions widened by the rig's ``max_range_m`` (every point of a
scan is within it: :func:`cpsgraph.campaign.scans.read_scan` drops the others), so no point can fall
outside the file's int32 reach, whatever the campaign's coordinates.

The scan id of a stop is its position in ``stops`` (0, 1, ...); ``StreamResult.scan_names[i]`` is
the station of scan id ``i`` (stored as LAS ``point_source_id`` and E57 scan name).

This is the "scans to world" stage of ``cpsgraph map`` (:mod:`cpsgraph.pipeline`); ``on_scan(station,
scan, points_world)`` is called in the caller's thread for each scan (evaluation, recording).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cpsgraph.campaign.rig import RigConfig
from cpsgraph.campaign.scans import ScanInput, ScanSource, read_scan, scan_has_colour
from cpsgraph.errors import MappingError
from cpsgraph.geometry import as_pose_matrix, transform_points
from cpsgraph.io.e57 import open_e57_writer
from cpsgraph.io.formats import write_ply_parts
from cpsgraph.io.laz import las_intensity, open_laz_writer
from cpsgraph.mapping.voxels import StreamingVoxelMap, TileGroup, VoxelMap
from cpsgraph.mapping.writer_process import WriterProcess
from cpsgraph.progress import check_stop

logger = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class StreamResult:
    voxels: StreamingVoxelMap  # finished (with spill_dir: on disk): read it with write_voxel_map or .tiles()
    scan_names: list[str]  # station of each scan id
    n_points: int  # raw points streamed
    stage_seconds: dict[str, float]  # wall time per stage: read, transform, wait (the caller blocked on a
    # full worker queue, or on a free shared block of the writer process and the copy into it), result (the
    # voxel map's arrays) in the caller's thread; voxelise in a worker thread, laz and e57 in worker threads
    # or the writer process (its own clocks), overlapping the others
    stage_cpu_seconds: dict[str, float] = field(default_factory=dict)  # CPU time of the stage's thread, per stage
    # (time.thread_time: what the stage costs whatever else runs on the machine; lazrs' own worker threads
    # for parallel compression are not counted)

    @functools.cached_property
    def voxel_map(self) -> VoxelMap:
        """The whole voxel map in memory (small maps and tests; :func:`write_voxel_map` for any size)."""
        return self.voxels.result()


def stream_campaign_map(
    stops: Sequence[tuple[str, ScanInput]],
    T_world_body: Mapping[str, Any],
    rig: RigConfig,
    voxel_size_m: float,
    laz_path: str | Path | None = None,
    e57_path: str | Path | None = None,
    on_scan: Callable[[str, Any, Any], None] | None = None,
    crs_wkt: str = "",
    horizontal_scale: float = 1.0,
    T_local_project: Any = None,
    spill_dir: str | Path | None = None,
    evaluate: Callable[[Item], None] | None = None,
    writer_process: bool | None = None,
) -> StreamResult:
    """Map the scans of ``stops`` (``(station, scan file)``) with the poses ``T_world_body[station]``.

    ``crs_wkt``: the coordinate reference system of the world frame (OGC WKT), written into ``map.laz``
    and ``map.e57``; empty: a local frame (no CRS in the files).  ``horizontal_scale``: the grid's point
    scale factor ``k`` of a campaign in a projected CRS (:mod:`cpsgraph.campaign.crs`): a scan measures
    ground distances, so its points go to the world as ``t + diag(k, k, 1) R p`` (world axes; the poses
    are already on the grid), and ``map.e57`` stores ``R^T diag(k, k, 1) R p`` in the scanner frame so
    that its rigid pose puts them at the same grid coordinates.  1: a local frame, points unchanged.
    ``T_local_project`` (4x4): the scans are in a project frame (``campaign.yaml`` ``scans_frame:
    project``) placed in the world by it; each is moved to its scanner frame with the solved pose
    (``T_world_scanner^-1 T_local_project``), so the rig's range gate checks the scan lies around the
    solved scanner (a scan in the wrong frame is one line saying so).

    Colour: ``map.laz`` is point format 7 when any scan file has colour (read from the files' headers
    before the first scan), else 6; colour, return numbers and GPS time go through per point.
    ``spill_dir``: the voxel map's tiles go to disk there (out of core; removed by the caller after
    :func:`write_voxel_map`).  ``evaluate(item)``: called for each scan in a worker thread of its own
    (``item`` = scan id, station, :class:`~cpsgraph.campaign.scans.Scan`, world points, T_world_scanner).
    ``writer_process``: ``map.laz`` and ``map.e57`` written by a child process
    (:mod:`cpsgraph.mapping.writer_process`; the same files) instead of threads; None: when the machine
    has two cores or more and the scan files hold at least :data:`PROCESS_MIN_SCAN_BYTES`."""
    missing = [station for station, _ in stops if station not in T_world_body]
    if missing:
        raise MappingError(f"no pose for scanned station(s) {', '.join(missing[:5])}")
    T_body_scanner = rig.T_body_scanner
    voxel_map = StreamingVoxelMap(voxel_size_m, spill_dir=spill_dir)
    clock = _StageClock()
    with contextlib.ExitStack() as stack:
        laz_options = e57_options = None
        if laz_path is not None:
            bounds = scan_bounds([T_world_body[station] for station, _ in stops], rig)
            rgb = any_colour([source for _, source in stops])
            laz_options = {"path": laz_path, "bounds_xyz_m": bounds, "crs_wkt": crs_wkt, "rgb": rgb}
        if e57_path is not None:
            e57_options = {"path": e57_path, "crs_wkt": crs_wkt, "horizontal_scale": horizontal_scale}
        child = None
        writers: list[Any] = []  # the files first: the workers are joined (and raise) before any file is closed
        if (laz_options or e57_options) and _use_writer_process(writer_process, stops):
            child = stack.enter_context(WriterProcess(laz_options, e57_options))
            writers.append(child)
        else:
            for stage, write in open_scan_writers(stack, laz_options, e57_options):
                writers.append(stack.enter_context(_WriterThread(stage, write, clock)))
        if evaluate is not None:
            writers.append(stack.enter_context(_WriterThread("evaluate", evaluate, clock)))
        with _WriterThread("voxelise", _voxeliser(voxel_map), clock) as voxeliser:
            for scan_id, (station, path) in enumerate(stops):
                check_stop()  # a signal swallowed while Open3D was first imported (the first read) stops here
                T_world_scanner = as_pose_matrix(T_world_body[station]) @ T_body_scanner
                if T_local_project is None:
                    scan = clock.run("read", read_scan, path, rig)
                else:
                    T_file = np.linalg.solve(T_world_scanner, as_pose_matrix(T_local_project))
                    scan = clock.run("read", read_scan, path, rig, T_file, "project")
                points_world = clock.run(
                    "transform",
                    transform_points,
                    scan.points_scanner_xyz,
                    _grid_scaled(horizontal_scale) @ T_world_scanner[:3, :3],
                    T_world_scanner[:3, 3],
                )
                item = (scan_id, station, scan, points_world, T_world_scanner)
                for worker in (voxeliser, *writers):
                    clock.run("wait", worker.submit, item)
                if on_scan is not None:
                    clock.run("on_scan", on_scan, station, scan, points_world)
                logger.debug("streamed %s: %d points", station, len(scan))
                del scan, points_world, item
        clock.run("result", voxel_map.finish)  # the last tiles merged (and spilled)
    if child is not None:  # the child's own clocks (laz, e57, idle, files_close: they overlap the caller's)
        clock.seconds.update(child.stage_seconds)
        clock.cpu_seconds.update(child.stage_cpu_seconds)
    return StreamResult(
        voxel_map, [station for station, _ in stops], voxel_map.n_points, clock.seconds, clock.cpu_seconds
    )


# Below this the writer threads: the child's start (~1 s of imports) and its copies outweigh the overlap
# (measured: the indoor run's 137 MB of scans took 16.8 / 15.3 s with the child against 14.4 / 14.6 s
# with the threads, load 2.6-3.2); 256 MB is ~90 LAZ scans of 250 k points, ~20 s of mapping.
PROCESS_MIN_SCAN_BYTES = 256_000_000


def _use_writer_process(choice: bool | None, stops: Sequence[tuple[str, ScanInput]]) -> bool:
    if choice is not None:
        return choice
    if (os.cpu_count() or 1) < 2:
        return False
    paths = {source.path if isinstance(source, ScanSource) else Path(source) for _, source in stops}
    total = 0
    for path in paths:
        with contextlib.suppress(OSError):  # a missing file is read_scan's one line, later
            total += path.stat().st_size
    return total >= PROCESS_MIN_SCAN_BYTES


def open_scan_writers(
    stack: contextlib.ExitStack, laz_options: dict | None, e57_options: dict | None
) -> list[tuple[str, Callable[[Item], None]]]:
    """``map.laz``'s and ``map.e57``'s per-scan writers, opened on ``stack`` (the threads' here, the writer
    process's there: :mod:`cpsgraph.mapping.writer_process`)."""
    writers = []
    if laz_options is not None:
        writers.append(("laz", laz_scan_writer(stack.enter_context(open_laz_writer(**laz_options)))))
    if e57_options is not None:
        options = dict(e57_options)
        scale = options.pop("horizontal_scale", 1.0)
        writers.append(("e57", e57_scan_writer(stack.enter_context(open_e57_writer(**options)), scale)))
    return writers


def any_colour(sources: Sequence[ScanInput]) -> bool:
    """Whether any scan file has colour (headers only; a project E57's headers are read once)."""
    paths = {source.path if isinstance(source, ScanSource) else Path(source) for source in sources}
    return any(scan_has_colour(path) for path in sorted(paths))


def scan_bounds(T_world_body: Sequence[Any], rig: RigConfig) -> tuple[Any, Any] | None:
    """(low, high) world corners that hold every point of the scans taken at these body poses: the
    scanner positions widened by the rig's ``max_range_m`` (None: no pose)."""
    if not T_world_body:
        return None
    origins = np.array([(as_pose_matrix(T) @ rig.T_body_scanner)[:3, 3] for T in T_world_body])
    reach_m = float(rig.scanner.max_range_m)
    return origins.min(axis=0) - reach_m, origins.max(axis=0) + reach_m


def write_voxel_map(
    voxels: StreamingVoxelMap,
    ply_path: str | Path,
    on_part: Callable[[VoxelMap], None] | None = None,
    executor: Callable[[Callable[[TileGroup], VoxelMap], list[TileGroup]], list[VoxelMap]] | None = None,
) -> int:
    """``map.ply`` from the finished voxel map, merged tile group by tile group (``executor``: who
    merges, e.g. Ray; the same points whoever does); ``on_part`` sees each group (the evaluation, the
    recording's stride).  Returns the number of map points."""

    def parts() -> Any:
        for part in voxels.tiles(executor):
            check_stop()
            if on_part is not None:
                on_part(part)
            yield part.points_xyz

    return write_ply_parts(ply_path, parts())


class _StageClock:
    """Accumulates wall and thread CPU time per named stage (thread-safe: the writer threads report too)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self._lock = threading.Lock()

    def run(self, stage: str, function: Callable[..., T], *args: Any) -> T:
        start, start_cpu = time.perf_counter(), time.thread_time()
        try:
            return function(*args)
        finally:
            wall, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
            with self._lock:
                self.seconds[stage] = self.seconds.get(stage, 0.0) + wall
                self.cpu_seconds[stage] = self.cpu_seconds.get(stage, 0.0) + cpu


Item = tuple[int, str, Any, Any, Any]  # scan id, station, Scan, world points, T_world_scanner


def laz_scan_writer(laz: Any) -> Callable[[Item], None]:
    def write(item: Item) -> None:
        scan_id, _, scan, points_world, _ = item
        returns = None if scan.return_number is None else (scan.return_number, scan.number_of_returns)
        rgb = scan.rgb if laz.point_format != 6 else None  # colour its file's header did not announce: dropped
        laz.append(points_world, scan_id, las_intensity(scan.intensity), scan.time_s, rgb, returns)

    return write


def _voxeliser(voxel_map: StreamingVoxelMap) -> Callable[[Item], None]:
    def add(item: Item) -> None:
        scan_id, _, scan, points_world, _ = item
        voxel_map.add(points_world, scan_id, scan.intensity)

    return add


def _grid_scaled(horizontal_scale: float) -> np.ndarray:
    """``diag(k, k, 1)``: ground to grid in world axes."""
    return np.diag([horizontal_scale, horizontal_scale, 1.0])


def e57_scan_writer(e57: Any, horizontal_scale: float = 1.0) -> Callable[[Item], None]:
    def write(item: Item) -> None:
        _, station, scan, _, T_world_scanner = item
        if len(scan):  # E57 holds no empty scan: a stop that saw nothing is left out
            points = scan.points_scanner_xyz
            if horizontal_scale != 1.0:  # R^T diag(k, k, 1) R p: the rigid pose then gives the grid points
                R = T_world_scanner[:3, :3]
                points = points @ (R.T @ _grid_scaled(horizontal_scale) @ R).T
            e57.append(station, points, T_world_scanner, scan.intensity, scan.rgb)

    return write


class _WriterThread:
    """One thread applying ``write`` to each submitted scan, fed through a queue of two scans."""

    _DONE = object()

    def __init__(self, stage: str, write: Callable[[Item], None], clock: _StageClock) -> None:
        self._stage, self._write, self._clock = stage, write, clock
        self._queue: queue.Queue = queue.Queue(maxsize=2)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name=f"cpsgraph-map-{stage}", daemon=True)

    def __enter__(self) -> _WriterThread:
        self._thread.start()
        return self

    def submit(self, item: Item) -> None:
        self._raise_if_failed()
        while self._thread.is_alive():
            try:
                self._queue.put(item, timeout=0.5)
                return
            except queue.Full:
                continue
        self._raise_if_failed()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self._thread.is_alive():
            if exc_type is not None:  # the caller failed: drop what is queued, stop the thread
                with contextlib.suppress(queue.Empty):
                    while True:
                        self._queue.get_nowait()
            self._queue.put(self._DONE)
        self._thread.join()
        if exc_type is None:
            self._raise_if_failed()

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def _work(self) -> None:
        try:
            while (item := self._queue.get()) is not self._DONE:
                self._clock.run(self._stage, self._write, item)
        except BaseException as exc:  # handed to the caller's thread, raised there
            self._error = exc
