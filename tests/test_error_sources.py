"""The simulated world's error sources: each model's statistics against its stated model, the
corner-cube formulas against a ray trace, logs that always re-solve, calibration states recovered."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.stats import chi2, kstest

from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.errors import SimulationError
from cpsgraph.estimation.calibration import solve_with_calibration
from cpsgraph.estimation.solve import solve
from cpsgraph.geometry import ARCSEC_TO_RAD, predict_shot, yaw_of
from cpsgraph.sim.error_sources import (
    CampaignErrors,
    ErrorSourcesConfig,
    Prism360Config,
    PrismConfig,
    apparent_target_360,
    install_landmark_prisms,
    prism_range_offset_m,
    prism_sighting_depth_m,
)
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
ALWAYS_VISIBLE = lambda a, b: True  # noqa: E731  (searches the child candidates without a scene)


def scenario(errors: dict, seed: int = 0, **overrides: object) -> ScenarioConfig:
    data = {
        "name": "errors",
        "seed": seed,
        "route": {"waypoints_xy_m": [[0, 0], [120, 0]], "step_m": 8.0},
        "formation": {
            "children": [
                {"name": "child1", "forward_m": 0, "left_m": 6},
                {"name": "child2", "forward_m": 0, "left_m": -9},
            ]
        },
        "errors": errors,
    }
    data.update(overrides)
    return ScenarioConfig.model_validate(data)


def residuals(campaign) -> np.ndarray:
    """Logged shot minus the shot of the TRUE geometry (perfect levelling, reference points)."""
    log = campaign.log
    out = []
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        T = campaign.T_world_station[s]
        out.append(
            log.shots_rae[i] - predict_shot(T.translation(), yaw_of(T.rotation().matrix()), campaign.p_world_point[t])
        )
    r = np.array(out)
    r[:, 1] = (r[:, 1] + np.pi) % (2 * np.pi) - np.pi
    return r


def chi2_bounds(n: int, p: float = 1e-4) -> tuple[float, float]:
    """Bounds of a sample variance ratio s^2 / sigma^2 for n draws (two-sided, probability p)."""
    return chi2.ppf(p / 2, n - 1) / (n - 1), chi2.ppf(1 - p / 2, n - 1) / (n - 1)


# --------------------------------------------------------------------------- corner cube


@pytest.mark.parametrize("alpha_deg", [0.0, 10.0, 30.0, 45.0, 60.0])
def test_corner_cube_formulas_match_a_ray_trace(alpha_deg: float) -> None:
    """Snell's law and the optical path traced numerically equal the closed forms (Rüeger ch. 8)."""
    prism = PrismConfig(tilt_effects=True)
    n, t, e = prism.refractive_index, prism.glass_depth_m, prism.pivot_depth_m
    alpha = np.deg2rad(alpha_deg)
    S = 1e4 * np.array([np.sin(alpha), np.cos(alpha)])  # front face y = 0, glass below, vertex (0, -t)
    V, P = np.array([0.0, -t]), np.array([0.0, -e])

    def snell(x: float) -> float:
        E = np.array([x, 0.0])
        sin_in = (S[0] - x) / np.linalg.norm(S - E)
        sin_glass = x / np.hypot(x, t)
        return sin_in - n * sin_glass

    x = brentq(snell, 0.0, t) if alpha_deg > 0 else 0.0
    E = np.array([x, 0.0])
    optical_path = np.linalg.norm(S - E) + n * np.linalg.norm(E - V)
    measured = optical_path - (n * t - e)  # the instrument subtracts the dialled constant
    assert measured - np.linalg.norm(S - P) == pytest.approx(float(prism_range_offset_m(alpha, prism)), abs=2e-6)
    if alpha_deg > 0:  # the sight line S -> E crosses the prism axis at the apparent vertex
        direction = (E - S) / np.linalg.norm(E - S)
        y_cross = E[1] + direction[1] * (-E[0] / direction[0])
        assert -y_cross == pytest.approx(float(prism_sighting_depth_m(alpha, prism)), abs=1e-6)
    assert float(prism_range_offset_m(0.0, prism)) == 0.0


