"""The horizontal distance, a fourth shot component (``hdist_m``): its factor's Jacobians against
numerical derivatives, the log column, and GNU Gama's 2-D network ``gama-local`` (directions and
horizontal distances, tests/data/gama, GPL-3 notice there) against Gama's published adjustment."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from cpsgraph import LogFormatError, read_log, solve
from cpsgraph.campaign.kinds import BY_NAME
from cpsgraph.campaign.log import write_log
from cpsgraph.estimation import factors
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.screening import screened_gama_import
from cpsgraph.estimation.snooping import solve_with_quality_control

DATA = Path(__file__).parent / "data" / "gama"
NETWORK = DATA / "gama-local.gkf"
NS = "{http://www.gnu.org/software/gama/gama-local-adjustment}"
NS_IN = "{http://www.gnu.org/software/gama/gama-local}"

HD = BY_NAME["hdistance"]  # the kind under test


def test_hdist_jacobians_match_numerical_derivatives() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
        T = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), rng.uniform(-50, 50, 3))
        p = rng.uniform(-200, 200, 3)
        measured = float(rng.uniform(1, 300))

        def error(T_: gtsam.Pose3, p_: np.ndarray, measured: float = measured) -> np.ndarray:
            return factors.hdist_error_and_jacobians(T_, p_, measured)[0]

        e, H_pose, H_point = factors.hdist_error_and_jacobians(T, p, measured)
        d = p - T.translation()
        assert e[0] == pytest.approx(math.hypot(d[0], d[1]) - measured, abs=1e-12)
        np.testing.assert_allclose(H_pose, numericalDerivative21(error, T, p), atol=1e-7)
        np.testing.assert_allclose(H_point, numericalDerivative22(error, T, p), atol=1e-7)
        # the CustomFactor linearises to the same whitened Jacobians
        values = gtsam.Values()
        values.insert(1, T)
        values.insert(2, p)
        factor = factors.hdist_factor(1, 2, measured, 0.005)
        A, b = factor.linearize(values).jacobian()
        np.testing.assert_allclose(A, np.hstack([H_pose, H_point]) / 0.005, atol=1e-9)
        np.testing.assert_allclose(b, -e / 0.005, atol=1e-9)


def gama_local_results() -> dict:
    root = ET.parse(DATA / "gama-local.xml").getroot()
    adjusted = root.find(f"{NS}coordinates/{NS}adjusted")
    names = [p.find(f"{NS}id").text for p in adjusted]
    # axes-xy="sw": Gama's x points south, y west -> ENU east = -y, north = -x
    enu = {
        p.find(f"{NS}id").text: np.array([-float(p.find(f"{NS}y").text), -float(p.find(f"{NS}x").text)])
        for p in adjusted
    }
    cov = root.find(f"{NS}coordinates/{NS}cov-mat")
    dim, band = int(cov.find(f"{NS}dim").text), int(cov.find(f"{NS}band").text)
    values = [float(f.text) for f in cov.findall(f"{NS}flt")]
    diagonal, k = [], 0
    for i in range(dim):
        diagonal.append(values[k])
        k += min(band, dim - 1 - i) + 1
    sigma = {n: 1e-3 * np.sqrt(np.array(diagonal[2 * j : 2 * j + 2]))[[1, 0]] for j, n in enumerate(names)}
    summary = root.find(f"{NS}network-processing-summary")
    sd = summary.find(f"{NS}standard-deviation")
    observations = {}
    for o in root.find(f"{NS}observations"):
        key = (o.tag.replace(NS, ""), o.find(f"{NS}from").text, o.find(f"{NS}to").text)
        observations.setdefault(key, []).append(
            (float(o.find(f"{NS}qrr").text), float(o.find(f"{NS}std-residual").text))
        )
    return {
        "names": names,
        "enu": enu,
        "sigma": sigma,
        "dof": int(summary.find(f"{NS}project-equations/{NS}degrees-of-freedom").text),
        "sigma0": float(sd.find(f"{NS}aposteriori").text) / float(sd.find(f"{NS}apriori").text),
        "observations": observations,
    }


@pytest.fixture(scope="module")
def imported():
    return screened_gama_import(NETWORK)


@pytest.fixture(scope="module")
def solution(imported):
    return solve(imported.log)


def test_gama_local_imports_directions_and_horizontal_distances(imported) -> None:
    log = imported.log
    assert log.measured.sum(axis=0).tolist() == [0, 46, 0]  # Gama's summary: 46 directions, 23 distances
    assert int(np.isfinite(HD.values(log)).sum()) == 23
    assert len(imported.notes) == 12  # the 12 points' heights: a 2-D network
    assert all("held at z = 0 m" in n for n in imported.notes)


def test_gama_local_matches_gamas_adjustment(solution) -> None:
    """Coordinates, their sigmas (Gama prints them scaled by its a posteriori sigma0), dof, sigma0."""
    gama = gama_local_results()
    a = adjust(solution.built, solution.values)
    assert a.dof == gama["dof"] == 37
    assert a.sigma0 == pytest.approx(gama["sigma0"], rel=1e-3)  # measured 0.963606 against 0.963608
    worst_m = max(float(np.abs(solution.position(n)[:2] - gama["enu"][n]).max()) for n in gama["names"])
    assert worst_m < 1e-5  # measured 0.13 um
    worst_sigma = max(
        float(np.abs(a.sigma0 * np.sqrt(np.diag(solution.covariance(n))[:2]) / gama["sigma"][n] - 1).max())
        for n in gama["names"]
    )
    assert worst_sigma < 0.02  # measured 0.002 %


def test_gama_local_redundancy_and_w_of_horizontal_distances(imported, solution) -> None:
    """Every component's redundancy number and |w| against Gama's qrr and std-residual (Gama's w uses
    its a posteriori sigma0 here: sigma-act="aposteriori")."""
    gama = gama_local_results()["observations"]
    a = adjust(solution.built, solution.values)
    kinds = {"hdistance": "distance", "azimuth": "direction"}
    point = imported.log.station_point
    seen: dict[tuple[str, str, str], int] = {}
    worst = {"distance": [0.0, 0.0], "direction": [0.0, 0.0]}
    for c in a.components:
        key = (kinds[c.component], point[c.station], c.target)
        n = seen.get(key, 0)
        seen[key] = n + 1
        qrr, w = gama[key][n]
        # Gama prints distance qrr (sigma_distance / sigma_apr)^2 = (5 / 10)^2 times the redundancy
        # numbers that sum to its dof (as in zoltan-test_3d_dms, tests/test_quality_gama.py)
        q = 4 * qrr if key[0] == "distance" else qrr
        worst[key[0]][0] = max(worst[key[0]][0], abs(c.redundancy - q))
        worst[key[0]][1] = max(worst[key[0]][1], abs(abs(c.w) / a.sigma0 - w))
    assert sum(seen.values()) == 69 and sum(c.component == "hdistance" for c in a.components) == 23
    assert worst["distance"][0] < 4 * 6e-4 and worst["direction"][0] < 6e-4  # Gama prints 3 decimals
    assert worst["distance"][1] < 2e-3 and worst["direction"][1] < 2e-3


def test_snooping_removes_a_blundered_horizontal_distance(imported) -> None:
    """+0.5 m on one horizontal distance: the global test fails, its w is the largest, snooping
    removes exactly it and the solution returns to Gama's within 3 sigma."""

    from cpsgraph.estimation.build import build_graph

    log = imported.log
    hd = HD.values(log).copy()
    shot = int(np.flatnonzero(np.isfinite(hd))[5])
    hd[shot] += 0.5
    built = build_graph(HD.with_values(log, hd))
    before = adjust(built, solve(built.log).values)
    assert not before.global_test.passed
    assert (before.suspected[0].shot, before.suspected[0].component) == (shot, "hdistance")
    result = solve_with_quality_control(built, snoop=True)
    assert result.adjustment.global_test.passed
    assert [(r["row"], r["component"]) for r in result.adjustment.removed] == [(log.shot_rows[shot], "hdistance")]
    assert result.adjustment.dof == 36
    gama = gama_local_results()
    for n in gama["names"]:
        sigma = np.sqrt(np.diag(result.solution.covariance(n))[:2])
        assert np.all(np.abs(result.solution.position(n)[:2] - gama["enu"][n]) < 3 * sigma)


