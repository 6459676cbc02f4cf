"""The 1 km study's four readings (heading lever arm or not x per-shot or shared Theta) against a Monte Carlo.

The Monte Carlo is the paper's chain run on simulated shots, written from the shot model alone (no
Jacobian of :mod:`cpsgraph.estimation.analytic`): each trial draws the shot errors, resects every new
parent stop by weighted least squares from the children it shoots (weights: the inverse of the
residuals' covariance measured over the trials, i.e. whatever the children's errors and Theta really
are), and locates every new child from the stop by the measured polar shot.

* per-shot Theta: every shot's (r, az, el) error is drawn independently;
* shared Theta: ONE standard-normal 3-vector per resection and trial, scaled by each shot's sigmas
  (Eq. 7's ``K_2 Theta`` with "dr = dr_i" read literally); a located child keeps its own error;
* lever arm: a child is placed with the ESTIMATED heading of the stop (its error moves the child
  across the sight line); no lever arm: with the true heading (Eq. 20 as printed, ``X_i = L_i + X_0``).

Each reading's sigma_x^2 + sigma_y^2 of the last stop must match its own Monte Carlo and be told
apart from the other readings' (which differ by >= 15 % in the formation used).
"""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.estimation.initialise import station_runs
from cpsgraph.geometry import level_from_world, offset_from_shot, shot_from_offset, world_from_level, wrap_angle
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.kilometre import READINGS, FormationCandidate, readings_of, with_formation

N_TRIALS = 20_000  # relative standard error of a variance ~ sqrt(2 / N) = 1 %
TOLERANCE = 0.06


def shots(t: np.ndarray, yaw: np.ndarray | float, p: np.ndarray) -> np.ndarray:
    """(range, azimuth, elevation) from a stop at (t, yaw) to target(s) p, vectorised over trials."""
    return shot_from_offset(level_from_world(yaw, np.asarray(p) - t))


def yaw_position_jacobian(t: np.ndarray, yaw: float, targets: list[np.ndarray]) -> np.ndarray:
    """d (stacked shots) / d (x, y, z, yaw) of the stop, by central differences of the shot model."""
    A = np.zeros((3 * len(targets), 4))
    for k in range(4):
        d = np.zeros(4)
        d[k] = 1e-6
        plus = np.concatenate([shots(t + d[:3], yaw + d[3], p) for p in targets])
        minus = np.concatenate([shots(t - d[:3], yaw - d[3], p) for p in targets])
        A[:, k] = (plus - minus) / 2e-6
    return A


def resect(
    log: CampaignLog, known: list[int], s: str, truth: tuple[dict, dict], estimate: dict, theta: str, rng
) -> tuple[np.ndarray, np.ndarray]:
    """Trials' (position, yaw) of stop ``s`` by weighted least squares (one Gauss-Newton step from the truth)."""
    pos, yaw = truth
    targets = [log.shot_target[i] for i in known]
    sigmas = log.shot_sigmas_rae[known]
    shape = (N_TRIALS, 1, 3) if theta == "shared" else (N_TRIALS, len(known), 3)
    measured = np.stack([shots(pos[s], yaw[s], pos[c]) for c in targets])[None] + rng.standard_normal(shape) * sigmas
    residual = measured - np.stack([shots(pos[s], yaw[s], estimate[c]) for c in targets], axis=1)
    residual[..., 1] = wrap_angle(residual[..., 1])
    residual = residual.reshape(N_TRIALS, -1)
    A = yaw_position_jacobian(pos[s], yaw[s], [pos[c] for c in targets])
    W = np.linalg.inv(np.cov(residual.T))
    delta = residual @ (W @ A @ np.linalg.inv(A.T @ W @ A))
    return pos[s] + delta[:, :3], yaw[s] + delta[:, 3]


def monte_carlo_sigma_xy2(campaign: SimulatedCampaign, theta: str, lever_arm: bool, seed: int) -> float:
    log, rng = campaign.log, np.random.default_rng(seed)
    pos, yaw = campaign.truth_geometry()
    first = campaign.parent_stops[0]  # control, held exactly (sigma 0)
    estimate = {first: np.broadcast_to(pos[first], (N_TRIALS, 3))}
    heading = {first: np.full(N_TRIALS, yaw[first])}
    for run in station_runs(log):
        s = run.station
        if s not in estimate:
            known = [i for i in run.shot_indices if log.shot_target[i] in estimate]
            estimate[s], heading[s] = resect(log, known, s, (pos, yaw), estimate, theta, rng)
        for i in run.shot_indices:
            c = log.shot_target[i]
            if c in estimate:
                continue
            measured = shots(pos[s], yaw[s], pos[c]) + rng.standard_normal((N_TRIALS, 3)) * log.shot_sigmas_rae[i]
            used = heading[s] if lever_arm else np.full(N_TRIALS, yaw[s])
            estimate[c] = estimate[s] + world_from_level(used, offset_from_shot(measured))
    last = campaign.parent_stops[-1]
    C = np.cov((estimate[last] - pos[last]).T)
    return float(C[0, 0] + C[1, 1])


@pytest.fixture(scope="module")
def campaign_and_readings() -> tuple[SimulatedCampaign, dict[str, float]]:
    """10 Fig. 1 cycles of 10 m (the study's instrument: 3 mm, 5"), children 10 m ahead and 30 m to each side."""
    scenario = ScenarioConfig.model_validate(
        {
            "name": "kilometre-mc",
            "noise": False,
            "route": {"waypoints_xy_m": [[0, 0], [1000, 0]], "step_m": 10.0, "n_stops": 11},
            "instruments": {
                "total_station": {
                    "sigma_range_constant_m": 0.003,
                    "sigma_range_ppm": 0.0,
                    "sigma_azimuth_arcsec": 5.0,
                    "sigma_elevation_arcsec": 5.0,
                }
            },
        }
    )
    scenario = with_formation(scenario, FormationCandidate(forward_m=10.0, left_m=30.0))
    return simulate(scenario), readings_of(scenario)


@pytest.mark.parametrize("label", list(READINGS))
def test_each_reading_is_its_own_monte_carlo(campaign_and_readings, label: str) -> None:
    campaign, readings = campaign_and_readings
    lever_arm, theta = READINGS[label]
    mc = monte_carlo_sigma_xy2(campaign, theta, lever_arm, seed=list(READINGS).index(label))
    assert mc / readings[label] == pytest.approx(1.0, abs=TOLERANCE)
    others = [o for o in READINGS if o != label and abs(readings[o] / readings[label] - 1.0) > 0.15]
    # The readings are told apart: Theta shared vs per shot, lever arm or not (in this formation).
    assert {READINGS[o][1] for o in others} >= {"per_shot", "shared"} - {theta}
    assert {READINGS[o][0] for o in others} >= {True, False} - {lever_arm}
    for other in others:
        assert abs(mc / readings[other] - 1.0) > TOLERANCE, f"the {label} Monte Carlo also fits {other}"
