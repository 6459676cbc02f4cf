"""The error budget of log.yaml: written by the simulator, read back; the corner-cube correction exact
on a noise-free campaign; the consider shifts equal to finite differences through the simulator; the
budget's global test against a Monte Carlo; a hand-broken budget failing a reduced study; map and run
exiting 3 on a failed global test with their outputs written."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.errors import LogFormatError
from cpsgraph.estimation.budget import budget_global_test, solve_with_budget, without_levelling_reading
from cpsgraph.estimation.quality import global_test
from cpsgraph.estimation.solve import solve
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.error_sources import INSIDE_3SIGMA_CHI2_3, cell_stats
from cpsgraph.studies.planner.consider import ScriptedDraws

from helpers import ALL_SOURCES_ON, last_stop_error_m, line_scenario, run_cli

REPO = Path(__file__).resolve().parents[1]
ALWAYS_VISIBLE = lambda a, b: True  # noqa: E731
ALL_ON = ALL_SOURCES_ON


def scenario(errors: dict, seed: int = 0, length_m: float = 64.0) -> ScenarioConfig:
    return line_scenario(errors, length_m, 8.0, {"child1": (0.0, 6.0), "child2": (0.0, -9.0)}, seed, "budget")


def noise_free(errors: dict, systematic: ScriptedDraws | None = None):  # noqa: ANN201
    """White noise and every systematic draw zero (the corner-cube geometry stays), or ``systematic``."""
    return simulate(scenario(errors), ALWAYS_VISIBLE, generators=(ScriptedDraws(), systematic or ScriptedDraws()))


last_error = last_stop_error_m


def test_the_simulator_writes_its_budget_and_log_yaml_reads_it_back(tmp_path: Path) -> None:
    campaign = simulate(scenario(ALL_ON), ALWAYS_VISIBLE)
    budget = campaign.log.settings.error_budget
    assert budget is not None and budget.edm_zero_m.sigma == 0.002 and budget.corner_cube.aim_sigma_deg == 2.0
    assert budget.inclinometer_offset_arcsec.sigma == 30.0 and budget.prism_constant_m.sigma == 0.001
    assert all(m.source for m in (budget.edm_zero_m, budget.prism_constant_m, budget.inclinometer_offset_arcsec))
    back = read_log(write_log(campaign.log, tmp_path / "log"))
    assert back.settings.error_budget == budget
    assert simulate(scenario({}), ALWAYS_VISIBLE).log.settings.error_budget is None  # nothing on, no budget


def test_the_corner_cube_correction_is_exact_on_a_noise_free_campaign() -> None:
    campaign = noise_free({"prism": {"tilt_effects": True}})
    plain = np.linalg.norm(last_error(campaign, solve(campaign.log)))
    qc, budget = solve_with_budget(campaign.log)
    assert plain > 0.01  # the uncorrected corner cubes move the last stop by centimetres
    assert np.linalg.norm(last_error(campaign, qc.solution)) < 1e-5
    assert budget is not None and budget.n_corrected == campaign.log.n_shots
    assert qc.adjustment.vtpv < 1e-6


@pytest.mark.parametrize(
    ("index", "label"),
    [(0, "edm_zero"), (3, "inclinometer_offset")],  # index 2 (roll) barely moves a straight route
)
def test_a_consider_shift_equals_the_simulated_one(index: int, label: str) -> None:
    """One systematic draw at +1 sigma (the simulator's own, scripted) moves the solved last stop by
    what the consider analysis predicts for that parameter (its column, up to sign)."""
    errors = {k: v for k, v in ALL_ON.items() if k in ("edm", "inclinometer")}
    base = noise_free(errors)
    qc0, budget = solve_with_budget(base.log)
    moved = noise_free(errors, ScriptedDraws({index: 1.0}))
    qc1, _ = solve_with_budget(moved.log)
    last = base.parent_stops[-1]
    actual = qc1.solution.position(last) - qc0.solution.position(last)
    assert np.linalg.norm(actual) > 1e-4
    R = qc0.solution.values.atPose3(qc0.solution.built.keys[last]).rotation().matrix()
    columns = [k for k, lab in enumerate(budget.labels) if lab == label]
    predicted = [R @ budget.shifts[last][3:6, k] for k in columns]
    best = min(min(np.linalg.norm(actual - p), np.linalg.norm(actual + p)) for p in predicted)
    assert best < 0.03 * np.linalg.norm(actual)


def test_the_budget_global_test_holds_its_level_in_a_monte_carlo() -> None:
    rng = np.random.default_rng(1)
    m, n, k = 40, 8, 3
    A = rng.standard_normal((m, n))
    P = np.eye(m) - A @ np.linalg.solve(A.T @ A, A.T)
    g = 2.0 * rng.standard_normal((m, k))
    R = P @ g
    M = R.T @ R
    draws = P @ (rng.standard_normal((20000, m)).T + g @ rng.standard_normal((k, 20000)))
    vtpv = np.sum(draws**2, axis=0)
    test = budget_global_test(0.0, m - n, M, 0.05)
    outside = np.mean((vtpv < test.lower) | (vtpv > test.upper))
    # Satterthwaite's two moments: conservative when three parameters carry most of the variance
    # (measured 3.0 % at alpha 5 % here, 20 000 draws); never the white test's 20 % and more.
    assert 0.025 < outside < 0.065
    usual = global_test(0.0, m - n, 0.05)  # no budget: the usual chi2(dof) test
    unbudgeted = budget_global_test(0.0, m - n, np.zeros((0, 0)), 0.05)
    assert unbudgeted.lower == pytest.approx(usual.lower) and unbudgeted.upper == pytest.approx(usual.upper)
    white = np.sum((P @ rng.standard_normal((m, 20000)) + R @ rng.standard_normal((k, 20000))) ** 2, axis=0)
    assert np.mean((white < usual.lower) | (white > usual.upper)) > 0.2  # the white test misreads it


def _study(seeds: int, broken: str | None) -> dict:
    records = []
    for seed in range(seeds):
        campaign = simulate(scenario(ALL_ON, seed), ALWAYS_VISIBLE)
        log = campaign.log
        if broken:
            budget = log.settings.error_budget.model_copy(update={broken: None})
            log = replace(log, settings=log.settings.model_copy(update={"error_budget": budget}))
        qc, result = solve_with_budget(log)
        last = campaign.parent_stops[-1]
        records.append(
            {
                "error_m": last_error(campaign, qc.solution),
                "covariance_m2": result.consider[last][:3, :3],
                "distance_m": campaign.distance_traveled_m,
                "passed": bool(qc.adjustment.global_test.passed),
            }
        )
    return cell_stats(records)


def test_a_hand_broken_budget_fails_the_reduced_study() -> None:
    """12 seeds of a short route, every source on: the honest budget is consistent (NEES mean in
    the 95 % band of 12 chi2(3) draws, 1.6-4.4); the same logs with the corner cubes left out of the
    budget are not (the offsets go uncorrected, NEES far above, the global test fails more)."""
    honest = _study(12, None)
    broken = _study(12, "corner_cube")
    assert 1.6 <= honest["nees_mean"] <= 4.4, honest
    assert honest["inside_3sigma_percent"] >= 90 and honest["global_test_passed_percent"] >= 75
    assert broken["nees_mean"] > 10 and broken["inside_3sigma_percent"] < honest["inside_3sigma_percent"]
    assert INSIDE_3SIGMA_CHI2_3 == pytest.approx(chi2.ppf(0.9973, 3), abs=1e-3)


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = run_cli(*args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def hall(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-stop indoor hall written by ``cpsgraph run`` (a campaign folder with its log's budget)."""
    data = yaml.safe_load((REPO / "experiments" / "indoor_hall.yaml").read_text())
    data["scene_file"] = str((REPO / "experiments" / data["scene_file"]).resolve())
    data.setdefault("scanner", {})["decimation"] = 24
    data["scenario"].setdefault("route", {})["n_stops"] = 3
    root = tmp_path_factory.mktemp("hall")
    (root / "hall.yaml").write_text(yaml.safe_dump(data))
    assert run_cli("run", str(root / "hall.yaml"), "--out", str(root / "run")) in (0, 3)
    return root / "run"


def test_map_exits_3_on_a_failed_global_test_with_its_outputs_written(
    hall: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    campaign = tmp_path / "campaign"
    shutil.copytree(hall, campaign, ignore=shutil.ignore_patterns("map.*", "recording.rrd"))
    shots = campaign / "log" / "shots.csv"
    lines = shots.read_text().splitlines()
    header = lines[0].split(",")
    sigma_columns = [i for i, name in enumerate(header) if name.startswith("sigma_")]
    rows = []
    for line in lines[1:]:
        cells = line.split(",")
        for i in sigma_columns:
            cells[i] = repr(float(cells[i]) * 0.05)  # sigmas 20x too optimistic: the test must fail
        rows.append(",".join(cells))
    shots.write_text("\n".join([lines[0], *rows]) + "\n")
    settings = campaign / "log" / "log.yaml"  # sigmas that small no longer include the levelling reading
    document = yaml.safe_load(settings.read_text())
    document["error_budget"].pop("inclinometer_reading_arcsec")
    settings.write_text(yaml.safe_dump(document))
    code, out, err = cli(capsys, "map", str(campaign), "--out", str(tmp_path / "map"))
    assert code == 3, err
    assert "global test FAILED" in out
    assert (tmp_path / "map" / "summary.json").is_file() and (tmp_path / "map" / "report.html").is_file()
    code, out, err = cli(capsys, "map", str(hall), "--out", str(tmp_path / "again"))
    assert code in (0, 3) and "global test" in out


def turning(errors: dict) -> ScenarioConfig:
    """child1 4.4 m beside a straight route, its prism aimed at the first stop that shoots it: the
    next stop, 8 m on, sees it 61.2 deg off its axis (within 3 aiming sigmas of the 60 deg limit)."""
    return ScenarioConfig.model_validate(
        {
            "name": "turns",
            "route": {"waypoints_xy_m": [[0, 0], [64, 0]], "step_m": 8.0},
            "formation": {
                "children": [
                    {"name": "child1", "forward_m": 0, "left_m": 4.4},
                    {"name": "child2", "forward_m": 0, "left_m": -9},
                ]
            },
            "errors": errors,
        }
    )


def test_recorded_prism_turns_give_the_exact_correction_and_the_record_is_what_decides(tmp_path: Path) -> None:
    """The crew's record of its turns (shots.csv prism_turned, written by the simulator from what its
    crew did) corrects a noise-free campaign exactly, also read back from disk; without the record the
    turns near the limit are guessed from the data (today's behaviour, right on noise-free data);
    a record that lies about one turn is followed and leaves a centimetre-level error."""
    errors = {"prism": {"tilt_effects": True, "aim_sigma_deg": 2.0, "aim": "first_shooter"}}
    campaign = simulate(turning(errors), ALWAYS_VISIBLE, generators=(ScriptedDraws(), ScriptedDraws()))
    record = campaign.log.shot_prism_turned
    assert set(np.unique(record)) == {0.0, 1.0}  # every shot recorded; child1 turned at each second shot
    assert np.linalg.norm(last_error(campaign, solve(campaign.log))) > 0.05  # uncorrected: decimetres
    back = read_log(write_log(campaign.log, tmp_path / "log"))
    np.testing.assert_array_equal(back.shot_prism_turned, record)
    qc, budget = solve_with_budget(back)
    assert np.linalg.norm(last_error(campaign, qc.solution)) < 1e-5
    assert budget.recorded_turns == [back.shot_rows[i] for i in np.flatnonzero(record == 1)]
    assert budget.turned == [] and budget.unrecorded == 0  # nothing left for the data to decide
    unrecorded = replace(campaign.log, shot_prism_turned=None)
    qc, budget = solve_with_budget(unrecorded)
    assert budget.unrecorded == campaign.log.n_shots and budget.recorded_turns == []
    assert budget.turned == [unrecorded.shot_rows[i] for i in np.flatnonzero(record == 1)]  # decided by the data
    assert np.linalg.norm(last_error(campaign, qc.solution)) < 1e-5
    wrong = record.copy()
    wrong[np.flatnonzero(record == 1)[0]] = 0.0
    qc, budget = solve_with_budget(replace(campaign.log, shot_prism_turned=wrong))
    assert np.linalg.norm(last_error(campaign, qc.solution)) > 0.01 and qc.adjustment.vtpv > 1.0


def test_a_prism_turn_record_that_is_not_0_1_or_empty_is_one_line(tmp_path: Path) -> None:
    campaign = simulate(turning({"prism": {"tilt_effects": True}}), ALWAYS_VISIBLE)
    log_dir = write_log(campaign.log, tmp_path / "log")
    shots = log_dir / "shots.csv"
    lines = shots.read_text().splitlines()
    assert lines[0].endswith(",prism_turned")
    lines[3] = lines[3].rsplit(",", 1)[0] + ",yes"
    lines[4] = lines[4].rsplit(",", 1)[0] + ","  # empty: not recorded
    shots.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=r"shots\.csv: row 4: prism_turned"):
        read_log(log_dir)
    lines[3] = lines[3].rsplit(",", 1)[0] + ",2"
    shots.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=r"shots\.csv: row 4: prism_turned 2 is not 1 \(turned\)"):
        read_log(log_dir)
    lines[3] = lines[3].rsplit(",", 1)[0] + ",1"
    shots.write_text("\n".join(lines) + "\n")
    assert np.isnan(read_log(log_dir).shot_prism_turned[3])


