"""ICP registration, its acceptance rules, the calibrated noise model and the robust between-factor."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph.errors import MappingError
from cpsgraph.registration.icp import IcpConfig, Registration, icp_chain, kiss_icp_pipeline, register
from cpsgraph.registration.noise_model import (
    CHI2_6_P95,
    IcpNoiseCalibration,
    calibrate_from_trials,
    fit_empirical_covariance,
    fit_inflation,
    icp_between_factor,
    nees,
)
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.icp_trials import scan_body_points, simulate_icp_trials
from cpsgraph.sim.scene import SceneRaycaster, load_scene

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
X = gtsam.symbol_shorthand.X


def _pose(x_m: float, y_m: float, yaw_rad: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw_rad, 0.0, 0.0), np.array([x_m, y_m, 0.0]))


@pytest.fixture(scope="module")
def hall() -> tuple:
    scene, terrain = load_scene(DATASETS / "indoor_hall.yaml")
    return scene, terrain, SceneRaycaster.from_scene(scene, terrain)


@pytest.fixture(scope="module")
def pair(hall: tuple) -> dict:
    """Two decimated hall scans 5.4 m apart (body frames), the true T_i_j and a CPS-like guess."""
    _, _, raycaster = hall
    rng = np.random.default_rng(7)
    T_i, T_j = _pose(10.0, 3.0, 0.3), _pose(15.0, 5.0, -0.4)
    out = {}
    for decimation in (1, 4):
        config = LaserScannerConfig(decimation=decimation)
        out[decimation] = (scan_body_points(raycaster, T_i, config, rng), scan_body_points(raycaster, T_j, config, rng))
    T_i_j = T_i.between(T_j)
    # a CPS-like prior error: 3 cm, 2-3 mrad
    T_guess = T_i_j * gtsam.Pose3(gtsam.Rot3.Rodrigues(0.002, -0.002, 0.003), np.array([0.03, -0.02, 0.01]))
    return {"scans": out, "T_i_j": T_i_j, "T_guess": T_guess.matrix()}


def _skew(p: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


def _error(T_true: gtsam.Pose3, T_est: np.ndarray) -> tuple[float, float]:
    xi = gtsam.Pose3.Logmap(T_true.inverse() * gtsam.Pose3(T_est))
    return float(np.linalg.norm(xi[3:])), float(np.linalg.norm(xi[:3]))


@pytest.mark.parametrize(
    ("backend", "decimation", "tol_m", "tol_rad"),
    [
        ("open3d_gicp", 4, 0.003, 3e-4),  # GICP: sub-mm on these planar scenes
        ("kiss_icp", 1, 0.004, 1e-3),  # point-to-point: ~1-2 mm at full resolution, ~1 cm decimated
    ],
)
def test_register_recovers_relative_pose(
    pair: dict, backend: str, decimation: int, tol_m: float, tol_rad: float
) -> None:
    target, source = pair["scans"][decimation]
    result = register(source, target, pair["T_guess"], IcpConfig(backend=backend))
    err_guess_m, _ = _error(pair["T_i_j"], pair["T_guess"])
    err_m, err_rad = _error(pair["T_i_j"], result.T_target_source)
    assert result.accepted and result.converged, result.reason
    assert result.reason == ""
    assert err_m < tol_m and err_rad < tol_rad, (err_m, err_rad)
    assert err_m < 0.3 * err_guess_m
    assert result.fitness > 0.7
    info = result.information_6x6
    assert info.shape == (6, 6) and np.allclose(info, info.T) and np.min(np.linalg.eigvalsh(info)) > 0
    assert result.runtime_s > 0


def test_information_is_in_gtsam_tangent(pair: dict) -> None:
    """The converted Open3D information must describe a right perturbation T * Exp(xi), [rot; trans]."""
    from cpsgraph._open3d import import_open3d
    from cpsgraph.registration.icp import information_open3d_to_gtsam

    o3d = import_open3d()
    rng = np.random.default_rng(0)
    P_source = rng.uniform(-5, 5, (300, 3))
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.1, -0.2), np.array([1.0, 2.0, 3.0]))
    P_target = np.array([T.transformFrom(p) for p in P_source])
    cloud = lambda P: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))  # noqa: E731
    info_left = np.asarray(
        o3d.pipelines.registration.get_information_matrix_from_point_clouds(
            cloud(P_source), cloud(P_target), 0.1, T.matrix()
        )
    )
    info = information_open3d_to_gtsam(info_left, T.matrix())
    # J of p_target(xi) = T Exp(xi) p_source w.r.t. xi = [omega; v] in the source frame: R [-[p]x, I]
    J = np.vstack([T.rotation().matrix() @ np.hstack([-_skew(p), np.eye(3)]) for p in P_source])
    np.testing.assert_allclose(info, J.T @ J, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("backend", ["open3d_gicp", "kiss_icp", "open3d_point_to_plane"])
def test_wrong_initial_guess_is_rejected_with_reason(pair: dict, backend: str) -> None:
    target, source = pair["scans"][4]
    T_wrong = pair["T_i_j"] * gtsam.Pose3(gtsam.Rot3(), np.array([2.0, 0.0, 0.0]))  # 2 m along the hall
    result = register(source, target, T_wrong.matrix(), IcpConfig(backend=backend))
    assert not result.accepted
    assert result.reason
    assert any(word in result.reason for word in ("moved", "not converged", "fitness"))


def test_too_few_points_is_rejected(pair: dict) -> None:
    target, source = pair["scans"][4]
    result = register(source[:3], target, pair["T_guess"], IcpConfig())
    assert not result.accepted and "too few points" in result.reason
    with pytest.raises(MappingError):
        register(np.zeros((10, 2)), target, np.eye(4))


def test_icp_chain_and_kiss_pipeline(hall: tuple) -> None:
    """Three stops 4 m apart; odometry priors off by cm and ~1 deg; both chains beat odometry."""
    _, _, raycaster = hall
    rng = np.random.default_rng(11)
    config = LaserScannerConfig(decimation=2)  # KISS-ICP's point-to-point drifts by ~5 cm at decimation 4
    truth = [_pose(6.0 + 4.0 * k, 4.0 + 0.5 * k, 0.1 * k) for k in range(3)]
    scans = [scan_body_points(raycaster, T, config, rng) for T in truth]
    odometry_error = gtsam.Pose3(gtsam.Rot3.Yaw(0.015), np.array([0.08, -0.05, 0.0]))
    deltas = [(truth[k].between(truth[k + 1]) * odometry_error).matrix() for k in range(2)]

    chain = icp_chain(scans, deltas, IcpConfig(backend="open3d_gicp"))
    assert len(chain) == 2 and all(isinstance(r, Registration) and r.accepted for r in chain)
    for k, r in enumerate(chain):
        err_m, _ = _error(truth[k].between(truth[k + 1]), r.T_target_source)
        assert err_m < 0.005

    poses = kiss_icp_pipeline(scans, deltas, IcpConfig(), T_world_first=truth[0].matrix())
    assert len(poses) == 3
    odo = truth[0].matrix()
    for k in (1, 2):
        odo = odo @ deltas[k - 1]
        err_kiss_m, _ = _error(truth[k], poses[k])
        err_odo_m, _ = _error(truth[k], odo)
        assert err_kiss_m < 0.015 and err_kiss_m < 0.2 * err_odo_m, (k, err_kiss_m, err_odo_m)
    with pytest.raises(MappingError):
        icp_chain(scans, deltas[:1])


@pytest.fixture(scope="module")
def gicp_trials(hall: tuple) -> tuple[list, list]:
    scene, terrain, raycaster = hall
    rng = np.random.default_rng(2024)
    scanner = LaserScannerConfig(decimation=4)
    icp = IcpConfig(backend="open3d_gicp")
    train = simulate_icp_trials(scene, terrain, scanner, icp, 20, rng, raycaster=raycaster)
    test = simulate_icp_trials(scene, terrain, scanner, icp, 20, rng, raycaster=raycaster)
    return train, test


def test_calibrated_covariance_is_consistent_on_held_out_trials(gicp_trials: tuple) -> None:
    train, test = gicp_trials
    calibration = calibrate_from_trials(train, test)
    assert calibration.n_train + calibration.n_rejected <= 40 and calibration.n_test >= 15
    assert calibration.train_nees_mean == pytest.approx(6.0, rel=1e-9)
    # chi2(6): mean 6; 20 held-out trials -> the sample mean's 2-sigma band is about 6 +- 2.2; allow
    # for the heavier tail of real registration errors
    assert 3.0 < calibration.test_nees_mean < 12.0
    assert 0.8 <= calibration.test_nees_chi2_p95_fraction <= 1.0
    # both models were fitted; the chosen one is the closer to 6 on the test trials
    other = "empirical" if calibration.mode == "inflation" else "inflation"
    assert abs(np.log(calibration.test_nees_mean / 6)) <= abs(
        np.log(calibration.alternative[f"{other}_test_nees_mean"] / 6)
    )
    # covariance_for gives what the NEES figures were computed with
    accepted = [t for t in test if t.registration.accepted]
    d = np.array([nees(t.error_tangent, calibration.covariance_for(t.registration))[0] for t in accepted])
    assert np.mean(d) == pytest.approx(calibration.test_nees_mean, rel=1e-6)
    assert np.mean(d < CHI2_6_P95) == pytest.approx(calibration.test_nees_chi2_p95_fraction)


def test_raw_open3d_information_is_not_a_covariance(gicp_trials: tuple) -> None:
    """Open3D's information assumes 1 m point noise: as-is it is far from NEES 6 (here GICP is
    sub-mm, so it is *under*-confident, NEES << 6); scaled by the scanner's 1/sigma_range^2, the
    'physical' reading, it is over-confident (NEES >> 6, the 10-50x of docs/design-notes.md).  Either way
    it needs calibrating."""
    train, test = gicp_trials
    raw = np.array([t.raw_nees for t in (*train, *test) if t.registration.accepted])
    sigma_range_m = LaserScannerConfig().range_sigma_m
    assert np.mean(raw) < 0.5
    assert np.mean(raw) / sigma_range_m**2 > 60.0
    k = fit_inflation(raw)
    assert np.mean(raw / k) == pytest.approx(6.0)


def test_fitting_helpers_on_synthetic_gaussian_errors() -> None:
    rng = np.random.default_rng(5)
    C_true = np.diag([1e-6, 1e-6, 4e-6, 1e-4, 1e-4, 1e-5])
    E = rng.multivariate_normal(np.zeros(6), C_true, size=4000)
    C = fit_empirical_covariance(E)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), np.sqrt(np.diag(C_true)), rtol=0.05)
    info_over = np.linalg.inv(C_true) * 30.0  # 30x over-confident
    raw = nees(E, np.linalg.inv(info_over))
    assert fit_inflation(raw) == pytest.approx(30.0, rel=0.05)
    assert fit_inflation(raw, "median") == pytest.approx(30.0, rel=0.08)
    with pytest.raises(MappingError):
        fit_empirical_covariance(E[:3])


def _calibration(mode: str = "empirical", kernel: str = "cauchy") -> IcpNoiseCalibration:
    C = np.diag([1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])  # 1 mm, 1 mrad
    return IcpNoiseCalibration(
        mode=mode,
        inflation=1.0,
        covariance_6x6=C,
        train_nees_mean=6.0,
        test_nees_mean=6.0,
        test_nees_chi2_p95_fraction=0.95,
        n_rejected=0,
        robust_kernel=kernel,  # type: ignore[arg-type]
    )


def _registration(T: gtsam.Pose3, accepted: bool = True) -> Registration:
    return Registration(
        T_target_source=T.matrix(),
        converged=True,
        accepted=accepted,
        reason="" if accepted else "moved 2 m",
        fitness=0.9,
        inlier_rmse_m=0.1,
        information_6x6=np.eye(6) * 1e4,
        runtime_s=0.1,
    )


def _solve_two_poses(kernel: str) -> tuple[gtsam.Pose3, np.ndarray, gtsam.Pose3]:
    """x0 fixed by a prior, x1 by an accurate 'CPS' between-factor, plus a 2 m-wrong ICP factor."""
    T0, T1 = _pose(0.0, 0.0, 0.0), _pose(4.0, 0.5, 0.2)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), T0, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6] * 3 + [1e-5] * 3))))
    cps_sigmas = np.array([1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01])  # 1 mrad, 1 cm
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), T0.between(T1), gtsam.noiseModel.Diagonal.Sigmas(cps_sigmas)))
    T_wrong = T0.between(T1) * gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.array([2.0, -1.0, 0.0]))
    calibration = _calibration(kernel=kernel)
    graph.add(icp_between_factor(X(0), X(1), _registration(T_wrong), calibration))
    initial = gtsam.Values()
    initial.insert(X(0), T0)
    initial.insert(X(1), T1 * gtsam.Pose3.Expmap(np.array([0.001, 0, 0, 0.01, -0.01, 0])))  # the CPS estimate
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return result.atPose3(X(1)), cps_sigmas, T1


def test_robust_icp_factor_ignores_a_gross_outlier() -> None:
    T1_est, cps_sigmas, T1 = _solve_two_poses("cauchy")
    xi = gtsam.Pose3.Logmap(T1.inverse() * T1_est)
    assert np.all(np.abs(xi) < 3.0 * cps_sigmas), xi
    # without a kernel the same factor drags x1 metres away
    T1_plain, _, _ = _solve_two_poses("none")
    assert np.linalg.norm(T1_plain.translation() - T1.translation()) > 1.0


def test_between_factor_frames_and_rejection() -> None:
    T_i, T_j = _pose(1.0, 2.0, 0.4), _pose(5.0, 1.0, -0.3)
    registration = _registration(T_i.between(T_j))
    factor = icp_between_factor(X(1), X(2), registration, _calibration("inflation"))
    values = gtsam.Values()
    values.insert(X(1), T_i)
    values.insert(X(2), T_j)
    assert factor.error(values) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(_calibration("inflation").covariance_for(registration), np.eye(6) * 1e-4)
    with pytest.raises(MappingError, match="rejected"):
        icp_between_factor(X(1), X(2), _registration(T_i.between(T_j), accepted=False), _calibration())


def _small_correlated_covariance() -> np.ndarray:
    """A precise registration (10 urad, 0.1 mm) whose yaw and x errors correlate (rho = 0.8): every
    off-diagonal entry is below 1e-9 in absolute value, where GTSAM's "smart" constructor goes diagonal."""
    sigmas = np.array([1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4])
    rho = np.eye(6)
    rho[2, 3] = rho[3, 2] = 0.8
    rho[0, 4] = rho[4, 0] = -0.6
    return rho * np.outer(sigmas, sigmas)


