"""GNU Gama interchange: the zoltan-test_3d_dms network imported and solved against Gama's published
adjustment (tests/data/gama, GPL-3 notice there).  Gama's results are the independent source."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cpsgraph import GraphError, LogFormatError, read_log, solve
from cpsgraph.campaign.gama import import_gama
from cpsgraph.estimation.screening import screened_gama_import

DATA = Path(__file__).parent / "data" / "gama"
NETWORK = DATA / "zoltan-test_3d_dms.gkf"
NS = "{http://www.gnu.org/software/gama/gama-local-adjustment}"


def gama_results() -> dict:
    """Adjusted coordinates (ENU, m), their sigmas (ENU, m), dof and sigma0 from Gama's XML."""
    root = ET.parse(DATA / "zoltan-test_3d_dms.xml").getroot()
    adjusted = root.find(f"{NS}coordinates/{NS}adjusted")
    names = [p.find(f"{NS}id").text for p in adjusted]
    xyz = {p.find(f"{NS}id").text: [float(p.find(NS + c).text) for c in "xyz"] for p in adjusted}
    cov = root.find(f"{NS}coordinates/{NS}cov-mat")
    dim = int(cov.find(f"{NS}dim").text)
    band = int(cov.find(f"{NS}band").text)
    values = [float(f.text) for f in cov.findall(f"{NS}flt")]
    diagonal, k = [], 0
    for i in range(dim):  # upper band by rows: row i holds min(band, dim - 1 - i) + 1 values
        diagonal.append(values[k])
        k += min(band, dim - 1 - i) + 1
    sd = root.find(f"{NS}network-processing-summary/{NS}standard-deviation")
    equations = root.find(f"{NS}network-processing-summary/{NS}project-equations")
    out = {"names": names, "dof": int(equations.find(f"{NS}degrees-of-freedom").text)}
    out["sigma0"] = float(sd.find(f"{NS}aposteriori").text) / float(sd.find(f"{NS}apriori").text)
    # axes-xy="ne": Gama's x is north, y east -> ENU (y, x, z); covariance in mm^2
    out["enu"] = {n: np.array([xyz[n][1], xyz[n][0], xyz[n][2]]) for n in names}
    out["sigma_enu"] = {
        n: 1e-3 * np.sqrt(np.array(diagonal[3 * j : 3 * j + 3]))[[1, 0, 2]] for j, n in enumerate(names)
    }
    return out


@pytest.fixture(scope="module")
def imported():
    return screened_gama_import(NETWORK)


@pytest.fixture(scope="module")
def solution(imported):
    return solve(imported.log)


def test_import_leaves_out_what_gama_leaves_out(imported) -> None:
    notes = imported.notes
    assert len(notes) == 3
    assert any(n.startswith("point 504: height determined by no observation") for n in notes)
    zenith = sorted(n.split(" (")[0] for n in notes if n.startswith("z-angle"))
    assert zenith == ["z-angle 04-1057/1 -> 04-1057", "z-angle 1003 -> 04-1125"]  # Gama: 57 of 59 z-angles
    measured = imported.log.measured.sum(axis=0)
    assert measured.tolist() == [59, 133, 57]  # Gama's observations summary: s-dists, directions, z-angles


def test_adjusted_coordinates_and_sigmas_match_gama(solution) -> None:
    gama = gama_results()
    worst_m, worst_sigma = 0.0, 0.0
    for name in gama["names"]:
        worst_m = max(worst_m, float(np.abs(solution.position(name) - gama["enu"][name]).max()))
        sigma = np.sqrt(np.diag(solution.covariance(name)))
        worst_sigma = max(worst_sigma, float(np.abs(sigma / gama["sigma_enu"][name] - 1).max()))
    # measured: 1.17 mm (east of 1013-1015), sigma 0.21 %: the exact height model, not Gama's reduction
    # (--heights gama: 6.5 um, tests/test_gama_heights.py; why, docs/campaign_log.md)
    assert worst_m < 1.2e-3
    assert worst_sigma < 0.02


def test_dof_and_sigma0_match_gama(solution) -> None:
    """dof = equations - unknowns of the graph (ties and pins add as many equations as unknowns);
    sigma0 = sqrt(v'Pv / dof) with the logged sigmas as the a priori (Gama: a posteriori / a priori)."""
    gama = gama_results()
    graph, values = solution.built.graph, solution.values
    equations = sum(graph.at(i).dim() for i in range(graph.size()))
    unknowns = values.dim()
    dof = equations - unknowns
    assert dof == gama["dof"] == 153
    sigma0 = math.sqrt(2.0 * graph.error(values) / dof)
    assert sigma0 == pytest.approx(gama["sigma0"], rel=0.01)


