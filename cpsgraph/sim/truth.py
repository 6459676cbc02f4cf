"""truth.csv: the simulation's true stops and points (evaluation only; never read by the estimator)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from cpsgraph.errors import LogFormatError
from cpsgraph.sim.simulate import SimulatedCampaign

TRUTH_COLUMNS = ["name", "kind", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"]
TRUTH_TUM = "trajectory_truth.tum"  # beside truth.csv: the true parent stops, for evo (stamps: the schedule's s)


def truth_trajectory(campaign: SimulatedCampaign) -> tuple[list[str], list[np.ndarray]]:
    """(parent stops in order, their true ``T_world_body`` 4x4) for :data:`TRUTH_TUM`."""
    return list(campaign.parent_stops), [campaign.T_world_station[s].matrix() for s in campaign.parent_stops]


def truth_rows(campaign: SimulatedCampaign) -> list[list[object]]:
    rows: list[list[object]] = []
    for name in campaign.parent_stops:
        T = campaign.T_world_station[name]
        ypr = T.rotation().ypr()
        rows.append([name, "station", *map(float, T.translation()), float(ypr[2]), float(ypr[1]), float(ypr[0])])
    for name, p in campaign.p_world_point.items():
        rows.append([name, "point", *map(float, p), "", "", ""])
    return rows


def read_truth(path: Path) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """truth.csv -> (positions by name, yaws by station); a malformed file is one :class:`LogFormatError`."""
    positions: dict[str, np.ndarray] = {}
    yaws: dict[str, float] = {}
    row_number = 1
    try:
        with Path(path).open(newline="", encoding="utf-8-sig") as handle:
            for row_number, row in enumerate(csv.DictReader(handle), start=2):  # noqa: B007 (named on error)
                positions[row["name"]] = np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])])
                if row["kind"] == "station":
                    yaws[row["name"]] = float(row["yaw_rad"])
    except KeyError as exc:
        raise LogFormatError(f"{path}: missing column {exc.args[0]}") from None
    except (ValueError, TypeError, UnicodeDecodeError, csv.Error) as exc:
        raise LogFormatError(f"{path}: row {row_number}: {exc}") from None
    return positions, yaws