def test_prism_tilt_shots_follow_the_closed_forms() -> None:
    """Noise-free instrument, tilted prisms only: every range is |pivot - station| + dr(alpha)."""
    errors = {"prism": {"tilt_effects": True}}
    ts = {
        "sigma_range_constant_m": 0.0,
        "sigma_range_ppm": 0.0,
        "sigma_azimuth_arcsec": 0.0,
        "sigma_elevation_arcsec": 0.0,
    }
    sc = scenario(errors, instruments={"total_station": ts, "attitude": {"sigma_tilt_arcsec": 0.0}})
    campaign = simulate(sc)
    alpha = np.array(campaign.diagnostics["prism_incidence_rad"])
    assert alpha.max() > np.deg2rad(20)  # the geometry really tilts the prisms
    r = residuals(campaign)
    np.testing.assert_allclose(r[:, 0], prism_range_offset_m(alpha, sc.errors.prism), atol=1e-9)
    # The sighted point sits (e - t_app(alpha)) sin(alpha) off the line of sight to the pivot (its
    # horizontal part: the sight lines are ~5 deg off level, hence 2 %).
    lateral = (sc.errors.prism.pivot_depth_m - prism_sighting_depth_m(alpha, sc.errors.prism)) * np.sin(alpha)
    ranges = campaign.log.shots_rae[:, 0]
    np.testing.assert_allclose(
        np.abs(r[:, 1]) * ranges * np.cos(campaign.log.shots_rae[:, 2]), lateral, rtol=2e-2, atol=1e-7
    )


# --------------------------------------------------------------------------- landmarks: fixed corner cubes


def test_landmark_prism_draws_have_their_stated_distribution() -> None:
    """Eccentricity (world vector), constant and aim error per landmark; the axis at the viewers' bisector."""
    prism = PrismConfig(tilt_effects=True, aim_sigma_deg=2.0, eccentricity_sigma_m=0.001, constant_error_sigma_m=0.0015)
    rng = np.random.default_rng(5)
    marks = {f"L{i}": rng.uniform(-50, 50, 3) for i in range(600)}
    viewers = {  # three stops per landmark, between 0 and 120 deg around it, 10-30 m away
        name: [
            p + np.r_[d * np.cos(a), d * np.sin(a), -1.0]
            for a, d in zip(rng.uniform(0, 2.1, 3), rng.uniform(10, 30, 3), strict=True)
        ]
        for name, p in marks.items()
    }
    for aim in ("bisector", "first_shooter"):
        installed = install_landmark_prisms(marks, viewers, prism.model_copy(update={"aim": aim}), rng)
        ecc = np.array([installed[n].pivot_world - marks[n] for n in marks])
        constants = np.array([lm.constant_error_m for lm in installed.values()])
        aim_error = []
        for name, lm in installed.items():
            v = viewers[name] if aim == "bisector" else viewers[name][:1]
            headings = np.array([np.arctan2(q[1] - lm.pivot_world[1], q[0] - lm.pivot_world[0]) for q in v])
            expected = np.arctan2(np.mean(np.sin(headings)), np.mean(np.cos(headings)))  # the circular mean
            aim_error.append(np.angle(np.exp(1j * (np.arctan2(lm.axis_world[1], lm.axis_world[0]) - expected))))
            assert lm.axis_world[2] == 0.0 and np.linalg.norm(lm.axis_world) == pytest.approx(1.0)
        for values, sigma in ((ecc.ravel(), 0.001), (constants, 0.0015), (np.array(aim_error), np.deg2rad(2.0))):
            lo, hi = chi2_bounds(len(values))
            assert lo < np.var(values) / sigma**2 < hi and abs(np.mean(values)) < 4 * sigma / np.sqrt(len(values))


def landmark_loop(errors: dict, seed: int = 0, middle: bool = True, **instruments: object) -> ScenarioConfig:
    """A 40 m square loop with fixed prisms outside it and (``middle``) one in its middle (seen from all sides)."""
    marks = [[20, -15], [55, 20], [20, 55], [-15, 20]] + ([[20, 20]] if middle else [])
    landmarks = [{"name": f"L{i}", "xy_m": xy, "height_m": 3.0} for i, xy in enumerate(marks)]
    return scenario(
        errors,
        seed=seed,
        route={"waypoints_xy_m": [[0, 0], [40, 0], [40, 40], [0, 40], [0, 0]], "step_m": 8.0},
        formation={
            "children": [
                {"name": "child1", "forward_m": 0, "left_m": 8},
                {"name": "child2", "forward_m": 0, "left_m": -8},
            ]
        },
        landmarks=landmarks,
        instruments=instruments,
    )


