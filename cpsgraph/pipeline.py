"""``cpsgraph map``: a campaign folder -> world-frame map, trajectory, recording, summary (and evaluation).

One thin orchestrator over the stages (each a small function, named as in the data flow)::

    read campaign -> solve -> scans to world (streamed, scan by scan) -> outputs -> evaluate (truth/)

``cpsgraph run`` writes its simulated campaign as a folder and calls :func:`map_into` on it: a real
campaign and a simulated one go through exactly this code.

TUM timestamps: seconds from the folder's optional ``stop_times.csv``, else CPS steps (said in the
file's header).  CPS steps (the recording's timeline): the log's own definition — consecutive
``shots.csv`` rows with the same station form one step, numbered from 0.  A stop is stamped with
its first step, a prism with the step that first shoots it, a scan with its stop's last step.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cpsgraph.campaign.filters import without_targets
from cpsgraph.campaign.folder import CampaignFolder, read_campaign
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.scans import Scan, read_scan
from cpsgraph.errors import ConfigError, CpsError, MappingError, OutputError
from cpsgraph.estimation.solve import Solution, solve
from cpsgraph.evaluation import MapAccuracy, Truth, error_growth_table, positioning_metrics, read_truth
from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import atomic_output_dir, atomic_write_json, prepare_output
from cpsgraph.io.plots import plot_error_growth
from cpsgraph.io.report import write_observations, write_report
from cpsgraph.mapping import scan_to_world, write_tum
from cpsgraph.mapping.stream import StreamResult, stream_campaign_map, write_voxel_map
from cpsgraph.mapping.voxels import VoxelMap
from cpsgraph.progress import check_stop, progress_bar

logger = logging.getLogger(__name__)

MAP_OUTPUT_FILES = (
    "map.ply",
    "map.laz",
    "map.e57",
    "trajectory_estimate.tum",
    "recording.rrd",
    "summary.json",
    "report.html",
    "observations.csv",
)
TRUTH_OUTPUT_FILES = ("trajectory_truth.tum", "error_growth.png")


@dataclass(frozen=True)
class MapOptions:
    method: Literal["batch", "isam2"] = "batch"
    landmarks: bool = False
    refine: Literal["none", "icp"] = "none"
    voxel_m: float = 0.05
    recording_max_points_per_scan: int = 30_000
    recording_max_map_points: int = 400_000


def map_options(
    folder: CampaignFolder, method: str | None = None, landmarks: bool | None = None, refine: str | None = None
) -> MapOptions:
    """The campaign's ``campaign.yaml`` defaults, overridden by the options given."""
    defaults = folder.info.map
    method = defaults.method if method is None else method
    refine = defaults.refine if refine is None else refine
    if method not in ("batch", "isam2"):
        raise CpsError(f"--method must be batch or isam2, not {method!r}")
    if refine not in ("none", "icp"):
        raise CpsError(f"--refine must be icp (or none), not {refine!r}")
    return MapOptions(
        method,
        defaults.landmarks if landmarks is None else landmarks,
        refine,  # type: ignore[arg-type]
        defaults.voxel_m,
        defaults.recording_max_points_per_scan,
        defaults.recording_max_map_points,
    )


# ----------------------------------------------------------------------------- stages


