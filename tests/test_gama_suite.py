"""GNU Gama's gama-local regression suite (tests/data/gama/suite, GPL-3 notice there): every network
imported, solved and checked against Gama's published adjustment (same dof, sigma0 within 0.1 %,
coordinates within 1 mm, sigmas within 1 %, batch and iSAM2 alike), or refused with the named cause
(observation kinds not built yet).  ``python tests/test_gama_suite.py`` prints the table.
Height differences of Gama's own 3-D reduction apart, --heights gama is used (zoltan-test_3d_dms:
the exact model is 1.17 mm away for a measured reason, docs/campaign_log.md)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from gama_tools import compare, dof_and_sigma0, read_results

from cpsgraph import GraphError, LogFormatError, solve
from cpsgraph.estimation import solve as solve_module
from cpsgraph.estimation.screening import screened_gama_import

SUITE = Path(__file__).parent / "data" / "gama" / "suite"
AGREE = [
    "gama-local",
    "gama-local-deprecated",
    "gama-local-nop",
    "gama-local-par",
    "xml-gama-local-example",
    "triangle-1",
    "triangle-2",
    "zoltan-test_2d_dms",
    "zoltan-test_3d_dms",
    # observation kinds beside the shots (ties): levelling, azimuths, observed coordinates
    "mikhail-7.4",
    "stroner-levelling-a",
    "azimuth-distance",
    "fixed-azimuth",
    "azimuth-angle",  # 403 placed by the azimuth from 1 and the angle at 403 (the initialiser's tie terms)
    "azimuth-azimuth",  # 403 by two azimuths alone
    "minimal",
    "seq-dsuloha-d",
    "skorepa-dusek",  # free 2-D network: datum by minimum norm on 3 constrained (adj="XY") points
    "fixed-constrained",  # one fixed point, one constrained: the rotation defect by minimum norm on it
    # 3-D, vectors + dh, the height defect by minimum norm on the constrained (adj="Z"/"XYZ") heights;
    # -1's "blunder" dh (1500 m) left out by tol-abs as Gama does
    "tst-tetrahedron-1",
    "tst-tetrahedron-3-deg",
    "tst-tetrahedron-3-gon",
    # one stop's directions and distances under one <cov-mat>: a correlated shot set (campaign/shot_sets.py)
    "scale-cov-gon",
]
# Not built yet (issue 17, other parts): refused naming the cause (none left).
REFUSED: dict[str, str] = {}


def check(name: str, method: str = "batch") -> dict:
    gkf = SUITE / "inputs" / f"{name}.gkf"
    imported = screened_gama_import(gkf, heights="gama")
    solution = solve(imported.log, method=method)
    apriori = SUITE / "results" / f"{name}__apriori.xml"  # dof 0: Gama's sigmas at the a priori sigma0
    gama = read_results(apriori if apriori.is_file() else SUITE / "results" / f"{name}.xml")
    dof, sigma0 = dof_and_sigma0(solution)
    out = {"dof": dof, "gama_dof": gama["dof"], "sigma0": sigma0, "gama_sigma0": gama["sigma0"]}
    out.update(compare(solution, gama))
    out["notes"] = imported.notes
    return out


def agrees(r: dict) -> bool:
    sigma0_ok = math.isclose(r["sigma0"], r["gama_sigma0"], rel_tol=1e-3, abs_tol=1e-9)
    return r["dof"] == r["gama_dof"] and sigma0_ok and r["coordinates_m"] < 1e-3 and r["sigma_rel"] < 0.01


@pytest.mark.parametrize("name", AGREE)
def test_network_agrees_with_gama(name: str) -> None:
    r = check(name)
    assert agrees(r), r


@pytest.mark.parametrize("name", ["zoltan-test_2d_dms", "gama-local"])
def test_isam2_gives_the_same_sigmas(name: str) -> None:
    """zoltan-test_2d_dms: batch Cholesky failed on 30 of 67 marginals; QR per variable now."""
    assert agrees(check(name, "isam2"))


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_network_is_refused_naming_the_cause(name: str) -> None:
    with pytest.raises(LogFormatError, match=REFUSED[name]):
        screened_gama_import(SUITE / "inputs" / f"{name}.gkf")


def test_alex_leaves_out_fixed_point_69_and_says_so() -> None:
    """The log the importer writes solves; 3, 4, 33 as Gama's.  dof 2 against Gama's 1: Gama also
    drops point 49 (no approximate coordinates for it in its output) and with it the set at 33."""
    r = check("alex-2015-05-17")
    assert "point 69: left out, no observation of it is left" in r["notes"]
    assert r["coordinates_m"] < 1e-6 and r["sigma_rel"] < 0.5
    assert (r["dof"], r["gama_dof"]) == (2, 1)


def test_fixed_constrained_initialised_from_the_files_approximate_coordinates() -> None:
    """Stops 1 and 2 see no located point: the file's x, y of point 2 start it; the constrained
    point (adj='XY') is the datum point of the rotation defect, named in a note."""
    r = check("fixed-constrained")
    assert any("adj='XY': a datum point" in n for n in r["notes"])
    assert agrees(r), r


@pytest.mark.parametrize("name", ["skorepa-dusek", "fixed-constrained"])
def test_free_network_isam2_agrees_with_gama(name: str) -> None:
    """iSAM2 takes a free network in one update (before its datum factor every update is singular)."""
    assert agrees(check(name, "isam2"))


def test_scale_cov_gon_without_cov_mat_is_started_from_approximate_coordinates() -> None:
    """1783 sees two known points by direction only: no resection; the file's approximate coordinates
    start it.  Against gama-local 2.03 on the same network without its <cov-mat> (measured 5e-8 m)."""
    imported = screened_gama_import(SUITE / "scale-cov-gon-uncorrelated.gkf")
    solution = solve(imported.log)
    gama = read_results(SUITE / "scale-cov-gon-uncorrelated.xml")
    assert dof_and_sigma0(solution)[0] == gama["dof"]
    assert compare(solution, gama)["coordinates_m"] < 1e-6


def _tetrahedron(monkeypatch: pytest.MonkeyPatch | None = None) -> tuple[dict, dict]:
    """Without its datum points (the weak priors as the height datum) LM stalls here: the case the
    convergence check was built for."""
    imported = screened_gama_import(SUITE / "tst-tetrahedron-3-gon-stripped.gkf")
    solution = solve(dataclasses.replace(imported.log, datum_axes={}))
    gama = read_results(SUITE / "tst-tetrahedron-3-gon-stripped.xml")
    # Gama's datum defect 1 (height): its constrained heights (adj="Z"/"XYZ") against our weak
    # priors; compare heights above point 1, a difference no datum changes.
    z1 = solution.position("1")[2] - gama["points"]["1"]["z"]
    worst = 0.0
    for name, g in gama["points"].items():
        p = solution.position(name)
        if g["xy"] is not None:
            worst = max(worst, float(np.abs(p[:2] - g["xy"]).max()))
        worst = max(worst, abs(float(p[2]) - z1 - g["z"]))
    graph, values = solution.built.graph, solution.values
    return {"worst_m": worst, "vtpv": 2 * graph.error(values)}, gama


def test_stalled_lm_reaches_gamas_answer() -> None:
    """LM rejected every step here (0 iterations) and solve wrote the initial values, 135 mm off;
    the convergence check takes it to Gama's answer (measured: 1e-6 m, sigma0 to 1e-6)."""
    r, gama = _tetrahedron()
    assert r["worst_m"] < 1e-3
    dof = gama["dof"]  # Gama: 28 = m - n + defect; the weak priors here are that defect's datum
    assert math.sqrt(r["vtpv"] / dof) == pytest.approx(gama["sigma0"], rel=1e-3)