NOISE_FREE = {
    "total_station": {
        "sigma_range_constant_m": 0.0,
        "sigma_range_ppm": 0.0,
        "sigma_azimuth_arcsec": 0.0,
        "sigma_elevation_arcsec": 0.0,
    },
    "attitude": {"sigma_tilt_arcsec": 0.0},
}


def test_landmark_shots_follow_the_corner_cube_closed_forms() -> None:
    """Noise-free instrument: a landmark shot's range is |pivot - station| + dr(alpha) + its constant, with
    alpha the angle between the installed axis and the sight line; no shot beyond the prism's 60 deg."""
    errors = {
        "prism": {
            "tilt_effects": True,
            "aim_sigma_deg": 2.0,
            "eccentricity_sigma_m": 0.002,
            "constant_error_sigma_m": 0.002,
        }
    }
    sc = landmark_loop(errors, seed=4, **NOISE_FREE)
    campaign = simulate(sc, line_of_sight=ALWAYS_VISIBLE)
    installed = campaign.systematic_errors.landmarks
    log, shots = campaign.log, []
    for i, (s, target) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        if target not in installed:
            continue
        t, lm = campaign.T_world_station[s].translation(), installed[target]
        u = (t - lm.pivot_world) / np.linalg.norm(t - lm.pivot_world)
        alpha = np.arccos(np.clip(u @ lm.axis_world, -1, 1))
        expected = (
            np.linalg.norm(lm.pivot_world - t) + prism_range_offset_m(alpha, sc.errors.prism) + lm.constant_error_m
        )
        shots.append(
            (log.shots_rae[i, 0] - expected, alpha, np.linalg.norm(lm.pivot_world - campaign.p_world_point[target]))
        )
    residual, alpha, ecc = np.array(shots).T
    assert len(shots) > 40 and alpha.max() > np.deg2rad(30)  # really oblique
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)
    assert alpha.max() <= np.deg2rad(sc.errors.prism.max_incidence_deg) and np.all(ecc > 0)
    assert campaign.diagnostics["landmark_no_return"] > 5  # the middle prism is seen from behind by part of the loop
    # Off, the landmarks are point targets again and every stop in range shoots them.
    plain = simulate(landmark_loop({}, seed=4, **NOISE_FREE), line_of_sight=ALWAYS_VISIBLE)
    assert plain.diagnostics["landmark_no_return"] == 0
    assert plain.log.shot_target.count("L4") > log.shot_target.count("L4")


def test_landmarks_move_no_other_draw() -> None:
    """The landmarks' own stream: the children's systematic errors and every white draw stay as without them."""
    errors = {"prism": {"eccentricity_sigma_m": 0.001, "constant_error_sigma_m": 0.001, "aim_sigma_deg": 2.0}}
    with_lm = simulate(landmark_loop(errors, seed=2), line_of_sight=ALWAYS_VISIBLE)
    data = landmark_loop(errors, seed=2).model_dump()
    data["landmarks"] = []
    without = simulate(ScenarioConfig.model_validate(data), line_of_sight=ALWAYS_VISIBLE)
    for child, state in without.systematic_errors.prisms.items():
        np.testing.assert_array_equal(
            with_lm.systematic_errors.prisms[child].eccentricity_body_m, state.eccentricity_body_m
        )
    assert with_lm.systematic_errors.edm_constant_m == without.systematic_errors.edm_constant_m


# --------------------------------------------------------------------------- landmarks: 360-degree prisms


