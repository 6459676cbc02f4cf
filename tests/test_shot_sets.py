"""A correlated set over several shots of one stop (campaign/shot_sets.py, estimation/shot_sets.py):
GNU Gama's scale-cov-gon (one standpoint's directions and distances under one <cov-mat>) against
gama-local's published adjustment, the log round trip, Σr = dof on the decorrelated components,
snooping's removal of one part against a log written without it, and a set of diagonal covariance
against the same shots with no set (an independent graph: the per-shot factors)."""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from gama_tools import compare, dof_and_sigma0, read_results, run_gama_local

from cpsgraph import solve
from cpsgraph.campaign import kinds
from cpsgraph.campaign.gama import import_gama
from cpsgraph.campaign.gama_export import export_gama
from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.campaign.shot_sets import ShotSet
from cpsgraph.errors import LogFormatError
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.screening import screened_gama_import
from cpsgraph.estimation.snooping import without
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import qc_scenario

SUITE = Path(__file__).parent / "data" / "gama" / "suite"
NETWORK = SUITE / "inputs" / "scale-cov-gon.gkf"


@pytest.fixture(scope="module")
def imported():
    return screened_gama_import(NETWORK, heights="gama").log


def _against_gama(log) -> dict:
    solution = solve(log)
    gama = read_results(SUITE / "results" / "scale-cov-gon.xml")
    dof, sigma0 = dof_and_sigma0(solution)
    return {"dof": dof, "gama_dof": gama["dof"], "sigma0": sigma0, "gama_sigma0": gama["sigma0"]} | compare(
        solution, gama
    )


def test_the_cov_mat_is_one_set_of_six_parts_and_agrees_with_gama(imported) -> None:
    (shot_set,) = imported.shot_sets
    assert len(shot_set.parts) == 6 and {imported.shot_station[i] for i in shot_set.shots} == {"351@1"}
    names = [kinds.NAMES[k] for _, k in shot_set.parts]
    assert names == ["azimuth", "hdistance", "azimuth", "hdistance", "azimuth", "azimuth"]
    r = _against_gama(imported)
    assert r["dof"] == r["gama_dof"] and math.isclose(r["sigma0"], r["gama_sigma0"], rel_tol=1e-3), r
    assert r["coordinates_m"] < 1e-3 and r["sigma_rel"] < 0.01, r
    # the correlations matter: without the off-diagonals the same shots miss Gama's sigma0
    diagonal = ShotSet(shot_set.parts, np.diag(np.diag(shot_set.covariance)))
    plain = _against_gama(dataclasses.replace(imported, shot_sets=[diagonal]))
    assert abs(plain["sigma0"] / plain["gama_sigma0"] - 1.0) > 5e-3  # measured 1.0 %: 10x the 0.1 % agreement


def test_log_round_trip(imported, tmp_path) -> None:
    again = read_log(write_log(imported, tmp_path / "log"))
    (a,), (b,) = imported.shot_sets, again.shot_sets
    assert a.parts == b.parts and np.array_equal(a.covariance, b.covariance)
    one, two = solve(imported), solve(again)
    for name in imported.points:
        assert np.array_equal(one.position(name), two.position(name))


def _exported(log, path: Path) -> Path:
    ET.ElementTree(export_gama(log, path).getroot()).write(path)
    return path


def test_gama_export_writes_the_set_as_its_obs_cov_mat(imported, tmp_path) -> None:
    """import -> export -> import: the same set (its parts in the exported element order, the same
    covariance: Gama's right-handed directions turn the direction-distance signs and back)."""
    again = import_gama(_exported(imported, tmp_path / "again.gkf"), heights="gama").log
    (a,), (b,) = imported.shot_sets, again.shot_sets
    key = {(imported.shot_target[i], k): n for n, (i, k) in enumerate(a.parts)}
    order = [key[(again.shot_target[i], k)] for i, k in b.parts]
    assert sorted(order) == list(range(len(a.parts))) and order != list(range(len(a.parts)))  # reordered
    np.testing.assert_allclose(b.covariance, a.covariance[np.ix_(order, order)], rtol=1e-12, atol=1e-24)
    n_obs = sum(len(s.parts) for s in again.shot_sets)
    assert n_obs == 6 and again.n_observations == imported.n_observations


