"""Variance component estimation (cpsgraph/estimation/variance_components.py): Förstner's iterated
estimator finds the observation group a Monte Carlo makes too noisy; its identities at the logged
weights; its fixed point survives a re-solve; GNU Gama's zoltan network beside Gama's σ0."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cpsgraph
from cpsgraph.campaign.log import write_log
from cpsgraph.estimation.adjusted import AdjustedSolution, solve_adjusted
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust, design
from cpsgraph.estimation.solve import solve_built
from cpsgraph.estimation.variance_components import (
    _group_statistics,
    estimate_variance_components,
    one_step_from_adjustment,
    reweighted_log,
    row_labels,
)
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies import variance_components as study
from cpsgraph.studies.variance_components import GROUPS, noisier, study_scenario

REPO = Path(__file__).resolve().parents[1]
GAMA = Path(__file__).parent / "data" / "gama"


@pytest.fixture(scope="module")
def noisy_elevations():
    """A seven-child log whose elevations are twice as noisy as logged."""
    campaign = simulate(study_scenario(11), seed=1000)
    return noisier(campaign.log, GROUPS.index("elevation"), 2.0, np.random.default_rng(1))


def test_monte_carlo_finds_the_noisy_group() -> None:
    """8 trials, elevations 2x their logged sigma: median σ factor 2 within 10 % (measured over
    100 trials in docs/quality_control.md: 1.967), ranges and azimuths near 1.  Without the extra
    noise the elevations' factor is near 1 and the first assertion fails."""
    config = study_scenario(11)
    factors = []
    for trial in range(8):
        campaign = simulate(config, seed=2000 + trial)
        log = noisier(campaign.log, GROUPS.index("elevation"), 2.0, np.random.default_rng(trial))
        built = build_graph(log)
        # 1e-3: the factors to 0.1 %, far inside the band, in half the iterations of the default
        vc = estimate_variance_components(built, solve_built(built).values, tolerance=1e-3)
        factors.append([vc.factor(g) for g in GROUPS])
    median = dict(zip(GROUPS, np.median(np.sqrt(factors), axis=0), strict=True))
    assert median["elevation"] == pytest.approx(2.0, rel=0.10), median
    assert median["range"] == pytest.approx(1.0, abs=0.2), median
    assert median["azimuth"] == pytest.approx(1.0, abs=0.4), median  # redundancy ~30 of 170: a wide spread


def test_group_without_redundancy_is_held_not_cycled() -> None:
    """Range-noisy trial seed 1000 (the study's trial 0): the azimuths' factor creeps towards 0 and
    their redundancy below 1 at iteration 29.  The rule that re-decided estimability every iteration
    reset it to 1 eleven times and hit a 300-iteration cap (measured); held at 1 for good, the
    estimate converges, reports the azimuths not estimable, and still finds the noisy ranges."""
    vc = study.trial(study_scenario(11), "range", 2.0, seed=1000)
    assert vc.converged and vc.iterations < 100, vc.iterations
    azimuth = next(g for g in vc.groups if g.group == "azimuth")
    assert not azimuth.estimated and azimuth.factor == 1.0
    assert azimuth.held_at_redundancy is not None and azimuth.held_at_redundancy < 1.0
    assert azimuth.status == f"not estimable: redundancy {azimuth.held_at_redundancy:.3f}"
    assert azimuth.summary()["status"] == azimuth.status
    assert vc.factor("range") == pytest.approx(4.0, rel=0.25)  # 2x noisier: σ² 4 in expectation
    for g in vc.groups:
        if g.estimated:
            assert g.status == "estimated"
            assert g.vtpv / g.factor == pytest.approx(g.redundancy, rel=1e-2)  # the fixed point: σ0_k = 1


def test_one_step_identities_at_the_logged_weights(noisy_elevations) -> None:
    """At factors 1 the groups' v_kᵀP_kv_k add up to the shots' part of vᵀPv (the rest, 0.0016 of 252
    here, sits on the level pins, constraints no group holds) and their redundancies to the dof (pins
    have r = 0); the adjustment's one-step estimate is the same as the linearised design's."""
    built = build_graph(noisy_elevations)
    values = solve_built(built).values
    adjustment = adjust(built, values)
    D = design(built, values)
    labels = row_labels(built, D)
    redundancy, vtpv, _ = _group_statistics(built, D, labels, dict.fromkeys(GROUPS, 1.0))
    shots = sum((c.residual / c.sigma) ** 2 for c in adjustment.components)
    assert sum(vtpv.values()) == pytest.approx(shots, rel=1e-9)
    assert adjustment.vtpv - shots == pytest.approx(float(D.e[D.tight] @ D.e[D.tight]), rel=1e-6)
    assert sum(redundancy.values()) == pytest.approx(adjustment.dof, abs=1e-6)
    one = one_step_from_adjustment(adjustment, noisy_elevations)
    for g in one.groups:
        assert g.factor == pytest.approx(vtpv[g.group] / redundancy[g.group], rel=1e-6)