def test_cli_import_writes_a_log_that_solves_the_same(tmp_path, solution) -> None:
    out = tmp_path / "zoltan"
    result = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "import", "gama", str(NETWORK), "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    notes = [line for line in result.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == 3
    again = solve(read_log(out))
    for name in ("1001", "1016", "1021"):
        assert np.abs(again.position(name) - solution.position(name)).max() < 1e-7


def test_the_held_height_of_504_changes_nothing(imported, solution) -> None:
    """504's height is held only because nothing determines it: any other value gives the same answer."""
    control = dict(imported.log.control)
    entry = control["504"]
    control["504"] = replace(entry, xyz_m=entry.xyz_m + np.array([0.0, 0.0, 500.0]))
    moved = solve(replace(imported.log, control=control))
    for name in ("1001", "1016", "1021"):
        assert np.abs(moved.position(name) - solution.position(name)).max() < 1e-6  # LM tolerance


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<gama-local><network axes-xy='nn'><points-observations/></network></gama-local>", "axes-xy='nn'"),
        ("<gama-local><network angles='up'><points-observations/></network></gama-local>", "angles='up'"),
        (
            "<gama-local><network><points-observations><obs from='A'><direction to='B' val='1-2'/></obs>"
            "</points-observations></network></gama-local>",
            "not a d-m-s angle",
        ),
        (
            "<gama-local><network><points-observations><obs from='A'><distance to='B' val='-10'/></obs>"
            "</points-observations></network></gama-local>",
            "val=-10.0 is not a positive distance",
        ),
        ("<gama-local><network><points-observations>", "not a readable gama-local XML file"),
    ],
)
def test_bad_network_gives_one_line(tmp_path, text: str, message: str) -> None:
    path = tmp_path / "bad.gkf"
    path.write_text(text)
    with pytest.raises(LogFormatError) as info:
        import_gama(path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_right_handed_axes_give_the_same_network(tmp_path, solution) -> None:
    """The same network written with axes-xy='en' and counter-clockwise directions solves the same."""
    text = NETWORK.read_text()
    import re

    def swap(match: re.Match) -> str:
        return f'x="{match.group(2)}" y="{match.group(1)}"'

    text = re.sub(r'x="([^"]+)" y="([^"]+)"', swap, text)
    text = text.replace('axes-xy="ne"', 'axes-xy="en" angles="right-handed"')

    def negate(match: re.Match) -> str:
        value = match.group(1)
        return f'<direction to= "{match.group(0).split(chr(34))[1]}" val= "-{value}"'

    text = re.sub(r'<direction to= "[^"]+" val= "([^"]+)"', negate, text)
    path = tmp_path / "en.gkf"
    path.write_text(text)
    mirrored = solve(screened_gama_import(path).log)
    for name in ("1001", "1016", "1021"):
        assert np.abs(mirrored.position(name) - solution.position(name)).max() < 1e-6


def test_solve_still_refuses_an_untied_network(tmp_path) -> None:
    text = NETWORK.read_text().replace('fix="xyz"', 'adj="xyz"').replace('fix="xy" adj="z"', 'adj="xyz"')
    path = tmp_path / "free.gkf"
    path.write_text(text)
    with pytest.raises((LogFormatError, GraphError)):
        solve(screened_gama_import(path).log)


def gama_observations() -> dict[tuple[int, int], tuple[str, float, float]]:
    """(obs set, element) -> (kind, qrr, |w|) of Gama's adjusted observations, listed in input order
    without the two zenith angles it left out."""
    ns_in = "{http://www.gnu.org/software/gama/gama-local}"
    root = ET.parse(NETWORK).getroot()
    elements = [(k, n) for k, obs in enumerate(root.iter(ns_in + "obs"), start=1) for n, _ in enumerate(obs, start=1)]
    elements = [e for e in elements if e not in {(20, 5), (33, 3)}]
    listed = list(ET.parse(DATA / "zoltan-test_3d_dms.xml").getroot().find(f"{NS}observations"))
    assert len(listed) == len(elements) == 249
    return {
        e: (o.tag.split("}")[1], float(o.find(f"{NS}qrr").text), float(o.find(f"{NS}std-residual").text))
        for e, o in zip(elements, listed, strict=True)
    }


def test_standardized_residuals_and_redundancy_match_gama(imported, solution) -> None:
    """Baarda's w of every component (quality control, a priori sigma) against Gama's std-residual;
    redundancy numbers of directions and zenith angles against Gama's qrr.  (Gama prints the qrr of
    slope distances a factor 4 = (sigma_apr / distance sigma)^2 smaller than its own w implies; its
    w of them agrees with ours.)"""
    import re

    from cpsgraph.estimation.quality import adjust

    adjustment = adjust(solution.built, solution.values)
    assert adjustment.dof == 153
    gama = gama_observations()
    index = {"range": 0, "azimuth": 1, "elevation": 2}
    dw, dq = [], []
    for c in adjustment.components:
        label = imported.labels[c.shot][index[c.component]]
        kind, qrr, w = gama[tuple(int(g) for g in re.search(r"obs set (\d+), element (\d+)", label).groups())]
        dw.append(abs(c.w) - w)
        if kind != "slope-distance":
            dq.append(c.redundancy - qrr)
    dw, dq = np.abs(dw), np.abs(dq)
    # measured: median |dw| 0.005, 95 % within 0.08; the largest, 0.97 of 32.9, is the distance between
    # the fixed points 04-1057/1 and 04-1057, which Gama reduces for heights with the zenith angle it
    # leaves out (tests/test_gama_heights.py: with --heights gama every |dw| is within 0.011)
    assert len(dw) == 249 and np.median(dw) < 0.01 and np.percentile(dw, 95) < 0.1 and dw.max() < 1.0
    assert len(dq) == 190 and np.percentile(dq, 95) < 0.01


def test_with_gamas_reduced_observations_the_coordinates_agree_to_a_quarter_mm(imported) -> None:
    """What limits the agreement: Gama reduces slope distances and zenith angles to the marks once,
    from approximate coordinates; we model instrument and target heights exactly.  Fed Gama's own
    reduced values (its <obs>, mark to mark, no heights), the same adjustment gives Gama's
    coordinates to 0.21 mm (against 1.17 mm with the observations as measured)."""
    import re

    ns_in = "{http://www.gnu.org/software/gama/gama-local}"
    root = ET.parse(NETWORK).getroot()
    elements = [(k, n) for k, obs in enumerate(root.iter(ns_in + "obs"), start=1) for n, _ in enumerate(obs, start=1)]
    elements = [e for e in elements if e not in {(20, 5), (33, 3)}]
    listed = list(ET.parse(DATA / "zoltan-test_3d_dms.xml").getroot().find(f"{NS}observations"))
    reduced_value = {e: float(o.find(f"{NS}obs").text) for e, o in zip(elements, listed, strict=True)}
    log = imported.log
    z = log.shots_rae.copy()
    for i in range(log.n_shots):
        for k in (0, 2):
            if not math.isnan(z[i, k]):
                key = tuple(int(g) for g in re.search(r"obs set (\d+), element (\d+)", imported.labels[i][k]).groups())
                z[i, k] = reduced_value[key] if k == 0 else math.pi / 2 - reduced_value[key] * math.pi / 200
    marks = replace(
        log,
        shots_rae=z,
        shot_target_height_m=np.zeros(log.n_shots),
        station_instrument_height_m=dict.fromkeys(log.station_tilt, 0.0),
    )
    solution = solve(marks)
    gama = gama_results()
    worst = max(float(np.abs(solution.position(n) - gama["enu"][n]).max()) for n in gama["names"])
    assert worst < 0.25e-3


def test_export_gama_round_trips_through_the_importer(tmp_path, imported, solution) -> None:
    """cpsgraph export gama writes gama-local XML that the importer reads back to the same network
    (and so Gama can cross-check any levelled log): same shots, same adjusted coordinates."""
    out = tmp_path / "zoltan-again.gkf"
    log_dir = tmp_path / "log"
    from cpsgraph.campaign.log import write_log

    write_log(imported.log, log_dir)
    result = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "export", "gama", str(log_dir), "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    again = screened_gama_import(out)
    assert again.log.n_shots == imported.log.n_shots and int(again.log.measured.sum()) == 249
    solved = solve(again.log)
    for name in gama_results()["names"]:
        assert np.abs(solved.position(name) - solution.position(name)).max() < 1e-6


def test_export_refuses_what_gama_cannot_hold(tmp_path) -> None:
    from cpsgraph.campaign.gama_export import export_gama
    from cpsgraph.sim.simulate import simulate

    from helpers import scenario

    log = simulate(scenario(n_stops=3)).log  # the first stop's control fixes a yaw: exported as azimuths
    assert b"<azimuth" in ET.tostring(export_gama(log, tmp_path / "x.gkf").getroot())