def cps_steps(log: CampaignLog) -> tuple[dict[str, int], dict[str, int], list[int]]:
    """(first step of each stop and prism, last step of each stop, step of each shot) (module docstring)."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    shot_steps: list[int] = []
    step, previous = -1, None
    for station, target in zip(log.shot_station, log.shot_target, strict=True):
        if station != previous:
            step, previous = step + 1, station
        first.setdefault(station, step)
        first.setdefault(target, step)
        last[station] = step
        shot_steps.append(step)
    for station in log.stations:  # attitude-only stops (no shots) come after
        if station not in first:
            step += 1
            first[station] = last[station] = step
    return first, last, shot_steps


def solve_stage(folder: CampaignFolder, options: MapOptions) -> tuple[Solution, Any, dict[str, Any]]:
    """The campaign's log (without the landmark shots unless ``options.landmarks``), solved with the
    quality control of ``cpsgraph solve`` (global test, w-tests, MDB; no snooping: a flagged shot is
    reported, the map is built from the adjustment as it stands)."""
    return solve_log(folder.log, folder.info.landmarks, options)


def solve_log(
    log: CampaignLog, landmark_names: Iterable[str], options: MapOptions
) -> tuple[Solution, Any, dict[str, Any]]:
    """:func:`solve_stage` on a log in memory (``cpsgraph compare`` solves its simulated campaigns here)."""
    from cpsgraph.estimation.adjusted import solve_adjusted
    from cpsgraph.estimation.quality import DEFAULT_ALPHA, log_alpha

    landmarks = set(landmark_names) & set(log.shot_target)
    dropped = 0
    if landmarks and not options.landmarks:
        plain = without_targets(log, landmarks)
        dropped = log.n_shots - plain.n_shots
        log = plain
    alpha = log_alpha(log) or DEFAULT_ALPHA
    # as ``cpsgraph solve`` (without a budget: the plain QC); the solution carries the budget, so the
    # report's budget section and the consider sigmas are the same as solve's on the same log
    solution = solve_adjusted(log, options.method, "fast", alpha=alpha)
    figures = {
        "landmark_shots_used": 0 if dropped else sum(t in landmarks for t in log.shot_target),
        "landmark_shots_dropped": dropped,
    }
    if solution.budget is not None:
        figures["error_budget"] = solution.budget.summary(solution)
        figures["consider_covariance"] = solution.budget.consider
    return solution, solution.adjustment, figures


def read_icp_calibration(folder: CampaignFolder) -> Any:
    """The campaign's ``icp.yaml`` (``--refine icp`` needs it: the ICP factors' calibrated noise)."""
    from cpsgraph.config import read_yaml, validate_config
    from cpsgraph.registration.calibration_file import ICP_FILE, IcpCalibrationFile

    path = folder.root / ICP_FILE
    if not path.is_file():
        raise ConfigError(
            f"{path}: not found: --refine icp needs the ICP settings and their calibrated noise model "
            "(docs/campaign.md)"
        )
    return validate_config(read_yaml(path), IcpCalibrationFile, str(path))


def refine_stage(folder: CampaignFolder, solution: Solution, options: MapOptions) -> tuple[Solution, dict[str, Any]]:
    """ICP between consecutive scans from the CPS poses; each accepted registration becomes a robust
    between-factor with the calibrated noise (``icp.yaml``); the log is solved again with them.

    Scans are read two at a time (the previous one is kept, in the body frame)."""
    settings = read_icp_calibration(folder)
    T_body_scanner = folder.rig.T_body_scanner

    T_local_project = project_to_local(folder)

    def body(stop: str) -> FloatArray:
        if T_local_project is None:
            points_scanner = read_scan(folder.scan_files[stop], folder.rig).points_scanner_xyz
        else:
            T_file = np.linalg.solve(solution.pose(stop).matrix() @ T_body_scanner, T_local_project)
            points_scanner = read_scan(folder.scan_files[stop], folder.rig, T_file, "project").points_scanner_xyz
        return scan_to_world(points_scanner, np.eye(4), T_body_scanner)

    scans_body = ((stop, body(stop)) for stop in folder.scan_stations)
    refined, figures, _ = refine_with_icp(
        solution, scans_body, settings.icp, settings.calibration(), options.method, settings.noise.note
    )
    return refined, figures


def refine_with_icp(
    solution: Solution,
    scans_body: Iterable[tuple[str, FloatArray]],
    icp: Any,
    calibration: Any,
    method: str,
    note: str = "",
) -> tuple[Solution, dict[str, Any], list[Any]]:
    """:func:`refine_stage` on scans given as ``(stop, points in the body frame)`` in scan order (an
    iterable: only two are held at a time).  ``calibration=None`` (ICP that could not be calibrated)
    registers but adds no factor.  Returns the re-solved solution, the ``icp`` figures and the
    registrations (entry i: scan i+1 registered onto scan i)."""
    from cpsgraph.estimation.build import ExtraFactor
    from cpsgraph.registration.icp import register
    from cpsgraph.registration.noise_model import icp_between_factor

    extra: list[ExtraFactor] = []
    counts = {"registrations": 0, "accepted": 0, "rejected": 0, "not_converged": 0}
    registrations = []
    stops: list[str] = []
    previous = None
    for stop, body in scans_body:
        stops.append(stop)
        if previous is not None:
            before, cloud_before = previous
            T_initial = np.linalg.inv(solution.pose(before).matrix()) @ solution.pose(stop).matrix()
            registration = register(body, cloud_before, T_initial, icp)
            registrations.append(registration)
            counts["registrations"] += 1
            counts["accepted"] += int(registration.accepted)
            counts["rejected"] += int(not registration.accepted)
            counts["not_converged"] += int(not registration.converged)
            if registration.accepted and calibration is not None:
                extra.append(
                    ExtraFactor(
                        (before, stop),
                        lambda keys, r=registration: icp_between_factor(keys[0], keys[1], r, calibration),
                        "icp",
                    )
                )
        previous = (stop, body)
    refined = solve(solution.log, method=method, model="reference", extra_factors=extra)  # type: ignore[arg-type]
    moved = [float(np.linalg.norm(refined.position(s) - solution.position(s))) for s in stops]
    figures = {
        "icp": {
            **counts,
            "noise_mode": calibration.mode if calibration is not None else "none",
            "note": note,
            "max_scan_pose_change_m": max(moved) if moved else 0.0,
        }
    }
    return refined, figures, registrations


@dataclass
class PlacedScans:
    """What the scans-to-world stage keeps: the voxel map (tiled, on disk), strided clouds for the
    recording, figures; then (:func:`write_map_stage`) the map's strided points and size."""

    streamed: StreamResult
    recording_clouds: list[tuple[int, FloatArray]]
    n_raw_points: int
    accuracy: dict[str, float] = field(default_factory=dict)
    stage_seconds: dict[str, float] = field(default_factory=dict)  # of the streaming (read, voxelise, laz...)
    n_beyond_max_range: int = 0  # scan points beyond the rig's max_range_m, dropped on reading
    T_stored_scanner: dict[str, FloatArray] = field(default_factory=dict)  # the poses the scan files store
    recording_map_points: FloatArray | None = None  # the voxel map strided for the recording
    n_map_points: int = 0

    @property
    def voxel_map(self) -> VoxelMap:
        """The whole voxel map in memory (small maps, tests)."""
        return self.streamed.voxel_map