def test_stripped_tetrahedron_with_its_constrained_heights_agrees_with_gama() -> None:
    """The same network with its datum points (adj="Z"/"XYZ": the height defect by minimum norm on
    them): same dof as Gama, sigma0, coordinates and sigmas (measured: 0.4 um, sigma 0.02 %)."""
    imported = screened_gama_import(SUITE / "tst-tetrahedron-3-gon-stripped.gkf")
    assert imported.log.datum_axes == {"1": "z", "2": "xyz"}
    solution = solve(imported.log)
    assert solution.built.datum_defect == ["z translation"]
    gama = read_results(SUITE / "tst-tetrahedron-3-gon-stripped.xml")
    dof, sigma0 = dof_and_sigma0(solution)
    r = {"dof": dof, "gama_dof": gama["dof"], "sigma0": sigma0, "gama_sigma0": gama["sigma0"]}
    assert agrees(r | compare(solution, gama)), r


def test_tetrahedron_2_differs_from_gama_by_its_single_iteration() -> None:
    """Gama stops tst-tetrahedron-2 after one linearisation ("Number of linearization iterations: 1"
    in its text output; -1 takes 5): its v'Pv 962.5 (29 x 5.76118^2) is above the converged minimum
    960.5 here (29 x 5.75513^2), a minimum no adjustment of the same model goes below (the same model
    agrees to 2e-5 in sigma0 on -1, -3-deg, -3-gon).  Same dof; coordinates 0.39 mm and sigmas 0.36 %
    from Gama's one-step answer (measured); sigma0 0.105 % (the 0.1 % target missed for that reason)."""
    r = check("tst-tetrahedron-2")
    assert r["dof"] == r["gama_dof"] == 29
    assert r["coordinates_m"] < 1e-3 and r["sigma_rel"] < 0.01
    assert r["sigma0"] < r["gama_sigma0"] and math.isclose(r["sigma0"], r["gama_sigma0"], rel_tol=2e-3)
    assert any("left out, absolute term" in n and "height_difference 1 -> 2" in n for n in r["notes"])


def test_stalled_lm_without_the_convergence_check_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """The test above can fail: without ``converge`` the initial values come back."""
    monkeypatch.setattr(solve_module, "converge", lambda graph, values, *args: (values, 0))
    try:
        r, _ = _tetrahedron()
    except GraphError:
        return
    assert r["worst_m"] > 0.05


def main() -> None:
    print(f"{'network':28s} {'dof':>9s} {'sigma0':>21s} {'coord mm':>9s} {'sigma %':>8s}  result")
    for gkf in sorted((SUITE / "inputs").glob("*.gkf")):
        try:
            r = check(gkf.stem)
            line = (
                f"{r['dof']:4d}/{r['gama_dof']:<4d} {r['sigma0']:10.6g}/{r['gama_sigma0']:<10.6g} "
                f"{r['coordinates_m'] * 1e3:9.4f} {r['sigma_rel'] * 100:8.3f}  {'agrees' if agrees(r) else 'differs'}"
            )
        except (LogFormatError, GraphError) as exc:
            line = f"refused: {str(exc).split(': ', 1)[-1][:90]}"
        print(f"{gkf.stem:28s} {line}")


if __name__ == "__main__":
    main()