@pytest.mark.parametrize("mode", ["empirical", "inflation"])
@pytest.mark.parametrize("kernel", ["none", "cauchy"])
def test_icp_noise_model_keeps_the_intended_covariance(mode: str, kernel: str) -> None:
    C = _small_correlated_covariance()
    assert np.max(np.abs(C - np.diag(np.diag(C)))) < 1e-9
    # the case this test guards: GTSAM's default constructor would silently drop the correlations
    assert isinstance(gtsam.noiseModel.Gaussian.Covariance(C), gtsam.noiseModel.Diagonal)
    calibration = _calibration(mode, kernel)
    calibration.covariance_6x6 = C
    registration = _registration(_pose(1.0, 2.0, 0.3))
    registration.information_6x6 = np.linalg.inv(C)  # inflation 1: covariance_for = C again
    model = calibration.noise_model(registration)
    gaussian = model.noise() if kernel != "none" else model
    np.testing.assert_allclose(gaussian.R().T @ gaussian.R(), np.linalg.inv(C), rtol=1e-9)
    errors = np.random.default_rng(3).multivariate_normal(np.zeros(6), C, size=20)
    whitened = np.array([np.sum(gaussian.whiten(e) ** 2) for e in errors])
    np.testing.assert_allclose(whitened, nees(errors, C), rtol=1e-9)


def test_icp_noise_model_of_a_simulated_registration(pair: dict) -> None:
    """On a real GICP registration (inflation mode): the factor's information is k^-1 times the
    registration's, entry by entry (the correlations of a hall pair are strong: a hall is weak along its axis)."""
    source_target = pair["scans"][4]
    registration = register(source_target[1], source_target[0], pair["T_guess"], IcpConfig())
    assert registration.accepted
    calibration = _calibration("inflation", "none")
    calibration.inflation = 30.0
    model = calibration.noise_model(registration)
    info = np.asarray(registration.information_6x6) / 30.0
    expected = 0.5 * (info + info.T)
    np.testing.assert_allclose(model.R().T @ model.R(), expected, rtol=1e-6, atol=1e-9 * np.abs(info).max())