def _stride(points: FloatArray, max_points: int) -> FloatArray:
    if len(points) <= max_points:
        return points
    return points[:: int(np.ceil(len(points) / max_points))]


def project_to_local(folder: CampaignFolder) -> FloatArray | None:
    """``T_local_project`` of a campaign whose scans are in a project frame (``scans_frame: project``;
    identity without ``project_to_local``), else None (scans in their scanner frames)."""
    if folder.info.scans_frame != "project":
        return None
    transform = folder.info.project_to_local
    return np.eye(4) if transform is None else transform.matrix()


VOXEL_TILES_DIR = ".voxel-tiles"  # the voxel map's tiles on disk, inside the (scratch) output folder


def place_scans(
    folder: CampaignFolder,
    solution: Solution,
    options: MapOptions,
    truth: Truth | None,
    scan_steps: dict[str, int],
    out_dir: Path,
    advance: Any = None,
) -> PlacedScans:
    """:func:`cpsgraph.mapping.stream.stream_campaign_map` with the solved poses into ``out_dir/map.laz``
    and ``map.e57``, the voxel map's tiles spilled under ``out_dir``; on the way, each scan strided for
    the recording and, with truth, the raw-point accuracy (solved and true poses) in a worker thread of
    its own (the distances to the mesh were 13 of the indoor run's 27 s in the main thread)."""
    T_body_scanner = folder.rig.T_body_scanner
    accuracy = MapAccuracy(truth) if truth is not None and truth.scene_mesh is not None else None
    recording: list[tuple[int, FloatArray]] = []
    beyond = [0]
    stored: dict[str, FloatArray] = {}

    def on_scan(stop: str, scan: Scan, points_world: FloatArray) -> None:
        beyond[0] += scan.n_beyond_max_range
        if scan.T_stored_scanner is not None:
            stored[stop] = scan.T_stored_scanner
        recording.append((scan_steps[stop], _stride(points_world, options.recording_max_points_per_scan)))
        if advance is not None:
            advance()

    def evaluate(item: Any) -> None:
        _, stop, scan, points_world, _ = item
        T_true = truth.T_world_station[stop]  # type: ignore[union-attr]
        accuracy.add(points_world, scan_to_world(scan.points_scanner_xyz, T_true, T_body_scanner))  # type: ignore[union-attr]

    poses = {stop: solution.pose(stop) for stop in folder.scan_stations}
    streamed = stream_campaign_map(
        list(folder.scan_files.items()),
        poses,
        folder.rig,
        options.voxel_m,
        out_dir / "map.laz",
        out_dir / "map.e57",
        on_scan,
        crs_wkt=folder.grid.wkt if folder.grid is not None else "",
        horizontal_scale=folder.grid.scale_factor if folder.grid is not None else 1.0,
        T_local_project=project_to_local(folder),
        spill_dir=out_dir / VOXEL_TILES_DIR,
        evaluate=evaluate if accuracy is not None else None,
    )
    figures = accuracy.figures() if accuracy is not None else {}
    return PlacedScans(streamed, recording, streamed.n_points, figures, streamed.stage_seconds, beyond[0], stored)