def test_prism_360_deviation_has_its_stated_distribution() -> None:
    """Seen from uniform directions, the ring's deviation is centring_m (cos, sin)(6 (theta - phi)):
    range and across-track parts each of variance a^2 / 2 and mean 0, nothing along the sight line or
    vertical in the sighted point, the same every 60 deg."""
    config = Prism360Config(centring_m=0.002)
    rng = np.random.default_rng(3)
    centre, phase, constant = np.array([5.0, -3.0, 2.0]), 0.7, 0.0004
    theta = rng.uniform(0.0, 2 * np.pi, 20000)
    d = rng.uniform(5.0, 300.0, theta.size)
    along, across, vertical = [], [], []
    for th, dist in zip(theta, d, strict=True):
        station = centre + np.array([dist * np.cos(th), dist * np.sin(th), -1.5])
        seen = apparent_target_360(station, centre, phase, config, constant)
        u = np.array([np.cos(th), np.sin(th), 0.0])
        offset = seen.sight_point_world - centre
        along.append(seen.range_offset_m - constant)
        across.append(offset @ np.array([-u[1], u[0], 0.0]))
        vertical.append(abs(offset[2]) + abs(offset @ u))
        assert seen.incidence_rad == 0.0 and np.array_equal(seen.pivot_world, centre)
    along, across = np.array(along), np.array(across)
    a2 = config.centring_m**2
    for values in (along, across):
        assert abs(np.mean(values)) < 5 * np.sqrt(a2 / 2 / values.size)
        assert np.var(values) / (a2 / 2) == pytest.approx(1.0, abs=5 * np.sqrt(2 / values.size))
    np.testing.assert_allclose(np.hypot(along, across), config.centring_m, rtol=1e-9)
    assert max(vertical) < 1e-15
    station = centre + np.array([40.0, 0.0, 0.0])
    turned = centre + 40.0 * np.array([np.cos(np.pi / 3), np.sin(np.pi / 3), 0.0])
    a, b = (apparent_target_360(s, centre, phase, config, 0.0).range_offset_m for s in (station, turned))
    assert a == pytest.approx(b, abs=1e-15)  # six facets: the pattern repeats every 60 deg


def test_ring_landmarks_draw_a_uniform_phase_and_leave_the_corner_cubes_draws_alone() -> None:
    prism = PrismConfig(tilt_effects=True, aim_sigma_deg=2.0, eccentricity_sigma_m=0.001, constant_error_sigma_m=0.001)
    rng = np.random.default_rng(8)
    marks = {f"L{i}": rng.uniform(-50, 50, 3) for i in range(600)}
    viewers = {name: [p + np.array([20.0, 5.0, -1.0])] for name, p in marks.items()}
    ring = {name for i, name in enumerate(marks) if i % 2}
    plain = install_landmark_prisms(marks, viewers, prism, np.random.default_rng(1))
    mixed = install_landmark_prisms(marks, viewers, prism, np.random.default_rng(1), ring=ring)
    phases = np.array([mixed[n].ring_phase_rad for n in ring])
    assert kstest(phases / (2 * np.pi), "uniform").pvalue > 1e-3
    for name in marks:
        np.testing.assert_array_equal(mixed[name].pivot_world, plain[name].pivot_world)
        assert mixed[name].constant_error_m == plain[name].constant_error_m
        if name in ring:
            assert mixed[name].axis_world is None
        else:
            np.testing.assert_array_equal(mixed[name].axis_world, plain[name].axis_world)
            assert mixed[name].ring_phase_rad is None


