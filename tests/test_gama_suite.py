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

import gtsam
import numpy as np
import pytest
from gama_tools import (
    compare,
    dof_and_sigma0,
    gama_approximate_coordinates,
    read_results,
    run_gama_local,
    with_approximate_coordinates,
)

from cpsgraph import GraphError, LogFormatError, solve
from cpsgraph.campaign.gama import import_gama
from cpsgraph.campaign.gama_export import export_gama
from cpsgraph.estimation import factors
from cpsgraph.estimation import solve as solve_module
from cpsgraph.estimation.screening import screened_gama_import

CC = math.pi / 2e6  # 1 cc = 1e-4 gon, in rad
SUITE = Path(__file__).parent / "data" / "gama" / "suite"
AGREE = [
    "gama-local",
    "gama-local-deprecated",
    "gama-local-nop",
    "gama-local-par",
    "xml-gama-local-example",
    # Gama's approximate coordinates (estimation/gama_approximate.py): 49 placed from 33 and 69 at once,
    # its observations then gross (tol-abs), 49 singular and dropped
    "alex-2015-05-17",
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
    # 2: its direction 2 -> 1 sits on a tie of GTSAM's Unit3 tangent basis (factors.BASIS_TIE_GAP)
    "tst-tetrahedron-2",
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


def test_alex_places_49_from_33_and_69_and_leaves_it_out_as_gama_does() -> None:
    """Gama places 49 from all its observations to placed points at once (33, and fixed 69 whose data
    disagree by metres): tol-abs then leaves out six of them, and 49, left with one direction of its
    own set, is singular and dropped with it.  Gama's list (its text output): 33 -> 49 direction and
    distance, 49 -> 33 distance, 49 -> 69 direction and distance, 69 -> 49 direction.  Here the same but
    49 -> 33's direction instead of 49 -> 69's (which of the two of 49's set is gross depends on the
    orientation's tie-break at 49's place, 13 m from Gama's: angle pairs are not used); either way both
    go, with 49.  Before, 49 was placed from 33 alone and fixed 69 lost every observation (dof 2)."""
    r = check("alex-2015-05-17")
    assert agrees(r), r
    gross = [n.split(" (obs")[0] for n in r["notes"] if "left out, absolute term" in n]
    expected = [
        "direction 33 -> 49",
        "distance 33 -> 49",
        "distance 49 -> 33",
        "distance 49 -> 69",
        "direction 69 -> 49",
    ]
    assert len(gross) == 6 and set(expected) <= set(gross), gross
    assert "point 49: left out, the observations left cannot determine its x, y (Gama: singular)" in r["notes"]
    assert not any(n.startswith("point 69: left out") for n in r["notes"])


def test_approximate_coordinates_are_gamas(tmp_path: Path) -> None:
    """The points alex-2015-05-17's file gives no coordinates for (3, 4, 33), placed by Gama's rule,
    against gama-local's own approximate coordinates (its text output, no iteration): to 5 um (it
    prints 0.01 mm).  triangle-1's one point likewise."""
    from cpsgraph.campaign.gama import import_gama
    from cpsgraph.estimation.gama_approximate import approximate_xy
    from cpsgraph.estimation.screening import given_xy

    for name, points in (("alex-2015-05-17", ["3", "4", "33"]), ("triangle-1", None)):
        gkf = SUITE / "inputs" / f"{name}.gkf"
        gama = gama_approximate_coordinates(gkf, tmp_path / f"{name}.txt")
        imported = import_gama(gkf)
        xy, _ = approximate_xy(imported.log, given_xy(imported.log))
        ax, ay = imported.axes_xy
        for point in points or [p for p in xy if p not in given_xy(imported.log)]:
            expected = gama[point]["x"] * ax + gama[point]["y"] * ay
            assert np.abs(xy[point] - expected).max() < 1e-5, (name, point, xy[point], expected)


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


def test_tetrahedron_2_leaves_out_the_blunder_and_agrees_with_gama() -> None:
    """Gama's 1500 m "blunder" dh is left out by tol-abs as Gama does; the rest agrees (measured:
    5 um, sigma 0.005 %, sigma0 2e-5).  It was 0.105 % off, read as Gama stopping after one
    iteration; it was the Unit3 basis tie below (Gama is at its fixed point: the next test)."""
    r = check("tst-tetrahedron-2")
    assert agrees(r), r
    assert any("left out, absolute term" in n and "height_difference 1 -> 2" in n for n in r["notes"])


def test_tetrahedron_2_gama_is_at_its_fixed_point(tmp_path: Path) -> None:
    """gama-local re-run from its own adjusted coordinates (as approximate ones) gives the same
    v'Pv: its "1 linearization iteration" result is converged, the published one is the reference."""
    gkf = (SUITE / "inputs" / "tst-tetrahedron-2.gkf").read_text()
    first = run_gama_local(SUITE / "inputs" / "tst-tetrahedron-2.gkf", tmp_path / "first.xml")
    again = tmp_path / "again.gkf"
    again.write_text(with_approximate_coordinates(gkf, tmp_path / "first.xml"))
    second = run_gama_local(again, tmp_path / "again.xml")
    assert second["sigma0"] == pytest.approx(first["sigma0"], rel=1e-9)
    assert second["dof"] == first["dof"] == 29


def test_a_bearing_on_a_unit3_basis_tie_keeps_its_own_sigmas(monkeypatch: pytest.MonkeyPatch) -> None:
    """tst-tetrahedron-2's direction 2 -> 1 (199.999759 gon) and zenith angle (100.001167 gon): the
    measured and the adjusted bearing pick different first axes of GTSAM's Unit3 basis, whose C++
    factor gives its error in the predicted bearing's basis.  The whitened error must still be
    (d_az / 5.1 cc)^2 + (d_el / 7.3 cc)^2; it was 3.34 where this is 5.78 (the sigmas swapped)."""
    measured = np.array([math.nan, -3.14158887, -1.83311931e-05])
    sigmas = np.array([math.nan, 5.1 * CC, 7.3 * CC])
    local = np.array([-3000.00919, 0.0447294, -0.0351303])  # Gama's point 1 seen from the level pose at 2
    az, el = math.atan2(local[1], local[0]), math.atan2(local[2], math.hypot(local[0], local[1]))
    d_az, d_el = math.remainder(az - measured[1], 2 * math.pi), el - measured[2]
    expected = (d_az / sigmas[1]) ** 2 + (d_el / sigmas[2]) ** 2

    def whitened(factor: gtsam.NonlinearFactor) -> float:
        values = gtsam.Values()
        values.insert(1, gtsam.Pose3())
        values.insert(2, local)
        return 2.0 * factor.error(values)

    shot = np.array([3000.0092, *measured[1:]])
    shot_sigmas = np.array([6.2e-3, *sigmas[1:]])
    range_term = ((np.linalg.norm(local) - shot[0]) / shot_sigmas[0]) ** 2
    assert whitened(factors.fast_partial_shot_factor(1, 2, measured, sigmas)) == pytest.approx(expected, rel=1e-6)
    full = factors.level_shot_factors([1], [2], shot[None], shot_sigmas[None])[0]
    assert whitened(full) == pytest.approx(expected + range_term, rel=1e-6)
    monkeypatch.setattr(factors, "BASIS_TIE_GAP", 0.0)  # the C++ factor everywhere: the sigmas swap
    assert whitened(factors.fast_partial_shot_factor(1, 2, measured, sigmas)) < 0.7 * expected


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


@pytest.mark.parametrize("name", ["azimuth-angle", "fixed-constrained", "skorepa-dusek"])
def test_raw_import_of_a_2d_network_exports_no_nan_coordinate(name: str) -> None:
    """A 2-D network's points have no z: the export leaves the attribute out (``z="nan"`` was written,
    which gama-local refuses), and every x, y the file gave survives the round trip."""
    gkf = SUITE / "inputs" / f"{name}.gkf"
    log = import_gama(gkf).log
    points = export_gama(log, gkf).getroot().iter("point")
    written = {p.get("id"): p.attrib for p in points}
    assert not [i for i, a in written.items() if any(v.lower() == "nan" for v in a.values())]
    for name_, entry in log.control.items():
        assert float(written[name_]["x"]) == entry.xyz_m[0] and float(written[name_]["y"]) == entry.xyz_m[1]
        assert ("z" in written[name_]) == (not np.isnan(entry.xyz_m[2]))
