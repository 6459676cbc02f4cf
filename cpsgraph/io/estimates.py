"""The outputs of a solve: estimates.csv (solved stops and points with world-frame sigmas),
trajectory.tum (evo) and summary.json, written as one folder through the atomic writer."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import atomic_output_dir, atomic_write_columns, atomic_write_json, atomic_write_rows

if TYPE_CHECKING:
    from cpsgraph.estimation.quality import Adjustment
    from cpsgraph.estimation.relative_precision import RelativePrecisions
    from cpsgraph.estimation.solve import Solution
    from cpsgraph.estimation.variance_components import VarianceComponents
    from cpsgraph.io.report_worker import FigureWorker

RELATIVE_PRECISION_FILE = "relative_precision.csv"
# Pairs listed in summary.json's "relative_precision" block; every pair is in relative_precision.csv
# (a 20 000-stop chain has 40 000 standard pairs: 10 MB of JSON listed whole).
MAX_SUMMARY_PAIRS = 1000

ESTIMATE_COLUMNS = [
    "name",
    "kind",
    "x_m",
    "y_m",
    "z_m",
    "yaw_rad",
    "sigma_x_m",
    "sigma_y_m",
    "sigma_z_m",
    "sigma_yaw_rad",
    "roll_rad",
    "pitch_rad",
]

# With an error budget in log.yaml: the consider sigmas (white marginal + the budget's systematic part)
# beside the white ones (:mod:`cpsgraph.estimation.budget`); without one these columns are absent.
CONSIDER_COLUMNS = ["sigma_x_consider_m", "sigma_y_consider_m", "sigma_z_consider_m", "sigma_yaw_consider_rad"]


def _consider_sigmas(solution: Solution, name: str) -> list[object]:
    budget = getattr(solution, "budget", None)
    if budget is None:
        return []
    C = budget.consider.get(name, solution.covariance(name))
    sig = np.sqrt(np.clip(np.diag(C), 0.0, None))
    return [*map(float, sig)] + ([""] if len(sig) == 3 else [])


def estimate_rows(solution: Solution) -> list[list[object]]:
    rows: list[list[object]] = []
    for name in solution.stations:
        p = solution.position(name)
        C = solution.covariance(name)
        sig = np.sqrt(np.clip(np.diag(C), 0.0, None))
        ypr = solution.pose(name).rotation().ypr()
        rows.append(
            [name, "station", *map(float, p), solution.yaw(name), *map(float, sig), ypr[2], ypr[1]]
            + _consider_sigmas(solution, name)
        )
    for name in solution.points:
        p = solution.position(name)
        sig = np.sqrt(np.clip(np.diag(solution.covariance(name)), 0.0, None))
        rows.append(
            [name, "point", *map(float, p), "", *map(float, sig), "", "", ""] + _consider_sigmas(solution, name)
        )
    return rows


def _sigmas(covariances: list[FloatArray], width: int) -> FloatArray:
    """(n, width) square roots of the covariances' diagonals, negatives clipped to 0 (as per row)."""
    if not covariances:
        return np.zeros((0, width))
    return np.sqrt(np.clip(np.array([np.diag(C) for C in covariances]).reshape(-1, width), 0.0, None))


def estimate_columns(solution: Solution) -> list[object]:
    """:func:`estimate_rows` column by column (the same cells: the stops' rows, then the points'):
    the sigmas one array each, the rest one list each (a stop's yaw, roll and pitch, a point's blank)."""
    stations, points = solution.stations, solution.points
    blank = [""] * len(points)
    xyz = np.array([solution.position(n) for n in stations + points], dtype=float).reshape(-1, 3)
    ypr = [solution.pose(n).rotation().ypr() for n in stations]
    station_sigmas = _sigmas([solution.covariance(n) for n in stations], 4)
    point_sigmas = _sigmas([solution.covariance(n) for n in points], 3)
    sigmas = np.vstack([station_sigmas[:, :3], point_sigmas])
    columns: list[object] = [
        stations + points,
        ["station"] * len(stations) + ["point"] * len(points),
        *xyz.T,
        [solution.yaw(n) for n in stations] + blank,
        *sigmas[:, :3].T,
        [*station_sigmas[:, 3].tolist(), *blank],
        [float(v[2]) for v in ypr] + blank,
        [float(v[1]) for v in ypr] + blank,
    ]
    if getattr(solution, "budget", None) is not None:
        consider = [_consider_sigmas(solution, n) for n in stations + points]
        columns += [[row[j] for row in consider] for j in range(len(CONSIDER_COLUMNS))]
    return columns