def test_ring_landmark_shots_follow_the_stated_model_from_every_direction() -> None:
    """Noise-free instrument, 360-degree prisms: every stop in range and sight shoots every landmark
    (no acceptance cut), the range is |centre - station| + a cos(6 (theta - phi)) + constant and the
    angles point at the deviated point."""
    errors = {
        "prism": {"tilt_effects": True, "eccentricity_sigma_m": 0.002, "constant_error_sigma_m": 0.002},
        "prism_360": {"centring_m": 0.002},
    }
    data = landmark_loop(errors, seed=4, **NOISE_FREE).model_dump()
    for landmark in data["landmarks"]:
        landmark["reflector"] = "prism_360"
    campaign = simulate(ScenarioConfig.model_validate(data), line_of_sight=ALWAYS_VISIBLE)
    point_targets = simulate(landmark_loop({}, seed=4, **NOISE_FREE), line_of_sight=ALWAYS_VISIBLE)
    installed, log = campaign.systematic_errors.landmarks, campaign.log
    assert campaign.diagnostics["landmark_no_return"] == 0
    for name in installed:
        assert log.shot_target.count(name) == point_targets.log.shot_target.count(name) > 0
    residuals = []
    for i, (s, target) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        if target not in installed:
            continue
        T, lm = campaign.T_world_station[s], installed[target]
        t = T.translation()
        theta = np.arctan2(*(t - lm.pivot_world)[1::-1])
        facet = 6 * (theta - lm.ring_phase_rad)
        expected_r = np.linalg.norm(lm.pivot_world - t) + 0.002 * np.cos(facet) + lm.constant_error_m
        sight = lm.pivot_world + 0.002 * np.sin(facet) * np.array([-np.sin(theta), np.cos(theta), 0.0])
        _, az, el = predict_shot(t, yaw_of(T.rotation().matrix()), sight)
        d = log.shots_rae[i] - np.array([expected_r, az, el])
        d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi
        residuals.append(d)
    assert len(residuals) > 40
    np.testing.assert_allclose(np.array(residuals), 0.0, atol=1e-9)


# --------------------------------------------------------------------------- EDM, pointing, inclinometer


def test_edm_constant_and_cyclic_error_have_their_stated_distribution() -> None:
    config = ErrorSourcesConfig.model_validate(
        {"edm": {"additive_constant_sigma_m": 0.002, "cyclic_amplitude_m": 0.0015}}
    )
    draws = [CampaignErrors.draw(config, ["child1"], np.random.default_rng(seed)) for seed in range(400)]
    constants = np.array([d.edm_constant_m for d in draws])
    lo, hi = chi2_bounds(len(constants))
    assert lo < np.var(constants) / 0.002**2 < hi
    phases = np.array([d.edm_phase_rad for d in draws])
    assert abs(np.mean(np.cos(phases))) < 0.2 and abs(np.mean(np.sin(phases))) < 0.2  # uniform phase
    # In the log: range residual = constant + A sin(2 pi r / period + phase) + datasheet noise.
    campaign = simulate(scenario(config.model_dump(), seed=3))
    d = campaign.systematic_errors
    r = residuals(campaign)
    true_range = campaign.log.shots_rae[:, 0] - r[:, 0]
    model = np.array([d.edm_error_m(x) for x in true_range])
    sigma = campaign.scenario.instruments.total_station.sigma_range_m(true_range)
    z = (r[:, 0] - model) / sigma
    lo, hi = chi2_bounds(len(z))
    assert lo < np.var(z) < hi and abs(np.mean(z)) < 4 / np.sqrt(len(z))
    assert (
        abs(np.mean(r[:, 0]) - d.edm_constant_m) < 0.1 * abs(d.edm_constant_m) + 0.0015
    )  # the constant does not average out


def test_pointing_error_grows_as_c_over_r() -> None:
    c = 0.001
    campaign = simulate(scenario({"pointing": {"sigma_at_target_m": c}}, seed=1))
    r = residuals(campaign)
    rng_m, el = campaign.log.shots_rae[:, 0], campaign.log.shots_rae[:, 2]
    sigma_az = np.hypot(5 * ARCSEC_TO_RAD, c / (rng_m * np.cos(el)))
    lo, hi = chi2_bounds(len(r))
    assert lo < np.var(r[:, 1] / sigma_az) < hi
    assert lo < np.var(r[:, 2] / np.hypot(5 * ARCSEC_TO_RAD, c / rng_m)) < hi
    # The logged sigmas carry the random budget (datasheet+random): the solver is told.
    np.testing.assert_allclose(campaign.log.shot_sigmas_rae[:, 1], sigma_az, rtol=1e-6)


