"""Five places that knew only range, azimuth and elevation and went wrong for the horizontal
distance (issue 22), each checked against an independent count or the simulation's truth."""

from __future__ import annotations

import copy
import re
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph.campaign import kinds
from cpsgraph.cli import main
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.calibration import solve_with_calibration
from cpsgraph.estimation.snooping import observation_factor_ids, solve_with_quality_control
from cpsgraph.estimation.solve import solve_built
from cpsgraph.geometry import predict_shot
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.quality_control import inject, mdb_trial, qc_scenario

from helpers import with_hdist

NETWORK = Path(__file__).parent / "data" / "gama" / "gama-local.gkf"


@pytest.fixture(scope="module")
def campaign() -> SimulatedCampaign:
    return simulate(qc_scenario(11, n_stops=8))


def test_import_gama_counts_the_horizontal_distances(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Gama's own summary of gama-local: 46 directions + 23 distances = 69 observations (46 before)."""
    argv = sys.argv
    sys.argv = ["cpsgraph", "import", "gama", str(NETWORK), "--out", str(tmp_path / "log")]
    try:
        main()
    except SystemExit as exc:
        assert exc.code in (0, None)
    finally:
        sys.argv = argv
    out = capsys.readouterr().out
    assert "12 points, 69 observations" in " ".join(out.split()), out


def test_swap_acceptance_removes_both_shots_horizontal_distances(campaign) -> None:
    """ "Both shots removed" means every observation of the two shots: q = 2 x 4 (range, azimuth,
    elevation, horizontal distance), not 6; the undone swap gives the clean log's solution."""
    log = with_hdist(campaign)
    clean = solve_built(build_graph(log))
    injected = inject(campaign, "swap", np.random.default_rng(5))
    swapped = copy.deepcopy(log)
    swapped.shot_target = list(injected.log.shot_target)  # the same two names exchanged
    snooped = solve_with_quality_control(build_graph(swapped), snoop=True)
    (hypothesis,) = snooped.adjustment.hypotheses
    assert hypothesis["kind"] == "swap"
    assert hypothesis["q"] == 8
    assert snooped.adjustment.global_test.passed
    for name in clean.stations:
        np.testing.assert_allclose(snooped.solution.position(name), clean.position(name), atol=1e-6)


def test_gnc_may_reject_horizontal_distances_of_complete_shots(campaign) -> None:
    """GNC's known inliers are the priors, prism/setup ties and pins only: a horizontal distance of a
    complete shot (its own factor beside the shot's) is an observation GNC may reject (rejected in
    tests/test_gnc.py)."""
    built = build_graph(with_hdist(campaign))
    separate = [i for (i, _), f in built.part_factor_index.items() if built.shot_factor_index[i] != f]
    assert len(separate) == built.log.n_shots  # every shot complete: each hd is a factor of its own
    observations = observation_factor_ids(built)
    assert set(built.part_factor_index.values()) <= observations
    assert observations == set(built.shot_factor_index.values()) | set(built.part_factor_index.values())


def test_mdb_trial_biases_a_horizontal_distance() -> None:
    """A bias of 4 MDB on a horizontal distance (the trial's random pick at seed 4, format 2 log):
    detected, and the component it names is the horizontal distance (an index past shots_rae before)."""
    result = mdb_trial(4, 4.0, n_stops=6, prepare=with_hdist)
    assert result["component"] == "hdistance"
    assert result["detected"]


def test_calibration_keeps_horizontal_distances_and_target_heights(campaign) -> None:
    """The calibrated solve is build_graph's graph: the horizontal distances see the prism constant
    too (its sigma shrinks with them: they were left out before), and a target height is a prism
    above the point, not the point (1.5 m off before)."""
    k_true = 0.004  # a prism constant: + k on every slope distance, + k cos(el) on every reduced hd
    plain = copy.deepcopy(campaign.log)
    plain.shots_rae[:, 0] += k_true
    log = with_hdist(campaign)
    log.shots_rae[:, 0] += k_true
    log.shot_parts["hdistance"][:, 0] += k_true * np.cos(log.shots_rae[:, 2])
    cal, without_hd = solve_with_calibration(log), solve_with_calibration(plain)
    sigma_k = float(np.sqrt(cal.calibration_covariance[0, 0]))
    assert abs(cal.calibration[0] - k_true) < 4 * sigma_k
    assert sigma_k < 0.9 * float(np.sqrt(without_hd.calibration_covariance[0, 0]))
    # target heights: 1.5 m prisms, the shots simulated to them (the log's own noise kept)
    tall = copy.deepcopy(campaign.log)
    tall.shot_target_height_m = np.full(tall.n_shots, 1.5)
    up = np.array([0.0, 0.0, 1.5])
    for i, (s, t) in enumerate(zip(tall.shot_station, tall.shot_target, strict=True)):
        T, p = campaign.T_world_station[s], campaign.p_world_point[t]
        noise = tall.shots_rae[i] - _level_shot(T, p)
        tall.shots_rae[i] = _level_shot(T, p + up) + noise
    cal = solve_with_calibration(tall)
    for t in set(tall.shot_target):
        error_m = np.asarray(cal.values.atPoint3(cal.keys[t])) - campaign.p_world_point[t]
        assert np.linalg.norm(error_m) < 0.05, t


def _level_shot(T: gtsam.Pose3, p: np.ndarray) -> np.ndarray:
    return predict_shot(T.translation(), T.rotation().yaw(), p)


# Names of the arrays that hold observed values (NaN: not measured) in the product's code.
_OBSERVED = re.compile(
    r"(np|math)\.(isnan|isfinite)\((?P<arg>[^()]*(shots_rae|hdist|\brae\b|offsets|azimuth|sights\.z|\bz\b|\bz\[|"
    r"\bel\b|\baz\b|\br\b|\bhd\b|\bs\b|measured|observed)[^()]*)\)"
)


def test_not_measured_is_read_in_one_place() -> None:
    """"NaN means not measured" is campaign.kinds.measured / is_measured: no other module tests an
    observed value for NaN itself (it did in 11 places, each a chance to read NaN differently)."""
    root = Path(__file__).resolve().parents[1] / "cpsgraph"
    found = [
        f"{path.relative_to(root)}:{n}: {line.strip()}"
        for path in sorted(root.rglob("*.py"))
        if path.relative_to(root).parts[0] != "sim" and path.name != "kinds.py"
        for n, line in enumerate(path.read_text().splitlines(), start=1)
        if _OBSERVED.search(line)
    ]
    assert found == [], "\n".join(found)
    assert kinds.measured(np.array([1.0, kinds.NOT_MEASURED])).tolist() == [True, False]
    assert not kinds.is_measured(kinds.NOT_MEASURED) and kinds.is_measured(0.0)
