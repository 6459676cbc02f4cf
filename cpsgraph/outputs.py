"""Writers for solution and truth tables (estimates.csv, truth.csv), atomic."""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path

import numpy as np

from cpsgraph.graph.solve import Solution
from cpsgraph.simulate import SimulatedCampaign

ESTIMATE_COLUMNS = ["name", "kind", "x_m", "y_m", "z_m", "yaw_rad", "sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_yaw_rad", "roll_rad", "pitch_rad"]
TRUTH_COLUMNS = ["name", "kind", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"]


def atomic_write_rows(path: Path, header: list[str], rows: list[list[object]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as handle:
            writer = csv.writer(handle, lineterminator="\n")
            writer.writerow(header)
            writer.writerows(rows)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def estimate_rows(solution: Solution) -> list[list[object]]:
    rows: list[list[object]] = []
    for name in solution.stations:
        p = solution.position(name)
        C = solution.covariance(name)
        sig = np.sqrt(np.clip(np.diag(C), 0.0, None))
        T = solution.pose(name)
        ypr = T.rotation().ypr()
        rows.append([name, "station", *map(repr, map(float, p)), repr(solution.yaw(name)), *map(repr, map(float, sig)), repr(float(ypr[2])), repr(float(ypr[1]))])
    for name in solution.points:
        p = solution.position(name)
        sig = np.sqrt(np.clip(np.diag(solution.covariance(name)), 0.0, None))
        rows.append([name, "point", *map(repr, map(float, p)), "", *map(repr, map(float, sig)), "", "", ""])
    return rows


def write_estimates(solution: Solution, path: Path) -> None:
    atomic_write_rows(path, ESTIMATE_COLUMNS, estimate_rows(solution))


def truth_rows(campaign: SimulatedCampaign) -> list[list[object]]:
    rows: list[list[object]] = []
    for name in campaign.parent_stops:
        T = campaign.T_world_station[name]
        ypr = T.rotation().ypr()
        rows.append([name, "station", *map(repr, map(float, T.translation())), repr(float(ypr[2])), repr(float(ypr[1])), repr(float(ypr[0]))])
    for name, p in campaign.p_world_point.items():
        rows.append([name, "point", *map(repr, map(float, p)), "", "", ""])
    return rows


def read_truth(path: Path) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """truth.csv -> (positions by name, yaws by station)."""
    positions: dict[str, np.ndarray] = {}
    yaws: dict[str, float] = {}
    with Path(path).open(newline="") as handle:
        for row in csv.DictReader(handle):
            positions[row["name"]] = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
            if row["kind"] == "station":
                yaws[row["name"]] = float(row["yaw_rad"])
    return positions, yaws
