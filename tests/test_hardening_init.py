"""Issue 16, initialisation: a stop or a point is placed from any sufficient subset of observations
(directions only, distances only, mixed), and what is missing is named when nothing suffices."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph import GraphError, LogFormatError, read_log, write_log
from cpsgraph.campaign.log import CampaignLog, ControlEntry
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.initialise import InitialGuess, initialise, station_runs
from cpsgraph.estimation.solve import Solution, solve_built
from cpsgraph.geometry import ARCSEC_TO_RAD
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

from helpers import scenario

CLI = [sys.executable, "-m", "cpsgraph.cli"]
SIGMA_RAE = np.array([0.003, 5.0 * ARCSEC_TO_RAD, 5.0 * ARCSEC_TO_RAD])
THREE_CHILDREN = ((5.0, 10.0), (5.0, -10.0), (8.0, 0.0))


def _blank(log: CampaignLog, shots: list[int], components: list[int]) -> CampaignLog:
    """The log with the given components (0 range, 1 azimuth, 2 elevation) of ``shots`` not measured."""
    rae = log.shots_rae.copy()
    rae[np.ix_(shots, components)] = np.nan
    return dataclasses.replace(log, shots_rae=rae)


def _truth_solution(log: CampaignLog, xyz: dict[str, np.ndarray], yaw: dict[str, float]) -> Solution:
    guess = InitialGuess({s: (xyz[s], yaw[s]) for s in log.station_tilt}, {p: xyz[p] for p in log.points})
    guess.update_order = station_runs(log)
    return solve_built(build_graph(log, guess=guess))


def _assert_same_optimum(log: CampaignLog, xyz: dict[str, np.ndarray], yaw: dict[str, float]) -> None:
    """The solve from initialise() reaches the optimum of the solve started at the true values."""
    ours, truth = solve_built(build_graph(log)), _truth_solution(log, xyz, yaw)
    for name in log.stations + log.points:
        assert np.abs(ours.position(name) - truth.position(name)).max() < 1e-6, name
        assert np.abs(ours.position(name) - xyz[name]).max() < 0.2, name  # and it is the right optimum


def _shot_index(log: CampaignLog, station: str, target: str) -> int:
    return next(
        i for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)) if (s, t) == (station, target)
    )


def _back_shots(campaign: SimulatedCampaign) -> list[int]:
    """Shots of each stop after the first to points located before it (the resection shots)."""
    log, seen, out = campaign.log, set(), []
    for run in station_runs(log):
        out += [i for i in run.shot_indices if log.shot_target[i] in seen]
        seen.update(log.shot_target[i] for i in run.shot_indices)
    return out


# --- simulated campaigns -------------------------------------------------------------------------


def test_one_direction_only_shot_is_placed_with_one_complete_shot() -> None:
    # The red team's case: one empty range_m cell made P0001 "not tied ... fewer than two located points".
    campaign = simulate(scenario(n_stops=6))
    log = _blank(campaign.log, [_shot_index(campaign.log, "P0001", "c2_0000")], [0])
    _assert_same_optimum(log, *campaign.truth_geometry())


def test_every_stop_resected_from_one_complete_shot_and_one_direction() -> None:
    campaign = simulate(scenario(n_stops=6))
    back = _back_shots(campaign)
    log = _blank(campaign.log, back[1::2], [0])  # the second back-shot of every stop: direction only
    assert np.isnan(log.shots_rae[:, 0]).sum() == 5
    _assert_same_optimum(log, *campaign.truth_geometry())
    isam2 = solve_built(build_graph(log), "isam2")
    batch = _truth_solution(log, *campaign.truth_geometry())
    assert max(np.abs(isam2.position(n) - batch.position(n)).max() for n in log.stations) < 5e-5


def test_stops_resected_from_directions_only() -> None:
    # Three children: every stop sees three located points by direction and zenith angle, no distance.
    campaign = simulate(scenario(n_stops=5, children=THREE_CHILDREN))
    log = _blank(campaign.log, _back_shots(campaign), [0])
    assert np.isnan(log.shots_rae[:, 0]).sum() == 12
    _assert_same_optimum(log, *campaign.truth_geometry())


def test_point_from_two_stops_directions_and_zenith_angles() -> None:
    # c2_0001 gets directions only, from P0001 and from P0002 (resected from c1_0001 and c3_0001): an
    # intersection, its height from the zenith angles.
    campaign = simulate(scenario(n_stops=4, children=THREE_CHILDREN))
    log = campaign.log
    shots = [_shot_index(log, "P0001", "c2_0001"), _shot_index(log, "P0002", "c2_0001")]
    _assert_same_optimum(_blank(log, shots, [0]), *campaign.truth_geometry())


# --- hand-made networks: control points and stops at known places, noisy shots --------------------

CONTROL_POINTS = {
    "A": np.array([20.0, 3.0, 1.5]),
    "B": np.array([-4.0, 25.0, 0.2]),
    "C": np.array([-15.0, -12.0, 2.8]),
    "D": np.array([8.0, -22.0, -0.7]),
}
STOP_XYZ, STOP_YAW = np.array([1.0, 2.0, 1.1]), 0.7


def _shot(t: np.ndarray, yaw: float, p: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    d = p - t
    v = np.array([c * d[0] + s * d[1], c * d[1] - s * d[0], d[2]])
    return np.array([np.linalg.norm(v), math.atan2(v[1], v[0]), math.atan2(v[2], math.hypot(v[0], v[1]))])


def _network(
    shots: list[tuple[str, str, tuple[int, ...]]],
    stops: dict[str, tuple[np.ndarray, float]],
    points: dict[str, np.ndarray],
    control: list[str],
    seed: int = 5,
) -> CampaignLog:
    """A levelled log of ``shots`` (station, target, measured components) with seeded noise; the
    ``control`` names held fixed at their true values (stops with their yaw)."""
    rng = np.random.default_rng(seed)
    rae = np.full((len(shots), 3), np.nan)
    for k, (s, t, measured) in enumerate(shots):
        z = _shot(*stops[s], points[t]) + rng.normal(0.0, SIGMA_RAE)
        rae[k, list(measured)] = z[list(measured)]
    entries = {
        n: ControlEntry(n, *((stops[n][0], stops[n][1]) if n in stops else (points[n], None)), np.zeros(3), 0.0)
        for n in control
    }
    return CampaignLog(
        [s for s, _, _ in shots],
        [t for _, t, _ in shots],
        rae,
        np.tile(SIGMA_RAE, (len(shots), 1)),
        {s: (0.0, 0.0) for s in stops},
        {s: (1e-4, 1e-4) for s in stops},
        entries,
        source="hand-made network",
    )


def _truth(stops: dict[str, tuple[np.ndarray, float]], points: dict[str, np.ndarray]) -> tuple[dict, dict]:
    return {**{s: t for s, (t, _) in stops.items()}, **points}, {s: yaw for s, (_, yaw) in stops.items()}


def test_dof_one_network_of_one_complete_and_one_direction_only_shot() -> None:
    stops = {"S": (STOP_XYZ, STOP_YAW)}
    log = _network([("S", "A", (0, 1, 2)), ("S", "B", (1, 2))], stops, CONTROL_POINTS, ["A", "B"])
    assert int(log.measured.sum()) - 4 == 1  # five measured components, four unknowns
    _assert_same_optimum(log, *_truth(stops, CONTROL_POINTS))


def test_stop_from_distances_and_one_direction() -> None:
    # Trilateration from four slope distances; its yaw from one azimuth without zenith angle.
    stops = {"S": (STOP_XYZ, STOP_YAW)}
    shots = [("S", p, (0,)) for p in "ABCD"] + [("S", "A", (1,))]
    log = _network(shots, stops, CONTROL_POINTS, list("ABCD"))
    _assert_same_optimum(log, *_truth(stops, CONTROL_POINTS))


def test_point_from_distances_only() -> None:
    # Four stops of known pose measure only the slope distance to Q (trilateration).
    stops = {f"S{k}": (CONTROL_POINTS[n], 0.3 * k) for k, n in enumerate("ABCD")}
    points = {"Q": np.array([2.0, 1.0, 0.5])}
    log = _network([(s, "Q", (0,)) for s in stops], stops, points, list(stops))
    _assert_same_optimum(log, *_truth(stops, points))


def test_stop_from_three_directions_without_distances() -> None:
    stops = {"S": (STOP_XYZ, STOP_YAW)}
    log = _network([("S", p, (1, 2)) for p in "ABC"], stops, CONTROL_POINTS, list("ABC"))
    _assert_same_optimum(log, *_truth(stops, CONTROL_POINTS))


# --- what is missing, named ----------------------------------------------------------------------


def test_a_stop_that_cannot_be_placed_says_what_it_sees_and_needs() -> None:
    stops = {"S": (STOP_XYZ, STOP_YAW)}
    log = _network([("S", "A", (1, 2)), ("S", "B", (0,))], stops, CONTROL_POINTS, ["A", "B"])
    with pytest.raises(GraphError) as info:
        initialise(log)
    assert str(info.value) == (
        "hand-made network: stop S is not tied to the control: it sees 1 located point(s) by direction and 1 by "
        "distance (targets: A, B); it needs three located points by direction, or one complete shot and one more "
        "direction, or one direction and two distances, and a zenith angle or a slope distance for its height; "
        "approximate coordinates of its points (approximate.csv) would start it"
    )


def test_a_point_seen_by_one_direction_says_what_it_needs() -> None:
    stops = {"S": (STOP_XYZ, STOP_YAW)}
    points = {**CONTROL_POINTS, "Q": np.array([2.0, 1.0, 0.5])}
    shots = [("S", "A", (0, 1, 2)), ("S", "B", (0, 1, 2)), ("S", "Q", (1, 2))]
    log = _network(shots, stops, points, ["A", "B"])
    # with a (hanging) prism height too: a zenith angle against a guessed height must not place Q
    for heights in (np.zeros(3), np.array([0.0, 0.0, -1.5])):
        with pytest.raises(GraphError, match="point Q is not located: it is seen from 1 located stop"):
            initialise(dataclasses.replace(log, shot_target_height_m=heights))


def test_cli_solves_a_log_with_an_empty_range_cell(tmp_path: Path) -> None:
    campaign = simulate(scenario(n_stops=4))
    log_dir = write_log(campaign.log, tmp_path / "log")
    lines = (log_dir / "shots.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = 1 + _shot_index(campaign.log, "P0002", "c1_0001")
    cells = lines[row].split(",")
    cells[header.index("range_m")] = cells[header.index("sigma_range_m")] = ""
    lines[row] = ",".join(cells)
    (log_dir / "shots.csv").write_text("\n".join(lines) + "\n")
    (log_dir / "log.yaml").write_text("format_version: 2\n")
    before = {p.name: p.read_bytes() for p in log_dir.iterdir()}
    result = subprocess.run(
        [*CLI, "solve", str(log_dir), "--out", str(tmp_path / "out")], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert {p.name: p.read_bytes() for p in log_dir.iterdir()} == before
    estimates = (tmp_path / "out" / "estimates.csv").read_text().splitlines()
    log = read_log(log_dir)
    assert np.isnan(log.shots_rae[row - 1, 0])
    truth = _truth_solution(log, *campaign.truth_geometry())
    by_name = {line.split(",")[0]: line.split(",") for line in estimates[1:]}
    for name in ("P0002", "P0003", "c1_0002"):
        assert np.abs(np.array(by_name[name][2:5], float) - truth.position(name)).max() < 1e-6


def test_cli_untied_stop_is_one_line_exit_2(tmp_path: Path) -> None:
    campaign = simulate(scenario(n_stops=4))
    log = _blank(campaign.log, [_shot_index(campaign.log, "P0002", "c2_0001")], [0, 2])
    log = _blank(log, [_shot_index(log, "P0002", "c1_0001")], [0, 1])
    log_dir = write_log(log, tmp_path / "log")
    result = subprocess.run(
        [*CLI, "solve", str(log_dir), "--out", str(tmp_path / "out")], capture_output=True, text=True
    )
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and "Traceback" not in result.stderr
    assert (
        "stop P0002 is not tied to the control: it sees 1 located point(s) by direction and 0 by distance" in lines[0]
    )
    assert not (tmp_path / "out").exists()


# --- plausibility bounds of log values -----------------------------------------------------------


def _edit(path: Path, row: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[row - 1].split(",")
    cells[lines[0].split(",").index(column)] = value
    lines[row - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _add_columns(path: Path, columns: list[str]) -> None:
    lines = path.read_text().splitlines()
    lines = [lines[0] + "," + ",".join(columns)] + [line + "," * len(columns) for line in lines[1:]]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture()
def format_2_log(tmp_path: Path) -> Path:
    """A written format-2 log with every optional column (empty), the first stop set up over m0."""
    log_dir = write_log(simulate(scenario(n_stops=4)).log, tmp_path / "log")
    (log_dir / "log.yaml").write_text("format_version: 2\n")
    _add_columns(log_dir / "shots.csv", ["target_height_m", "hdist_m", "sigma_hdist_m"])
    _add_columns(log_dir / "stations.csv", ["point", "instrument_height_m"])
    _edit(log_dir / "stations.csv", 2, "point", "m0")
    read_log(log_dir)  # valid as it is
    return log_dir


BOUND_CASES = {
    "target height": (
        [("shots.csv", 7, "target_height_m", "1e9")],
        "shots.csv: row 7: target_height_m 1e+09 m is not a prism height (|h| <= 100 m)",
    ),
    "instrument height": (
        [("stations.csv", 2, "instrument_height_m", "-500")],
        "stations.csv: row 2: instrument_height_m -500 m is not an instrument height (|h| <= 100 m)",
    ),
    "horizontal distance": (
        [("shots.csv", 4, "hdist_m", "5e5")],
        "shots.csv: row 4: hdist_m 500000 m is beyond the total station's 400 m range",
    ),
    "horizontal distance sigma": (
        [("shots.csv", 5, "hdist_m", "12.5"), ("shots.csv", 5, "sigma_hdist_m", "1e4")],
        "shots.csv: row 5: sigma_hdist_m 10000 m is no distance sigma",
    ),
    "range sigma": (
        [("shots.csv", 3, "sigma_range_m", "1e6")],
        "shots.csv: row 3: sigma_range_m 1e+06 m is no distance sigma",
    ),
    "azimuth sigma": (
        [("shots.csv", 6, "sigma_azimuth_rad", "7")],
        "shots.csv: row 6: sigma_azimuth_rad 7 rad is no angle sigma (<= pi",
    ),
    "elevation sigma": (
        [("shots.csv", 2, "sigma_elevation_rad", "1e9")],
        "shots.csv: row 2: sigma_elevation_rad 1e+09 rad is no angle sigma",
    ),
    "tilt sigma": (
        [("stations.csv", 3, "sigma_pitch_rad", "2")],
        "stations.csv: row 3: sigma_pitch_rad 2 rad is no tilt sigma (<= pi/2",
    ),
    "control x": (
        [("control.csv", 2, "x_m", "1e9")],
        "control.csv: row 2: x_m 1e+09 m is not on Earth (|x| <= 2e+07 m)",
    ),
    "control z": (
        [("control.csv", 2, "z_m", "-2e5")],
        "control.csv: row 2: z_m -200000 m is not a height on Earth (|z| <= 100000 m)",
    ),
    "control yaw": ([("control.csv", 2, "yaw_rad", "90")], "control.csv: row 2: yaw_rad 90 is more than one turn"),
    "control sigma": (
        [("control.csv", 2, "sigma_y_m", "1e8")],
        "control.csv: row 2: sigma_y_m 1e+08 m is no coordinate sigma",
    ),
    "control yaw sigma": (
        [("control.csv", 2, "sigma_yaw_rad", "4")],
        "control.csv: row 2: sigma_yaw_rad 4 rad is no angle sigma",
    ),
}


@pytest.mark.parametrize("case", sorted(BOUND_CASES))
def test_implausible_value_is_one_line_naming_file_row_and_field(format_2_log: Path, case: str) -> None:
    edits, expected = BOUND_CASES[case]
    for name, row, column, value in edits:
        _edit(format_2_log / name, row, column, value)
    with pytest.raises(LogFormatError) as info:
        read_log(format_2_log)
    assert expected in str(info.value) and "\n" not in str(info.value)
    assert str(info.value).startswith(str(format_2_log))


@pytest.mark.parametrize(
    ("document", "expected"),
    [
        ("total_station: {sigma_range_ppm: 1.0e6}", "total_station.sigma_range_ppm: 1e+06 ppm is not plausible"),
        ("total_station: {sigma_azimuth_arcsec: 1.0e5}", "total_station.sigma_azimuth_arcsec: 100000 arcsec"),
        ("attitude: {sigma_tilt_arcsec: 1.0e9}", "attitude.sigma_tilt_arcsec: 1e+09 arcsec is not plausible"),
        ("total_station: {min_range_m: 500.0}", "total_station.min_range_m 500 m is not below max_range_m 400 m"),
    ],
)
def test_implausible_log_yaml_setting_is_named(format_2_log: Path, document: str, expected: str) -> None:
    (format_2_log / "log.yaml").write_text(f"format_version: 2\n{document}\n")
    with pytest.raises(LogFormatError) as info:
        read_log(format_2_log)
    assert str(info.value).startswith(f"{format_2_log / 'log.yaml'}: ") and expected in str(info.value)


def test_values_at_the_bounds_are_read(format_2_log: Path) -> None:
    _edit(format_2_log / "shots.csv", 7, "target_height_m", "-100")
    _edit(format_2_log / "stations.csv", 2, "instrument_height_m", "100")
    _edit(format_2_log / "control.csv", 2, "x_m", "2e7")
    log = read_log(format_2_log)
    assert log.shot_target_height_m[5] == -100.0 and log.instrument_height_m("P0000") == 100.0
    assert log.control["P0000"].xyz_m[0] == 2e7


def test_cli_refuses_a_prism_height_of_1e9_before_solving(format_2_log: Path, tmp_path: Path) -> None:
    # The red team's case: exit 3 with six innocent components flagged, the faulty shot not.
    _edit(format_2_log / "shots.csv", 7, "target_height_m", "1e9")
    before = {p.name: p.read_bytes() for p in format_2_log.iterdir()}
    out = tmp_path / "out"
    result = subprocess.run(
        [*CLI, "solve", str(format_2_log), "--out", str(out), "--snoop"], capture_output=True, text=True
    )
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1 and "Traceback" not in result.stderr
    assert "shots.csv: row 7: target_height_m 1e+09 m is not a prism height (|h| <= 100 m)" in lines[0]
    assert {p.name: p.read_bytes() for p in format_2_log.iterdir()} == before
    assert not out.exists()