def test_fixed_point_survives_the_resolve(noisy_elevations) -> None:
    """--vce: the log re-solved with its sigmas scaled by the estimated factors gives factors of 1
    (the linearised iteration and the non-linear re-solve agree), and σ0 of 1."""
    solution = solve_adjusted(noisy_elevations, vce=True)
    vc = solution.variance_components
    assert vc is not None and vc.converged and vc.reweighted
    assert vc.factor("elevation") > 2.0  # a 2x noisier group (σ² = 4 in expectation; one log)
    for g in vc.after:
        assert g.factor == pytest.approx(1.0, abs=1e-3), g
    assert solution.adjustment is not None
    assert solution.adjustment.sigma0 == pytest.approx(1.0, abs=1e-3)
    # reweighted_log scales exactly the estimated groups' sigmas by their sigma factor
    scaled = reweighted_log(noisy_elevations, vc)
    for k, name in enumerate(GROUPS):
        ratio = scaled.shot_sigmas_rae[:, k] / noisy_elevations.shot_sigmas_rae[:, k]
        assert np.allclose(ratio, np.sqrt(vc.factor(name)), rtol=1e-12)


def test_python_solution_carries_the_adjustment(noisy_elevations) -> None:
    """cpsgraph.solve(log) is unchanged; quality=True gives a Solution with the adjustment (the same
    σ0, dof and w as adjust()) and the variance components."""
    plain = cpsgraph.solve(noisy_elevations)
    assert type(plain) is cpsgraph.Solution
    adjusted = cpsgraph.solve(noisy_elevations, quality=True)
    assert isinstance(adjusted, cpsgraph.Solution) and isinstance(adjusted, AdjustedSolution)
    reference = adjust(plain.built, plain.values)
    a = adjusted.adjustment
    assert a is not None and a.dof == reference.dof
    assert a.sigma0 == pytest.approx(reference.sigma0, rel=1e-6)
    assert [c.w for c in a.components] == pytest.approx([c.w for c in reference.components], rel=1e-5, abs=1e-6)
    assert adjusted.variance_components is not None
    again = cpsgraph.adjust_solution(plain, iterate_vce=True)
    assert again.variance_components.converged
    assert np.allclose(again.position(plain.stations[-1]), plain.position(plain.stations[-1]))


@pytest.mark.skipif(not (GAMA / "zoltan-test_3d_dms.gkf").is_file(), reason="needs GNU Gama's test data")
def test_gama_zoltan_groups_beside_gamas_sigma0() -> None:
    """Gama's zoltan-test_3d_dms: σ0 20.29 (its XML).  The one-step groups add up to Gama's vᵀPv
    (σ0² dof); the iterated factors (docs/quality_control.md) converge, each group at σ0 = 1 then."""
    from test_quality_gama import gama_summary

    from cpsgraph.estimation.screening import screened_gama_import

    dof, sigma0 = gama_summary()
    log = screened_gama_import(GAMA / "zoltan-test_3d_dms.gkf").log
    built = build_graph(log)
    values = solve_built(built).values
    adjustment = adjust(built, values)
    one = one_step_from_adjustment(adjustment, log)
    # shots to Gama's fixed points are groups of their own ("landmark ..."): control, not new points
    assert {g.group.removeprefix("landmark ") for g in one.groups} == {"range", "azimuth", "elevation"}
    assert sum(g.redundancy for g in one.groups) == pytest.approx(dof, abs=0.05)
    assert sum(g.vtpv for g in one.groups) == pytest.approx(sigma0**2 * dof, rel=0.01)
    vc = estimate_variance_components(built, values, tolerance=1e-3)  # 35 iterations (5 s) at the default
    assert vc.converged
    assert vc.sigma0 == pytest.approx(sigma0, rel=0.01)
    for g in vc.groups:
        assert g.vtpv / g.factor == pytest.approx(g.redundancy, rel=1e-2)  # the fixed point: σ0_k = 1
    # measured at the default tolerance: zenith angles σ factor 45, directions 6.6 (to fixed points 9.5),
    # slope distances 0.88: the zenith angles' logged sigmas are what makes Gama's σ0 20
    assert vc.factor("elevation") > 10 * max(vc.factor("range"), vc.factor("azimuth"))


def test_cli_vce_summary_and_refusals(tmp_path: Path, monkeypatch, capsys) -> None:
    small = simulate(study_scenario(5), seed=7).log
    log_dir = write_log(small, tmp_path / "log")
    cli = [sys.executable, "-m", "cpsgraph.cli", "solve", str(log_dir)]
    done = subprocess.run([*cli, "--out", str(tmp_path / "sol"), "--vce"], capture_output=True, text=True, cwd=REPO)
    assert done.returncode in (0, 3), done.stderr
    summary = json.loads((tmp_path / "sol" / "summary.json").read_text())
    block = summary["variance_components"]
    assert block["reweighted"] is True and block["converged"] is True
    assert {g["group"] for g in block["groups"]} == set(GROUPS)
    for key in ("variance_factor", "sigma_factor", "sigma_apriori", "sigma_aposteriori", "redundancy", "n"):
        assert key in block["groups"][0]
    assert "Variance components" in (tmp_path / "sol" / "report.html").read_text()
    from cpsgraph.cli import main  # in-process: a second interpreter costs 2 s here

    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["cpsgraph", *cli[3:], "--out", str(tmp_path / "r"), "--vce", "--robust", "huber"])
    with pytest.raises(SystemExit) as refused:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert refused.value.code == 2 and len(err) == 1 and "--vce" in err[0]
    assert not (tmp_path / "r").exists()
