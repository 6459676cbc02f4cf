"""A compare trial runs the stages of ``cpsgraph map``: its CPS, CPS+ICP and map-accuracy figures equal
what the pipeline gives on the same campaign written as a campaign folder and read back from the files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from cpsgraph.campaign.folder import CampaignInfo, MapDefaults, read_campaign
from cpsgraph.campaign.rig import RigConfig
from cpsgraph.io.campaign import CampaignWriter
from cpsgraph.pipeline import MapOptions, map_into, refine_stage, solve_stage
from cpsgraph.registration.calibration_file import calibration_file
from cpsgraph.registration.noise_model import IcpNoiseCalibration
from cpsgraph.studies.compare import load_compare
from cpsgraph.studies.compare_methods import Trial, TrialJob, run_trial

REPO = Path(__file__).resolve().parents[1]
SEED = 1003


def _calibration() -> IcpNoiseCalibration:
    """A stand-in ICP noise model (inflation 0.01 of Open3D's information): the identity under test does
    not depend on its value, and fitting one by simulation would cost the test most of its time."""
    nan = float("nan")
    return IcpNoiseCalibration("inflation", 0.01, np.eye(6) * 1e-6, nan, nan, nan, 0)


@pytest.fixture(scope="module")
def setting(tmp_path_factory: pytest.TempPathFactory) -> dict:
    data = yaml.safe_load((REPO / "tests" / "data" / "compare_small.yaml").read_text())
    data["experiment"] = str(REPO / "experiments" / "indoor_hall.yaml")
    data["overrides"]["scenario"]["route"]["n_stops"] = 5
    path = tmp_path_factory.mktemp("cfg") / "compare.yaml"
    path.write_text(yaml.safe_dump(data))
    loaded = load_compare(path)
    calibration = _calibration()
    job = TrialJob(
        loaded.mapping, loaded.scene, loaded.terrain, SEED, loaded.config.icp, calibration,
        ("cps", "cps_bp", "cps_icp", "dead_reckoning"),
        None,  # None: map accuracy on every raw point, as `cpsgraph map`
    )
    result = run_trial(job)
    # the same campaign (same seed: same log and scans) written as a campaign folder
    trial = Trial.simulate(job)
    root = tmp_path_factory.mktemp("campaign")
    writer = CampaignWriter(root)
    campaign = trial.campaign
    writer.write_info(CampaignInfo(name="trial", landmarks=campaign.landmark_names, map=MapDefaults(landmarks=False)))
    writer.write_log(campaign.log)
    writer.write_rig(RigConfig(scanner=loaded.mapping.scanner))
    writer.write_truth(campaign.T_world_station, campaign.p_world_point, trial.raycaster.mesh)
    writer.write_icp(calibration_file(loaded.config.icp, calibration).model_dump(mode="json"))
    for stop, points in zip(campaign.scan_stations, trial.scans_scanner, strict=True):
        writer.write_scan(stop, points)
    return {"result": result, "folder": read_campaign(root), "truth": trial.truth, "tmp": root.parent}


def _errors_m(solution, folder, truth) -> np.ndarray:
    pairs = zip(folder.scan_stations, truth, strict=True)
    return np.array([np.linalg.norm(solution.position(s) - T.translation()) for s, T in pairs])


def test_campaign_has_landmarks_scans_and_effects(setting: dict) -> None:
    """The identity below is not vacuous: landmark shots are dropped, several scans, scanner effects on."""
    folder = setting["folder"]
    assert len(folder.scan_stations) >= 4
    assert set(folder.info.landmarks) & set(folder.log.shot_target)
    assert setting["result"]["methods"]["cps"]["final_error_percent"] > 0


def test_compare_cps_is_the_pipeline_solve_stage_on_the_folder(setting: dict) -> None:
    folder, result = setting["folder"], setting["result"]
    solution, _, figures = solve_stage(folder, MapOptions(landmarks=False))
    assert figures["landmark_shots_dropped"] > 0
    np.testing.assert_array_equal(result["methods"]["cps"]["errors_m"], _errors_m(solution, folder, setting["truth"]))


def test_compare_back_projection_is_the_solve_stage_of_the_folder_with_its_landmarks(setting: dict) -> None:
    """The log with its 360-degree landmark prisms, written and read back, re-solves to the trial's cps_bp."""
    folder, result = setting["folder"], setting["result"]
    solution, _, figures = solve_stage(folder, MapOptions(landmarks=True))
    assert figures["landmark_shots_used"] > 0 and figures["landmark_shots_dropped"] == 0
    np.testing.assert_array_equal(
        result["methods"]["cps_bp"]["errors_m"], _errors_m(solution, folder, setting["truth"])
    )
    assert np.max(result["methods"]["cps_bp"]["errors_m"]) < np.max(result["methods"]["cps"]["errors_m"])


def test_compare_cps_icp_is_the_pipeline_refine_stage_on_the_folder(setting: dict) -> None:
    folder, result = setting["folder"], setting["result"]
    options = MapOptions(landmarks=False, refine="icp")
    solution, _, _ = solve_stage(folder, options)
    refined, figures = refine_stage(folder, solution, options)
    assert figures["icp"]["accepted"] >= 2 and figures["icp"]["max_scan_pose_change_m"] > 1e-4  # ICP moved it
    counts = {k: figures["icp"][k] for k in ("registrations", "accepted", "not_converged", "rejected")}
    assert result["icp_counts"]["cps_icp"] == counts
    # Open3D's ICP is multi-threaded: equal to ~1e-15, not bit for bit (docs/design-notes.md)
    np.testing.assert_allclose(
        result["methods"]["cps_icp"]["errors_m"], _errors_m(refined, folder, setting["truth"]), rtol=0, atol=1e-9
    )
    assert not np.allclose(result["methods"]["cps_icp"]["errors_m"], result["methods"]["cps"]["errors_m"], atol=1e-6)


def test_compare_map_accuracy_is_the_pipeline_evaluation(setting: dict) -> None:
    """``cpsgraph map`` on the folder (every stage, raw-point accuracy against truth/scene.ply) gives the
    compare trial's CPS map accuracy."""
    out = setting["tmp"] / "mapped"
    out.mkdir()
    summary = map_into(setting["folder"], out, MapOptions(landmarks=False), progress=False)
    cps = setting["result"]["methods"]["cps"]
    assert cps["map_accuracy_rms_m"] == pytest.approx(summary["map_accuracy_rms_m"], rel=1e-9)
    assert cps["map_accuracy_true_poses_rms_m"] == pytest.approx(summary["map_accuracy_true_poses_rms_m"], rel=1e-9)
    assert cps["map_accuracy_rms_m"] > cps["map_accuracy_true_poses_rms_m"]  # placement error adds to the floor
    assert cps["ate_rmse_m"] == pytest.approx(summary["ate_rmse_m"], rel=1e-12)