def write_estimates(solution: Solution, path: str | os.PathLike[str]) -> None:
    """estimates.csv; a NaN or infinite estimate or sigma is refused (naming its row and column).
    Written column by column (:func:`estimate_columns`; 1.7 s of a 20 000-cycle solve row by row)."""
    columns = ESTIMATE_COLUMNS + (CONSIDER_COLUMNS if getattr(solution, "budget", None) is not None else [])
    atomic_write_columns(path, columns, estimate_columns(solution))


def solution_summary(
    solution: Solution, log_name: str, model: str, truth_positions: dict[str, FloatArray] | None = None
) -> dict:
    """summary.json's content: sizes, the last stop, its sigma and (given the truth) its error."""
    last = (solution.stations or solution.points)[-1]  # a log of ties alone (levelling): its last point
    summary = {
        "log": log_name,
        "method": solution.method,
        "model": model,
        "n_shots": solution.log.n_shots,
        "n_stations": len(solution.stations),
        "n_points": len(solution.points),
        "last_station": last,
        "last_position_m": solution.position(last).tolist(),
        "last_sigma_xy_m": solution.sigma_xy_m(last),
        "solve_s": solution.runtime_s,
    }
    if truth_positions is not None and last in truth_positions:
        summary["last_position_error_m"] = float(np.linalg.norm(solution.position(last) - truth_positions[last]))
    return summary


def add_deliverables(summary: dict, components: VarianceComponents | None, relative: RelativePrecisions | None) -> dict:
    """summary.json's ``"variance_components"`` and ``"relative_precision"`` blocks (None: not computed)."""
    summary["variance_components"] = components.summary() if components is not None else None
    if relative is not None:
        block = relative.summary(MAX_SUMMARY_PAIRS)
        block["file"] = RELATIVE_PRECISION_FILE
        summary["relative_precision"] = block
    else:
        summary["relative_precision"] = None
    return summary


def write_solution(
    out_dir: str | os.PathLike[str],
    solution: Solution,
    summary: dict,
    adjustment: Adjustment | None = None,
    report_settings: dict[str, object] | None = None,
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike[str]] = (),
    components: VarianceComponents | None = None,
    relative: RelativePrecisions | None = None,
    figures: FigureWorker | None = None,
) -> Path:
    """One folder, renamed into place only when every file is written: estimates.csv, trajectory.tum
    (the parent's stops, t = stop index) and summary.json; with the quality-control ``adjustment`` also
    observations.csv and report.html; with ``relative`` precisions relative_precision.csv (every pair).
    ``figures``: a worker process (:mod:`cpsgraph.io.report_worker`) that draws the report's figures
    while the other files are written (closed here, whatever happens)."""
    try:
        return _write_solution(
            out_dir, solution, summary, adjustment, report_settings, overwrite, inputs, components, relative, figures
        )
    finally:
        if figures is not None:
            figures.close()


def _write_solution(
    out_dir: str | os.PathLike[str],
    solution: Solution,
    summary: dict,
    adjustment: Adjustment | None,
    report_settings: dict[str, object] | None,
    overwrite: bool,
    inputs: Iterable[str | os.PathLike[str]],
    components: VarianceComponents | None,
    relative: RelativePrecisions | None,
    figures: FigureWorker | None,
) -> Path:
    from cpsgraph.io.formats import write_tum  # scipy's rotations (0.1 s to import): paid while the figures draw
    from cpsgraph.io.report import figures_of, write_observations, write_report

    with atomic_output_dir(out_dir, overwrite=overwrite, inputs=inputs) as scratch:
        drawn = None
        if adjustment is not None and figures is not None:
            if not figures.submitted:  # the command may have handed them over earlier
                figures.submit(figures_of(solution, adjustment))  # drawn there while the files below are written
            drawn = figures.result
        write_estimates(solution, scratch / "estimates.csv")
        if adjustment is not None:
            write_observations(adjustment, scratch / "observations.csv")
        if relative is not None:
            from cpsgraph.estimation.relative_precision import PAIR_COLUMNS

            atomic_write_rows(scratch / RELATIVE_PRECISION_FILE, PAIR_COLUMNS, relative.rows())
        poses = [solution.pose(s) for s in solution.stations]
        write_tum(scratch / "trajectory.tum", list(range(len(poses))), poses)
        atomic_write_json(scratch / "summary.json", summary)
        if adjustment is not None:
            write_report(
                solution,
                adjustment,
                scratch / "report.html",
                str(summary["log"]),
                report_settings or {},
                components=components,
                relative=relative,
                figures=drawn,
            )
    return Path(out_dir)
