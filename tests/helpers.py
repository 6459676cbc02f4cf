"""Small scenario builders shared by the tests (reduced configurations)."""

from __future__ import annotations

import copy
import csv
from pathlib import Path

import numpy as np

from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign


def scenario(
    n_stops: int = 11,
    step_m: float = 10.0,
    children: tuple[tuple[float, float], ...] = ((5.0, 10.0), (5.0, -10.0)),
    slope: tuple[float, float] = (0.05, 0.02),
    seed: int = 3,
    noise: bool = True,
    waypoints: list[tuple[float, float]] | None = None,
    **extra: object,
) -> ScenarioConfig:
    data = {
        "name": "test",
        "seed": seed,
        "noise": noise,
        "terrain": {
            "slope_x": slope[0],
            "slope_y": slope[1],
            "undulation_amplitude_m": 0.3,
            "undulation_wavelength_m": 60.0,
        },
        "route": {"waypoints_xy_m": waypoints or [(0.0, 0.0), (1000.0, 0.0)], "step_m": step_m, "n_stops": n_stops},
        "formation": {
            "children": [{"name": f"c{i + 1}", "forward_m": f, "left_m": left} for i, (f, left) in enumerate(children)]
        },
    }
    data.update(extra)
    return ScenarioConfig.model_validate(data)


def truth_geometry(campaign: SimulatedCampaign) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    return campaign.truth_geometry()


SIGMA_HDIST_M = 0.003  # horizontal distances added to simulated logs: an EDM's 3 mm class


def with_hdist(campaign: SimulatedCampaign, seed: int = 3):  # noqa: ANN201 (a CampaignLog)
    """The campaign's log with every shot's horizontal distance, from the simulation's truth plus
    noise of SIGMA_HDIST_M (an observation independent of the range the log already has)."""
    log = copy.deepcopy(campaign.log)
    rng = np.random.default_rng(seed)
    true = [
        float(np.hypot(*(campaign.p_world_point[t] - campaign.T_world_station[s].translation())[:2]))
        for s, t in zip(log.shot_station, log.shot_target, strict=True)
    ]
    hdist = np.asarray(true) + rng.normal(size=log.n_shots) * SIGMA_HDIST_M
    log.shot_parts = {**log.shot_parts, "hdistance": np.column_stack([hdist, np.full(log.n_shots, SIGMA_HDIST_M)])}
    return log


def small_plan_config(
    name: str = "small", front_points: int = 4, select_by: str | None = None, like_experiment: bool = True
) -> dict:
    """PLAN.yaml of the planner tests: a reduced candidate set (the default greedy order goes to 60
    stations) on the small scenes; ``like_experiment``: the indoor experiment's robots (instruments,
    error sources: their budget enters the prediction)."""
    from pathlib import Path

    objective: dict[str, object] = {
        "max_leg_m": 12.0,
        "narrow_clearance_m": 2.0,
        "min_child_range_m": 6.0,
        "max_stations": 6,
        "front_points": front_points,
    }
    if select_by is not None:
        objective["select_by"] = select_by
    config: dict[str, object] = {
        "name": name,
        "start": {"xy_m": [0.0, 0.0]},
        "scanner": {"decimation": 4},
        "objective": objective,
    }
    if like_experiment:
        config["like_experiment"] = str(Path(__file__).resolve().parents[1] / "experiments" / "indoor_hall.yaml")
    return config


def run_cli(*args: str) -> int:
    """``cpsgraph ARGS`` in-process (what the console script calls); its exit code."""
    import sys

    from cpsgraph.cli import main

    argv = sys.argv
    sys.argv = ["cpsgraph", *args]
    try:
        main()
        return 0
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv


# Every systematic error source of cpsgraph/sim/error_sources.py on (test_budget.py, test_planner_consider.py).
ALL_SOURCES_ON = {
    "edm": {"additive_constant_sigma_m": 0.002, "cyclic_amplitude_m": 0.002, "cyclic_period_m": 10.0},
    "prism": {
        "tilt_effects": True,
        "aim_sigma_deg": 2.0,
        "eccentricity_sigma_m": 0.001,
        "constant_error_sigma_m": 0.001,
    },
    "pointing": {"sigma_at_target_m": 0.001},
    "inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 30.0, "drift_arcsec_per_stop": 2.0},
}


def line_scenario(
    errors: dict,
    length_m: float,
    step_m: float,
    children: dict[str, tuple[float, float]],
    seed: int = 0,
    name: str = "scenario",
) -> ScenarioConfig:
    """A straight campaign along x (stops every ``step_m``) with children at (forward, left) of each stop."""
    return ScenarioConfig.model_validate(
        {
            "name": name,
            "seed": seed,
            "route": {"waypoints_xy_m": [[0.0, 0.0], [length_m, 0.0]], "step_m": step_m},
            "formation": {
                "children": [{"name": c, "forward_m": f, "left_m": left} for c, (f, left) in children.items()]
            },
            "errors": errors,
        }
    )


def last_stop_error_m(campaign: SimulatedCampaign, solution) -> np.ndarray:  # noqa: ANN001 (a Solution)
    """(3,) solved minus true position of the campaign's last parent stop."""
    last = campaign.parent_stops[-1]
    return solution.position(last) - campaign.T_world_station[last].translation()


def shift_csv(path: Path, shift_m: np.ndarray) -> None:
    """Add ``shift_m`` to the x_m, y_m, z_m cells of a log CSV, if it exists (a campaign moved into a
    CRS's coordinates; floats as repr: exact where the sum is)."""
    if not path.is_file():
        return
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        fields, rows = list(reader.fieldnames or []), list(reader)
    for row in rows:
        for axis, column in enumerate(("x_m", "y_m", "z_m")):
            if row.get(column):
                row[column] = repr(float(row[column]) + float(shift_m[axis]))
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fields)
        writer.writeheader()
        writer.writerows(rows)