def write_map_stage(
    out_dir: Path, placed: PlacedScans, truth: Truth | None, options: MapOptions, executor: Any = None
) -> None:
    """``map.ply`` from the tiled voxel map, tile group by tile group (``executor``: who merges the
    tiles, e.g. Ray); on the way the recording's strided map and, with a scene mesh, the voxel map's
    accuracy (streamed statistics: p95 within 3.4e-4 of its value).  The tiles are removed after."""
    from cpsgraph.mapping.accuracy import StreamingDistanceStats

    voxels = placed.streamed.voxels
    n_upper = max(voxels.n_spilled_voxels + voxels.n_voxels_in_memory, 1)  # >= the map's voxels
    stride = max(1, int(np.ceil(n_upper / options.recording_max_map_points)))
    strided: list[FloatArray] = []
    seen = [0]
    stats = StreamingDistanceStats() if truth is not None and truth.scene_mesh is not None else None

    def on_part(part: VoxelMap) -> None:
        strided.append(part.points_xyz[(-seen[0]) % stride :: stride])
        seen[0] += len(part)
        if stats is not None:
            stats.add(truth.distance_to_surface(part.points_xyz))  # type: ignore[union-attr]

    try:
        placed.n_map_points = write_voxel_map(voxels, out_dir / "map.ply", on_part, executor)
    finally:
        voxels.remove_spill()
    placed.recording_map_points = np.vstack(strided) if strided else np.empty((0, 3))
    if stats is not None:
        voxel = stats.stats()
        placed.accuracy.update({"map_voxel_accuracy_rms_m": voxel["rms_m"], "map_voxel_accuracy_p95_m": voxel["p95_m"]})


def registration_figures(folder: CampaignFolder, solution: Solution, placed: PlacedScans) -> dict[str, Any]:
    """``scanner_registration``: the setup poses a project E57 stores against the solved scanner poses
    (:mod:`cpsgraph.mapping.registration_check`); empty when no scan file stores a pose other than the
    identity (a one-scan file written in its own frame stores the identity: nothing to check)."""
    from cpsgraph.mapping.registration_check import registration_check

    stored = {stop: T for stop, T in placed.T_stored_scanner.items() if not np.allclose(T, np.eye(4))}
    if not stored:
        return {}
    T_body_scanner = folder.rig.T_body_scanner
    solved = {stop: solution.pose(stop).matrix() @ T_body_scanner for stop in stored}
    transform = folder.info.project_to_local
    return {
        "scanner_registration": registration_check(stored, solved, None if transform is None else transform.matrix())
    }