def test_inclinometer_offset_is_constant_and_drifts_as_a_random_walk() -> None:
    offset, drift, noise = 30.0, 2.0, 36.0
    errors = {"inclinometer": {"levels_shots": True, "offset_sigma_arcsec": offset, "drift_arcsec_per_stop": drift}}
    steps, offsets, noises = [], [], []
    for seed in range(30):
        campaign = simulate(scenario(errors, seed=seed))
        history = np.array([campaign.systematic_errors.tilt_offset_history[s] for s in campaign.parent_stops])
        offsets.append(history[0])
        steps.append(np.diff(history, axis=0))
        for s, off in zip(campaign.parent_stops, history, strict=True):
            ypr = campaign.T_world_station[s].rotation().ypr()
            true = np.array([ypr[2], ypr[1]])
            noises.append(np.array(campaign.log.station_tilt[s]) - true - off)
    for values, sigma in (
        (np.concatenate(offsets), offset),
        (np.concatenate(steps).ravel(), drift),
        (np.concatenate(noises), noise),
    ):
        lo, hi = chi2_bounds(len(values))
        assert lo < np.var(values) / (sigma * ARCSEC_TO_RAD) ** 2 < hi


# --------------------------------------------------------------------------- what is logged


@pytest.mark.parametrize("name", ["indoor_hall", "outdoor_building", "long_distance"])
def test_every_simulated_log_re_solves(tmp_path: Path, name: str) -> None:
    """All error sources on: no shot outside 4-400 m, the log reads back and solves (3 seeds)."""
    from cpsgraph.config import read_yaml
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.studies.mapping_run import load_mapping_experiment, position_campaign

    data = read_yaml(EXPERIMENTS / f"{name}.yaml")
    data["scenario"]["route"]["n_stops"] = 9
    config, scene, terrain = load_mapping_experiment(data, EXPERIMENTS / f"{name}.yaml")
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    for seed in range(3):
        campaign, _ = position_campaign(config, raycaster, seed)
        assert campaign.log.shots_rae[:, 0].min() >= 4.0
        out = write_log(campaign.log, tmp_path / f"{name}_{seed}")
        solution = solve(read_log(out), "batch")
        last = campaign.parent_stops[-1]
        assert np.all(np.isfinite(solution.position(last)))


def test_children_too_close_are_refused_not_logged() -> None:
    """Children abreast at 4.0 m (true range 4.02 m) leave no margin: the dance refuses the stop."""
    sc = scenario(
        {},
        formation={
            "children": [
                {"name": "child1", "forward_m": 0, "left_m": 4.0},
                {"name": "child2", "forward_m": 0, "left_m": -4.0},
            ]
        },
    )
    with pytest.raises(SimulationError, match="4-400 m range"):
        simulate(sc)


# --------------------------------------------------------------------------- calibration states


def loop_with_landmarks(seed: int) -> ScenarioConfig:
    errors = {
        "edm": {"additive_constant_sigma_m": 0.005},
        "inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 60.0},
    }
    return landmark_loop(errors, seed=seed, middle=False)


def test_calibration_states_are_recovered_where_observable() -> None:
    """A loop with four fixed prisms: the range constant and the inclinometer offset come back
    within their marginals (z-scores), to ~0.4 mm and ~5 arcsec."""
    z, sigmas = [], []
    for seed in range(5):
        campaign = simulate(loop_with_landmarks(seed), line_of_sight=ALWAYS_VISIBLE)
        d = campaign.systematic_errors
        truth = np.array([d.edm_constant_m, *d.tilt_offset_history[campaign.parent_stops[0]]])
        cal = solve_with_calibration(campaign.log)
        sigma = np.sqrt(np.diag(cal.calibration_covariance))
        z.append((cal.calibration - truth) / sigma)
        sigmas.append(sigma)
    assert np.all(np.abs(z) < 4.0) and np.sqrt(np.mean(np.square(z))) < 2.0
    sigma = np.mean(sigmas, axis=0)
    assert sigma[0] < 1e-3 and np.all(sigma[1:] < 10 * ARCSEC_TO_RAD)


def test_calibration_states_unobservable_on_a_straight_route_stay_at_their_prior() -> None:
    campaign = simulate(scenario({"inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 30.0}}, seed=2))
    cal = solve_with_calibration(campaign.log, prior_sigmas=(0.05, 1e-3, 1e-3))
    sigma = np.sqrt(np.diag(cal.calibration_covariance))
    assert sigma[1] > 0.9e-3  # the roll offset: nothing in a straight, symmetric CPS chain sees it
    plain = copy.deepcopy(campaign.log)
    assert np.all(np.isfinite(solve(plain, "batch").position(campaign.parent_stops[-1])))