def test_robust_down_weights_the_blundered_horizontal_distance(imported) -> None:

    from cpsgraph.estimation.build import build_graph

    log = imported.log
    hd = HD.values(log).copy()
    shot = int(np.flatnonzero(np.isfinite(hd))[5])
    hd[shot] += 0.5
    built = build_graph(HD.with_values(log, hd))
    plain = solve(built.log)
    robust = solve_with_quality_control(built, robust="huber")
    gama = gama_local_results()
    worst = {
        name: max(float(np.abs(s.position(n)[:2] - gama["enu"][n]).max()) for n in gama["names"])
        for name, s in (("plain", plain), ("robust", robust.solution))
    }
    assert worst["robust"] < 0.25 * worst["plain"]  # measured 111.6 mm -> 0.98 mm


def test_log_round_trip_keeps_horizontal_distances(tmp_path, imported, solution) -> None:
    out = write_log(imported.log, tmp_path / "log")
    header = (out / "shots.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["hdist_m", "sigma_hdist_m"]
    again = read_log(out)
    np.testing.assert_array_equal(np.isnan(HD.values(again)), np.isnan(HD.values(imported.log)))
    np.testing.assert_allclose(HD.values(again), HD.values(imported.log), equal_nan=True)
    np.testing.assert_allclose(HD.sigmas(again), HD.sigmas(imported.log), equal_nan=True)
    solved = solve(again)
    for n in ("403", "418", "424"):
        assert np.abs(solved.position(n) - solution.position(n)).max() < 1e-7


def test_cli_solve_reports_hdistance_rows(tmp_path) -> None:
    log_dir, out = tmp_path / "log", tmp_path / "solved"
    cli = [sys.executable, "-m", "cpsgraph.cli"]
    run = subprocess.run([*cli, "import", "gama", str(NETWORK), "--out", str(log_dir)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    run = subprocess.run([*cli, "solve", str(log_dir), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode in (0, 3), run.stderr
    rows = (out / "observations.csv").read_text().splitlines()
    assert rows[0].split(",")[3] == "component"
    assert sum(r.split(",")[3] == "hdistance" for r in rows[1:]) == 23


def test_export_round_trip_keeps_horizontal_distances(tmp_path, imported, solution) -> None:
    from cpsgraph.campaign.gama_export import export_gama

    path = tmp_path / "again.gkf"
    export_gama(imported.log, path).write(path, encoding="utf-8", xml_declaration=True)
    assert len(list(ET.parse(path).getroot().iter(NS_IN + "distance"))) == 23
    again = screened_gama_import(path)
    solved = solve(again.log)
    for n in gama_local_results()["names"]:
        assert np.abs(solved.position(n) - solution.position(n)).max() < 1e-6


@pytest.mark.parametrize(
    ("cell", "message"),
    [("-3.0", "hdist_m -3.0 is not a positive distance"), ("abc", "hdist_m")],
)
def test_bad_hdist_cell_gives_one_line(tmp_path, imported, cell: str, message: str) -> None:
    out = write_log(imported.log, tmp_path / "log")
    shots = out / "shots.csv"
    lines = shots.read_text().splitlines()
    header = lines[0].split(",")
    k = next(i for i, line in enumerate(lines[1:], start=1) if line.split(",")[header.index("hdist_m")])
    cells = lines[k].split(",")
    cells[header.index("hdist_m")] = cell
    lines[k] = ",".join(cells)
    shots.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError) as info:
        read_log(out)
    assert message in str(info.value) and "\n" not in str(info.value) and f"row {k + 1}" in str(info.value)


def test_complete_shots_with_horizontal_distances_get_their_factors() -> None:
    """A simulated levelled log (complete shots, no setups: the straight-line build path) with a
    horizontal distance on every shot: every one becomes a factor and an 'hdistance' row."""

    from cpsgraph.sim.simulate import simulate

    from helpers import scenario

    log = simulate(scenario(n_stops=3)).log
    r, el = log.shots_rae[:, 0], log.shots_rae[:, 2]
    with_hd = HD.with_values(log, r * np.cos(el), np.full(log.n_shots, 0.003))
    solution = solve(with_hd)
    assert len(solution.built.part_factor_index) == log.n_shots
    a = adjust(solution.built, solution.values)
    assert sum(c.component == "hdistance" for c in a.components) == log.n_shots
    assert a.dof == adjust(solve(log).built, solve(log).values).dof + log.n_shots