def write_recording_stage(
    path: Path,
    folder: CampaignFolder,
    solution: Solution,
    truth: Truth | None,
    placed: PlacedScans,
    options: MapOptions,
) -> None:
    """recording.rrd: scene (truth only), stops with 3-sigma ellipsoids, shots, scans, map."""
    from cpsgraph.io.recording import write_recording

    first, _, shot_steps = cps_steps(solution.log)
    stops = [
        {
            "name": f"parent/{name}",
            "step": first[name],
            "T_world_body": solution.pose(name).matrix(),
            "covariance_xyz": solution.covariance(name)[0:3, 0:3],
        }
        for name in solution.stations
    ]
    for name in solution.points:
        T = np.eye(4)
        T[:3, 3] = solution.position(name)
        stops.append(
            {"name": name, "step": first[name], "T_world_body": T, "covariance_xyz": solution.covariance(name)}
        )
    positions = {name: solution.position(name) for name in solution.stations + solution.points}
    shots = [
        (step, positions[s], positions[t])
        for step, s, t in zip(shot_steps, solution.log.shot_station, solution.log.shot_target, strict=True)
    ]
    mesh = truth.scene_mesh if truth is not None else None
    write_recording(
        path,
        mesh,
        stops,
        shots,
        placed.recording_clouds,
        placed.recording_map_points,
        crs=folder.grid.crs if folder.grid is not None else "",
    )


def campaign_figures(folder: CampaignFolder, solution: Solution) -> dict[str, Any]:
    """What the log and the solve say on their own (no truth)."""
    log = solution.log
    last = solution.stations[-1]
    landmarks = set(folder.info.landmarks)
    return {
        "n_scans": len(folder.scan_files),
        "n_stops": len(solution.stations),
        "n_child_stops": sum(1 for p in solution.points if p not in landmarks),
        "n_shots": log.n_shots,
        "shot_range_min_m": float(log.shots_rae[:, 0].min()),
        "shot_range_mean_m": float(log.shots_rae[:, 0].mean()),
        "last_stop": last,
        "last_position_m": solution.position(last).tolist(),
        "last_sigma_xy_m": solution.sigma_xy_m(last),
    }


STEP_STAMPS_NOTE = "timestamps are CPS step numbers, not seconds: the log holds no times (docs/campaign.md, CPS steps)"
SECONDS_NOTE = "timestamps in seconds from the campaign's start (stop_times.csv)"


def tum_stamps(
    stops: list[str], first_step: Mapping[str, int], stop_times_s: Mapping[str, float] | None
) -> tuple[list[float], str]:
    """The TUM timestamps of ``stops`` and the header note saying what they are: seconds when the times
    are known, else each stop's first CPS step (evo then reads steps as seconds: 14 km/h for 0.5 m/s)."""
    if stop_times_s is None:
        return [float(first_step[s]) for s in stops], STEP_STAMPS_NOTE
    missing = [s for s in stops if s not in stop_times_s]
    if missing:
        raise MappingError(f"no time for scanned stop(s) {', '.join(missing[:5])}")
    return [float(stop_times_s[s]) for s in stops], SECONDS_NOTE


STOP_TIMES_FILE = "stop_times.csv"  # optional, in a campaign folder's root: station,time_s
STOP_TIMES_COLUMNS = ("station", "time_s")


def write_stop_times(path: Path, times_s: Mapping[str, float]) -> None:
    """``stop_times.csv``: when each stop happened, s from the campaign's start (TUM timestamps)."""
    from cpsgraph.io.atomic import atomic_write_text

    rows = [",".join(STOP_TIMES_COLUMNS), *(f"{name},{t:.6f}" for name, t in times_s.items())]
    atomic_write_text(path, "\n".join(rows) + "\n")


def read_stop_times(path: Path) -> dict[str, float] | None:
    """A campaign's ``stop_times.csv`` (None when absent); a bad row is one line naming it."""
    import csv

    if not path.is_file():
        return None
    times: dict[str, float] = {}
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in STOP_TIMES_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise MappingError(f"{path}: missing column(s) {', '.join(missing)} (expected station,time_s)")
            for row_number, row in enumerate(reader, start=2):
                try:
                    t_s = float(row["time_s"])
                except (TypeError, ValueError):
                    raise MappingError(f"{path}: row {row_number}: time_s is not a number: {row['time_s']!r}") from None
                if not np.isfinite(t_s):
                    raise MappingError(f"{path}: row {row_number}: time_s is not finite")
                times[row["station"]] = t_s
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise MappingError(f"{path}: cannot read ({exc})") from None
    return times


