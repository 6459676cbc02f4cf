"""``--heights gama``: slope distances and zenith angles reduced to the marks as gama-local does,
against Gama's published output of zoltan-test_3d_dms (tests/data/gama, GPL-3 notice there).

Why the two height models differ (measured, docs/campaign_log.md): this network's zenith angles have
residuals up to 70 sigma, and an elevation's sensitivity to the horizontal position (-sin(el) / s) is
evaluated along the instrument-to-reflector line by the exact model but along the mark-to-mark line by
Gama's reduced one; 0.1 m of height difference changes it by ~8 % on the 130-200 m sights of the
1005-1013 traverse, and with 70-sigma residuals that moves 1013-1015 east by ~1 mm."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import gtsam
import numpy as np
import pytest
from test_gama import DATA, NETWORK, NS, gama_results

from cpsgraph import LogFormatError, read_log, solve
from cpsgraph.campaign.gama import import_gama
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.screening import screened_gama_import
from cpsgraph.estimation.solve import lm_params

NS_IN = "{http://www.gnu.org/software/gama/gama-local}"


@pytest.fixture(scope="module")
def reduced():
    return screened_gama_import(NETWORK, heights="gama")


@pytest.fixture(scope="module")
def solution(reduced):
    return solve(reduced.log)


def published_reduced_values() -> dict[tuple[int, int], float]:
    """(obs set, element) -> Gama's reduced value (<obs>: m, or gon for zenith angles)."""
    root = ET.parse(NETWORK).getroot()
    elements = [(k, n) for k, obs in enumerate(root.iter(NS_IN + "obs"), start=1) for n, _ in enumerate(obs, start=1)]
    elements = [e for e in elements if e not in {(20, 5), (33, 3)}]  # the two zenith angles Gama leaves out
    listed = list(ET.parse(DATA / "zoltan-test_3d_dms.xml").getroot().find(f"{NS}observations"))
    return {e: float(o.find(f"{NS}obs").text) for e, o in zip(elements, listed, strict=True)}


def test_our_reduction_gives_gamas_reduced_observations() -> None:
    """Every slope distance and zenith angle reduced by the importer equals the value Gama adjusted."""
    gama = published_reduced_values()
    imported = import_gama(NETWORK, heights="gama")
    assert not np.any(imported.log.shot_target_height_m)
    assert not any(imported.log.station_instrument_height_m.values())
    worst = {0: 0.0, 2: 0.0}
    count = {0: 0, 2: 0}
    for i, labels in enumerate(imported.labels):
        for k in (0, 2):
            found = re.search(r"obs set (\d+), element (\d+)", labels[k])
            key = found and tuple(int(g) for g in found.groups())
            if key not in gama:
                continue
            ours = imported.log.shots_rae[i, k]
            theirs = gama[key] if k == 0 else math.pi / 2 - gama[key] * math.pi / 200
            worst[k] = max(worst[k], abs(ours - theirs))
            count[k] += 1
    assert count == {0: 59, 2: 57}
    assert worst[0] < 1e-6  # m; measured 0.3 um
    assert worst[2] < 1e-3 * math.pi / 2e6  # 1e-3 cc; measured < 1e-4 cc


def test_reduced_network_gives_gamas_coordinates_sigmas_dof_and_sigma0(reduced, solution) -> None:
    gama = gama_results()
    assert [n.split(" (")[0] for n in reduced.notes if n.startswith("z-angle")] == [
        "z-angle 04-1057/1 -> 04-1057",
        "z-angle 1003 -> 04-1125",
    ]
    worst_m = max(float(np.abs(solution.position(n) - gama["enu"][n]).max()) for n in gama["names"])
    worst_sigma = max(
        float(np.abs(np.sqrt(np.diag(solution.covariance(n))) / gama["sigma_enu"][n] - 1).max()) for n in gama["names"]
    )
    a = adjust(solution.built, solution.values)
    assert worst_m < 1e-3  # the goal; measured 6.5 um (exact heights: 1.17 mm, tests/test_gama.py)
    assert worst_sigma < 0.02  # measured 0.004 %
    assert a.dof == gama["dof"] == 153
    assert a.sigma0 == pytest.approx(gama["sigma0"], rel=0.01)  # measured 20.2949 against 20.2948


