"""Nothing computed twice around the quality control (issue 23): estimates.csv's sigmas are the
quality control's own elimination (no second factorisation by GTSAM), and after --snoop the relative
precision reuses the final adjustment's elimination.  Checked against GTSAM's own marginals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cpsgraph.estimation import factors
from cpsgraph.estimation import relative_precision as relative_module
from cpsgraph.estimation import solve as solve_module
from cpsgraph.estimation.adjusted import solve_adjusted
from cpsgraph.estimation.relative_precision import relative_precision, standard_pairs
from cpsgraph.estimation.variance_components import excluded_of
from cpsgraph.geometry import pose_covariance_to_world_xyz_yaw
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import THREE_CHILDREN

from helpers import scenario

BLUNDER_SHOT = 20  # a 0.5 m range blunder the DIA removes


@pytest.fixture(scope="module")
def log():  # noqa: ANN201
    return simulate(scenario(n_stops=15, children=THREE_CHILDREN, seed=5)).log


@pytest.fixture(scope="module")
def small():  # noqa: ANN201
    """A smaller network (the DIA and the M-estimator take many solves)."""
    return simulate(scenario(n_stops=6, children=THREE_CHILDREN, seed=5)).log


@pytest.fixture(scope="module")
def blundered(small):  # noqa: ANN001, ANN201
    """The smaller network with one range blunder."""
    shots = small.shots_rae.copy()
    shots[BLUNDER_SHOT, 0] += 0.5
    return replace(small, shots_rae=shots)


def _gtsam_world(solution) -> dict[str, np.ndarray]:  # noqa: ANN001
    """Every stop's and point's world covariance from GTSAM's own marginals of the solution's graph."""
    marginals = solve_module.batch_marginals(solution.built.graph, solution.values)
    out = {}
    for name in solution.stations + solution.points:
        key = solution.built.keys[name]
        S = np.asarray(marginals.marginalCovariance(key))
        out[name] = (
            pose_covariance_to_world_xyz_yaw(solution.values.atPose3(key), S) if solution.is_station(name) else S
        )
    return out


def _worst_relative(solution, reference: dict[str, np.ndarray]) -> float:  # noqa: ANN001
    """Largest difference of any covariance entry, relative to that covariance's largest variance."""
    return max(float(np.abs(solution.covariance(name) - C).max() / np.diag(C).max()) for name, C in reference.items())


def _no_gtsam_marginals(monkeypatch: pytest.MonkeyPatch) -> None:
    def refused(*_: object) -> None:
        raise AssertionError("GTSAM's marginals were computed a second time")

    monkeypatch.setattr(solve_module, "batch_marginals", refused)


def test_estimates_sigmas_are_the_eliminations_and_gtsams_marginals(log, monkeypatch) -> None:  # noqa: ANN001
    """The reference model (the quality control's shot rows are its linearisation): to 1e-9."""
    solution = solve_adjusted(log, "batch", "reference")
    assert solution.marginals_from_adjustment
    with monkeypatch.context() as patch:
        _no_gtsam_marginals(patch)
        solution.keep_marginals()
    solution.adjustment.linear = None  # what cpsgraph solve does before writing: the cache serves
    assert _worst_relative(solution, _gtsam_world(solution)) < 1e-9


def test_the_fast_models_difference_is_its_level_pin(log, monkeypatch) -> None:  # noqa: ANN001
    """The fast model's level pose is held level by a 1e-7 rad pin that GTSAM's shot factors still
    see through (factors.LEVEL_PIN_SIGMA_RAD: ~1e-5 of the marginal); the elimination's shot rows
    are the tilt-compensated model, which has no roll or pitch.  The difference shrinks with the
    pin's variance: 10x looser, about 100x larger."""
    differences = []
    for pin in (1e-7, 1e-6):
        monkeypatch.setattr(factors, "LEVEL_PIN_SIGMA_RAD", pin)
        solution = solve_adjusted(log, "batch", "fast")
        solution.keep_marginals()
        differences.append(_worst_relative(solution, _gtsam_world(solution)))
    assert differences[0] < 2e-5
    assert differences[1] > 50 * differences[0], differences


def test_isam2_reads_the_same_elimination(log, monkeypatch) -> None:  # noqa: ANN001
    batch = solve_adjusted(log, "batch", "reference")
    isam2 = solve_adjusted(log, "isam2", "reference")
    for name in batch.stations + batch.points:
        assert np.allclose(isam2.covariance(name), batch.covariance(name), rtol=1e-6, atol=1e-15), name


def test_a_robust_solution_keeps_gtsams_marginals_of_its_own_graph(small) -> None:  # noqa: ANN001
    """The robust graph weighs the shots by the M-estimator and the adjustment does not: no reuse."""
    solution = solve_adjusted(small, robust="huber")
    assert not solution.marginals_from_adjustment
    assert _worst_relative(solution, _gtsam_world(solution)) < 1e-12


def test_after_snooping_the_relative_precision_reuses_the_final_elimination(blundered, monkeypatch) -> None:  # noqa: ANN001
    solution = solve_adjusted(blundered, "batch", "reference", snoop=True)
    assert solution.adjustment.removed and solution.built is not solution.adjustment.linear.built
    excluded = excluded_of(solution.built, solution.adjustment)
    own = relative_precision(solution.built, solution.values, standard_pairs(solution.stations), excluded=excluded)
    calls: list[object] = []
    with monkeypatch.context() as patch:
        patch.setattr(relative_module, "design", lambda *a, **k: calls.append(a))  # not called when reused
        reused = solution.relative_precision()
    assert not calls
    for field in ("a95_m", "b95_m", "sigma_dz_m", "distance_m"):
        assert np.allclose(getattr(reused, field), getattr(own, field), rtol=1e-9, atol=0), field
    # and the adapted network's sigmas (the removed components gone) are GTSAM's of its graph
    assert _worst_relative(solution, _gtsam_world(solution)) < 1e-9