def note_in_tum_header(path: Path, note: str) -> None:
    """Add ``# note`` under a TUM file's header line (evo, like :func:`cpsgraph.mapping.read_tum`,
    skips ``#`` lines).  Rewritten through the atomic writer: ``write_tum`` writes one fixed header."""
    from cpsgraph.io.atomic import atomic_path

    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    with atomic_path(path) as tmp:
        tmp.write_text("".join([*lines[:1], f"# {note}\n", *lines[1:]]), encoding="utf-8")


# ----------------------------------------------------------------------------- the command


def map_into(
    folder: CampaignFolder,
    out_dir: Path,
    options: MapOptions,
    progress: bool | None = None,
    stop_times_s: Mapping[str, float] | None = None,
    tile_executor: Any = None,
    shown_root: Path | None = None,
) -> dict[str, Any]:
    """Run every stage on a read campaign and write the outputs into ``out_dir`` (an existing folder).

    ``shown_root``: the campaign folder's path as the report and summary.json name it (``cpsgraph
    run`` writes the folder in a scratch directory renamed into place: it names the final one).

    ``stop_times_s``: when each stop happened (s; default: the folder's ``stop_times.csv``, which
    ``cpsgraph run`` writes from the simulated schedule, :func:`cpsgraph.studies.schedule.stop_times_s`)
    for the TUM timestamps; without any (a real log holds no times) they are CPS steps, and each TUM
    file's header says so.  ``tile_executor(fn, jobs) -> results``: who merges the voxel map's tiles
    (``cpsgraph map --executor ray``; default here; the same map either way).
    Returns the summary (also written as ``summary.json``)."""
    start = time.perf_counter()
    timings: dict[str, float] = {}
    if stop_times_s is None:
        stop_times_s = read_stop_times(folder.root / STOP_TIMES_FILE)

    def lap(stage: str, t0: float) -> float:
        now = time.perf_counter()
        timings[stage] = now - t0
        return now

    out_dir = Path(out_dir)
    name = folder.name
    with progress_bar(progress) as bar:
        task = bar.add_task(f"{name}: solve", total=len(folder.scan_files) + 2)
        t = time.perf_counter()
        truth = read_truth(folder.truth_dir) if folder.truth_dir is not None else None
        solution, adjustment, landmark_figures = solve_stage(folder, options)
        consider = landmark_figures.pop("consider_covariance", None)  # the error budget's (not JSON)
        write_observations(adjustment, out_dir / "observations.csv")
        write_report(
            solution,
            adjustment,
            out_dir / "report.html",
            str((shown_root or folder.root) / "log"),
            {"method": options.method, "landmarks": options.landmarks, "refine": options.refine},
        )
        landmark_figures["adjustment"] = adjustment.summary()
        t = lap("solve_s", t)
        if options.refine == "icp":
            check_stop()
            bar.update(task, description=f"{name}: ICP refinement")
            solution, icp_figures = refine_stage(folder, solution, options)
            landmark_figures.update(icp_figures)
            t = lap("icp_refine_s", t)
        first, last, _ = cps_steps(solution.log)
        stations = solution.stations
        scan_stations = folder.scan_stations
        missing = [s for s in scan_stations if s not in set(stations)]
        if missing:
            raise MappingError(f"{folder.root}: scan(s) of stop(s) the solve does not hold: {', '.join(missing[:5])}")

        check_stop()
        bar.update(task, description=f"{name}: scans to world")
        placed = place_scans(folder, solution, options, truth, last, out_dir, advance=lambda: bar.advance(task))
        t = lap("scans_to_world_s", t)

        check_stop()
        bar.update(task, description=f"{name}: outputs")
        write_map_stage(out_dir, placed, truth, options, tile_executor)
        stamps, stamp_note = tum_stamps(scan_stations, first, stop_times_s)
        write_tum(out_dir / "trajectory_estimate.tum", stamps, [solution.pose(s) for s in scan_stations])
        note_in_tum_header(out_dir / "trajectory_estimate.tum", stamp_note)
        summary: dict[str, Any] = {
            "name": name,
            "campaign": str(shown_root or folder.root),
            "method": options.method,
            "landmarks": options.landmarks,
            "refine": options.refine,
            **landmark_figures,
            **campaign_figures(folder, solution),
            "n_raw_points": placed.n_raw_points,
            "points_beyond_max_range": placed.n_beyond_max_range,
            **registration_figures(folder, solution, placed),
            "n_map_points": placed.n_map_points,
            "map_voxel_m": options.voxel_m,
        }
        if folder.grid is not None:  # campaign.yaml crs: every coordinate is the CRS's (campaign/crs.py)
            summary["crs"] = folder.grid.summary()
        if truth is not None:
            write_tum(out_dir / "trajectory_truth.tum", stamps, [truth.T_world_station[s] for s in scan_stations])
            note_in_tum_header(out_dir / "trajectory_truth.tum", stamp_note)
            summary.update(positioning_metrics(solution, stations, scan_stations, truth))
            summary.update(placed.accuracy)
            growth = error_growth_table(solution, stations, truth)
            if consider is not None:
                growth["consider_sigma_m"] = np.array([np.sqrt(np.trace(consider[s][0:3, 0:3])) for s in stations])
            plot_error_growth(
                out_dir / "error_growth.png",
                growth,
                f"{name}: CPS position error ({options.method})",
            )
        t = lap("outputs_s", t)
        bar.advance(task)

        check_stop()
        bar.update(task, description=f"{name}: recording")
        write_recording_stage(out_dir / "recording.rrd", folder, solution, truth, placed, options)
        lap("recording_s", t)
        bar.advance(task)
    check_stop()
    summary["timings"] = {**timings, "scans_to_world_stages_s": placed.stage_seconds}
    summary["runtime_s"] = time.perf_counter() - start
    atomic_write_json(out_dir / "summary.json", summary)
    logger.info("%s: mapped %d scans into %s (%.1f s)", name, len(scan_stations), out_dir, summary["runtime_s"])
    return summary