def test_lm_at_its_cap_is_polished_by_gauss_newton(solution) -> None:
    """Levenberg-Marquardt alone stops at its 100-iteration cap 0.21 mm from Gama's coordinates (creeping along
    a flat valley of this sigma0-20 network); the solve continues with Gauss-Newton (QR) from there and reaches
    them to 0.01 mm, with a lower graph error."""
    built = solution.built
    lm = gtsam.LevenbergMarquardtOptimizer(built.graph, built.initial, lm_params())
    lm_values = lm.optimize()
    assert lm.iterations() == lm_params().getMaxIterations()
    gama = gama_results()

    def worst(values: gtsam.Values) -> float:
        return max(float(np.abs(values.atPoint3(built.keys[n]) - gama["enu"][n]).max()) for n in gama["names"])

    assert worst(lm_values) > 1e-4  # measured 0.21 mm: LM alone does not get there
    assert worst(solution.values) < 2e-5  # measured 6.5 um
    assert solution.iterations == lm.iterations() and solution.newton_steps > 0  # the convergence check's steps
    assert built.graph.error(solution.values) < built.graph.error(lm_values)


def test_reduced_w_of_distances_match_gama(reduced, solution) -> None:
    """With Gama's reduction the distance between the fixed points 04-1057/1 and 04-1057 (reduced
    with its own left-out zenith angle, as Gama does) gets Gama's w too (0.97 apart with exact heights)."""
    from test_gama import gama_observations

    a = adjust(solution.built, solution.values)
    gama = gama_observations()
    index = {"range": 0, "azimuth": 1, "elevation": 2}
    dw = []
    for c in a.components:
        label = reduced.labels[c.shot][index[c.component]]
        key = tuple(int(g) for g in re.search(r"obs set (\d+), element (\d+)", label).groups())
        dw.append(abs(abs(c.w) - gama[key][2]))
    assert len(dw) == 249
    assert max(dw) < 0.03, f"largest |w| difference {max(dw):.3f}"  # measured 0.011 (exact heights: 0.97)


def test_cli_heights_gama_writes_the_reduced_log(tmp_path, solution) -> None:
    out = tmp_path / "zoltan"
    command = [sys.executable, "-m", "cpsgraph.cli", "import", "gama", str(NETWORK), "--out", str(out)]
    result = subprocess.run([*command, "--heights", "gama"], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    again = solve(read_log(out))
    for name in ("1001", "1014", "1021"):
        assert np.abs(again.position(name) - solution.position(name)).max() < 1e-6
    bad = subprocess.run(
        [*command[:-1], str(tmp_path / "other"), "--heights", "level"], capture_output=True, text=True, check=False
    )
    assert bad.returncode == 2 and "--heights must be exact or gama" in bad.stderr
    assert not (tmp_path / "other").exists()


def test_an_unpaired_reduced_component_is_refused(tmp_path) -> None:
    text = (
        "<gama-local><network><points-observations distance-stdev='5'>"
        "<point id='A' x='0' y='0' z='0' fix='xyz'/><point id='B' adj='xyz'/>"
        "<obs from='A'><direction to='B' val='0' stdev='10'/>"
        "<s-distance to='B' val='100' from_dh='1.5' to_dh='1.2'/></obs>"
        "</points-observations></network></gama-local>"
    )
    path = tmp_path / "unpaired.gkf"
    path.write_text(text)
    with pytest.raises(LogFormatError, match="no partner: use --heights exact"):
        import_gama(path, heights="gama")
    assert import_gama(path).log.n_shots == 1  # the exact model needs no partner
