"""Back-projection on the long route with the compare configs' 360-degree landmark prisms.

With one fixed corner cube per landmark (60 deg acceptance) the long route's landmarks are seen from
few stops and back-projection ended worse than CPS alone (experiments/landmark_reflectors.md); with
the 360-degree prisms of the configs every stop in sight shoots them and back-projection must bound
the error well below CPS's on the same campaign (simulation ground truth)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cpsgraph.studies.compare import load_compare
from cpsgraph.studies.landmark_reflectors import ReflectorJob, cell, reflector_trial, with_reflector

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture(scope="module")
def long_dense():
    return load_compare(EXPERIMENTS / "compare_long_dense.yaml")


def test_the_compare_configs_carry_360_degree_landmark_prisms() -> None:
    for path in sorted([*EXPERIMENTS.glob("compare_*.yaml"), *EXPERIMENTS.glob("diagnose_*.yaml")]):
        loaded = load_compare(path)
        assert loaded.mapping.scenario.landmarks, path
        assert {lm.reflector for lm in loaded.mapping.scenario.landmarks} == {"prism_360"}, path
        if path.name.startswith("compare_"):  # diagnose_*.yaml may switch the error sources off
            assert loaded.mapping.scenario.errors.prism_360.centring_m == pytest.approx(0.002), path


def test_back_projection_with_360_degree_prisms_beats_cps_on_the_long_route(long_dense) -> None:
    scenario = long_dense.mapping.scenario
    records = [reflector_trial(ReflectorJob(scenario, long_dense.scene, long_dense.terrain, s)) for s in (0, 1)]
    stats = cell(records)
    assert stats["no_return_mean"] == 0 and stats["landmark_shots_mean"] > 40
    assert stats["bp_better_share"] == 1.0
    assert stats["bp_rms_percent"] < 0.2 * stats["cps_rms_percent"]
    # The same campaigns with corner cubes lose the stops that see a landmark too far off its axis.
    cubes = reflector_trial(
        ReflectorJob(with_reflector(scenario, "corner_cube", 0.0), long_dense.scene, long_dense.terrain, 0)
    )
    assert cubes["landmark_no_return"] > 0 and cubes["landmark_shots"] < records[0]["landmark_shots"]


def test_360_degree_landmarks_are_not_corrected_as_single_corner_cubes() -> None:
    """The crew's budget names the ring prisms it installed; their shots get no corner-cube offset (a
    ring returns from every direction), while the children's corner cubes still do.  Without that
    record the ring landmarks were corrected as fixed cubes seen far off their axis (cm-level, found by
    test_compare: back-projection then ended 2x worse than CPS alone)."""
    from cpsgraph.estimation.budget import corner_cube_corrections
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate

    small = load_compare(Path(__file__).resolve().parent / "data" / "compare_small.yaml")
    raycaster = SceneRaycaster.shared(small.scene, small.terrain)
    campaign = simulate(small.mapping.scenario, line_of_sight=raycaster.line_of_sight, seed=0)
    cc = campaign.log.settings.error_budget.corner_cube
    assert set(cc.ring_targets) == set(campaign.landmark_names) != set()
    xyz, _ = campaign.truth_geometry()
    ring = [t in set(cc.ring_targets) for t in campaign.log.shot_target]
    offsets = corner_cube_corrections(campaign.log, xyz, cc)
    assert any(ring) and not offsets[ring].any()
    assert abs(offsets[[not r for r in ring]]).max() > 1e-4  # the children's cubes are corrected
    as_cubes = corner_cube_corrections(campaign.log, xyz, cc.model_copy(update={"ring_targets": []}))
    assert abs(as_cubes[ring]).max() > 1e-3  # the record is what keeps them out (the test can fail)