def map_campaign(
    campaign_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    method: str | None = None,
    landmarks: bool | None = None,
    refine: str | None = None,
    progress: bool | None = None,
    overwrite: bool = False,
    tile_executor: Any = None,
    copc: bool = False,
) -> dict[str, Any]:
    """``cpsgraph map CAMPAIGN --out DIR``: read, validate, map; DIR is written whole or not at all
    (refused when not empty unless ``overwrite``; never the campaign folder or inside it).  ``copc``:
    also ``map.copc.laz``, map.laz's points in an octree (:mod:`cpsgraph.io.copc`)."""
    campaign_dir, out_dir = Path(campaign_dir), Path(out_dir)
    campaign_abs, out_abs = campaign_dir.resolve(), out_dir.resolve()
    if out_abs == campaign_abs or campaign_abs in out_abs.parents or out_abs in campaign_abs.parents:
        raise CpsError(f"--out {out_dir}: must be outside the campaign folder {campaign_dir} (and not hold it)")
    prepare_output(out_dir, overwrite, inputs=[campaign_dir])
    folder = read_campaign(campaign_dir)
    options = map_options(folder, method, landmarks, refine)
    with atomic_output_dir(out_dir, overwrite, inputs=[campaign_dir]) as scratch, named_as_output(scratch, out_dir):
        summary = map_into(folder, scratch, options, progress, tile_executor=tile_executor)
        if copc:
            from cpsgraph.io.copc import COPC_FILE, write_copc

            write_copc(scratch / "map.laz", scratch / COPC_FILE)
        check_stop()  # the last moment a swallowed signal can keep the output from appearing
        return summary


_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}


@contextlib.contextmanager
def named_as_output(scratch: Path, out_dir: Path) -> Iterator[None]:
    """An error raised while writing into ``scratch`` names the output the user gave, never the scratch
    folder (which is removed on the way out); a full disk met by a writer that names no file (numpy,
    the csv module) is one line naming ``out_dir``."""
    try:
        yield
    except CpsError as exc:
        message = str(exc)
        if str(scratch) not in message:
            raise
        raise type(exc)(message.replace(str(scratch), str(out_dir))) from None
    except OSError as exc:
        if exc.errno not in _WRITE_ERRNOS:
            raise
        where = str(exc.filename).replace(str(scratch), str(out_dir)) if exc.filename else str(out_dir)
        raise OutputError(f"{where}: cannot write ({exc.strerror})") from None