def test_gama_local_adjusts_the_exported_set_as_it_adjusts_the_original(imported, tmp_path) -> None:
    """The real gama-local on the export: Gama's own published result on scale-cov-gon (dof, sigma0,
    coordinates, sigmas), so the <cov-mat> is written in its units, order and signs."""
    gama = run_gama_local(_exported(imported, tmp_path / "out.gkf"), tmp_path / "out.xml")
    published = read_results(SUITE / "results" / "scale-cov-gon.xml")
    assert gama["dof"] == published["dof"] == 6
    assert gama["sigma0"] == pytest.approx(published["sigma0"], rel=1e-6)
    for name, p in published["points"].items():
        np.testing.assert_allclose(gama["points"][name]["xy"], p["xy"], atol=1e-4)  # Gama prints 0.1 mm
        np.testing.assert_allclose(gama["points"][name]["sigma_xy"], p["sigma_xy"], rtol=1e-3)
    # without the <cov-mat> (the same export, the set dropped) Gama's own sigma0 moves: the matrix is read
    plain = dataclasses.replace(imported, shot_sets=[])
    other = run_gama_local(_exported(plain, tmp_path / "plain.gkf"), tmp_path / "plain.xml")
    assert abs(other["sigma0"] / published["sigma0"] - 1.0) > 5e-3


def test_a_set_on_a_stop_of_fixed_yaw_is_refused_in_one_line(tmp_path) -> None:
    """Its directions would be exported as azimuths, and a correlated <azimuth> is not read back."""
    log = simulate(qc_scenario(3, n_stops=3)).log
    stop = log.stations[0]
    shots = [i for i, s in enumerate(log.shot_station) if s == stop]
    parts = tuple((i, k) for i in shots for k in range(3))
    C = np.diag([log.shot_sigmas_rae[i, k] ** 2 for i, k in parts])
    with pytest.raises(LogFormatError, match=f"stop {stop}: a correlated shot set .* yaw is fixed"):
        export_gama(dataclasses.replace(log, shot_sets=[ShotSet(parts, C)]), tmp_path / "x.gkf")


def test_redundancy_sums_to_dof_and_snooping_removes_one_part(imported, tmp_path) -> None:
    built = build_graph(imported)
    values = solve_built(built).values
    a = adjust(built, values)
    assert sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-6)
    assert any("correlated shot set" in n for n in a.notes)
    (shot_set,) = imported.shot_sets
    part = shot_set.parts[1]  # the distance 351 -> 462 (its shot keeps its direction)
    b = adjust(built, solve_built(without(built, {part}, values)).values, excluded=frozenset({part}))
    assert (a.n_rows - b.n_rows, a.dof - b.dof) == (1, 1)
    kept = [p for p in shot_set.parts if p != part]
    log = dataclasses.replace(imported, shot_sets=[ShotSet(tuple(kept), shot_set.marginal(kept))])
    log = kinds.KINDS[part[1]].with_value(log, part[0], kinds.NOT_MEASURED)
    never = read_log(write_log(log, tmp_path / "log"))
    c = adjust(build_graph(never), solve_built(build_graph(never)).values)
    assert c.dof == b.dof and b.vtpv == pytest.approx(c.vtpv, rel=1e-6)


def test_a_set_of_diagonal_covariance_is_its_shots_alone() -> None:
    """Every shot of one stop of a simulated log made a set whose covariance is their sigmas squared:
    the same solution, vᵀPv and redundancy numbers as the per-shot factors (the fast model's Unit3
    noise mapping is another model: its vᵀPv differs by 6e-7 relative there)."""
    log = simulate(qc_scenario(3, n_stops=5)).log
    stop = log.stations[2]
    shots = [i for i, s in enumerate(log.shot_station) if s == stop]
    parts = tuple((i, k) for i in shots for k in range(3))
    C = np.diag([log.shot_sigmas_rae[i, k] ** 2 for i, k in parts])
    with_set = dataclasses.replace(log, shot_sets=[ShotSet(parts, C)])
    # the reference model: the shots' factors are the registry's (azimuth, elevation) equations, as the set's
    plain, correlated = build_graph(log, "reference"), build_graph(with_set, "reference")
    assert len(correlated.shot_set_factor_index) == 1
    x, y = solve_built(plain).values, solve_built(correlated).values
    for name in log.points:
        np.testing.assert_allclose(y.atPoint3(correlated.keys[name]), x.atPoint3(plain.keys[name]), atol=1e-8)
    a, b = adjust(plain, x), adjust(correlated, y)
    assert a.dof == b.dof and b.vtpv == pytest.approx(a.vtpv, rel=1e-8)
    r_plain = {c.key: c.redundancy for c in a.components}
    for c in b.components:
        assert c.redundancy == pytest.approx(r_plain[c.key], abs=1e-8)