def test_the_levelling_reading_is_one_error_per_stop_as_the_simulator_draws_it() -> None:
    """Shots levelled with the measured tilt: the reading's noise (the white stream's per-stop draw,
    scripted to +1 sigma at one stop) moves the last stop by what the budget's per-stop column for
    that reading predicts; the shot sigmas lose exactly the per-shot share the log gave it."""
    errors = {"inclinometer": {"levels_shots": True}}
    white = ScriptedDraws()
    base = simulate(scenario(errors), ALWAYS_VISIBLE, generators=(white, ScriptedDraws()))
    reading = base.log.settings.error_budget.inclinometer_reading_arcsec
    assert reading is not None and reading.in_shot_sigmas and reading.sigma == pytest.approx(36.0)
    datasheet = base.scenario.instruments.total_station.sigmas(base.log.shots_rae[:, 0])
    np.testing.assert_allclose(
        without_levelling_reading(base.log, base.log.settings.error_budget).shot_sigmas_rae, datasheet, rtol=1e-12
    )
    tilt_draws = [first for method, first, k in white.calls if method == "normal" and k == 2]
    assert len(tilt_draws) == len(base.parent_stops)  # one (roll, pitch) reading per stop
    stop = 3
    qc0, budget = solve_with_budget(base.log)
    moved = simulate(
        scenario(errors), ALWAYS_VISIBLE, generators=(ScriptedDraws({tilt_draws[stop] + 1: 1.0}), ScriptedDraws())
    )
    qc1, _ = solve_with_budget(moved.log)
    last = base.parent_stops[-1]
    actual = qc1.solution.position(last) - qc0.solution.position(last)
    assert np.linalg.norm(actual) > 1e-4
    R = qc0.solution.values.atPose3(qc0.solution.built.keys[last]).rotation().matrix()
    columns = [k for k, lab in enumerate(budget.labels) if lab == "inclinometer_reading"]
    assert len(columns) == 2 * len(base.parent_stops)
    predicted = [R @ budget.shifts[last][3:6, k] for k in columns]
    best = min(min(np.linalg.norm(actual - p), np.linalg.norm(actual + p)) for p in predicted)
    assert best < 0.03 * np.linalg.norm(actual)


def test_shot_sigmas_below_the_levelling_reading_they_claim_to_include_are_one_line() -> None:
    campaign = simulate(scenario({"inclinometer": {"levels_shots": True}}), ALWAYS_VISIBLE)
    sigmas = np.array(campaign.log.shot_sigmas_rae, copy=True)
    sigmas[5, 2] = 1e-5  # 2": below the 36" reading
    log = replace(campaign.log, shot_sigmas_rae=sigmas)
    with pytest.raises(LogFormatError, match=r"shots\.csv: row 7: sigma_elevation_rad 1e-05 is not above"):
        solve_with_budget(log)
