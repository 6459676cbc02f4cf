"""Log format 2: instrument-frame shots, partial shots, setups over points and target heights.

Independent checks: numerical derivatives, GTSAM's own C++ factors against the reference
CustomFactor, simulation ground truth (noise-free networks solve to the truth; NEES against chi2(4)).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy import stats
from test_factors import numerical_point_jacobian, numerical_pose_jacobian, random_pose, relative_difference

from cpsgraph import LogFormatError, read_log, solve, write_log
from cpsgraph.campaign.log import CampaignLog, ControlEntry
from cpsgraph.campaign.settings import LogSettings
from cpsgraph.estimation import factors
from cpsgraph.geometry import shot_from_offset, wrap_angle
from cpsgraph.sim.instrument_frame import instrument_frame_log
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

from helpers import scenario

SLOPE = (0.15, 0.05)  # a 15 % cross-slope: far beyond any total station's compensator range


@pytest.fixture(scope="module")
def slope_campaign() -> SimulatedCampaign:
    return simulate(scenario(n_stops=6, slope=SLOPE, noise=False))


def test_instrument_frame_cpp_graph_equals_reference(slope_campaign: SimulatedCampaign) -> None:
    log = instrument_frame_log(slope_campaign, np.random.default_rng(7))
    fast, reference = solve(log), solve(log, model="reference")
    assert isinstance(fast.built.graph.at(fast.built.shot_factor_index[0]), gtsam.BearingRangeFactor3D)
    for name in log.stations + log.points:
        assert np.abs(fast.position(name) - reference.position(name)).max() < 1e-4
        sigma_fast, sigma_ref = np.sqrt(np.diag(fast.covariance(name))), np.sqrt(np.diag(reference.covariance(name)))
        assert np.abs(sigma_fast / sigma_ref - 1).max() < 0.01
    # the tilt is estimated: the body pose is not level
    assert abs(fast.pose(log.stations[-1]).rotation().pitch()) > 0.01


def test_instrument_frame_nees_is_chi2_4_on_a_slope(slope_campaign: SimulatedCampaign) -> None:
    """The stop's tilt is a state shared by its shots: the reported covariance is consistent."""
    rng = np.random.default_rng(11)
    last = slope_campaign.log.stations[-1]
    truth = slope_campaign.T_world_station[last]
    nees = []
    for _ in range(200):
        solution = solve(instrument_frame_log(slope_campaign, rng))
        e = np.r_[
            solution.position(last) - truth.translation(), wrap_angle(solution.yaw(last) - truth.rotation().yaw())
        ]
        nees.append(e @ np.linalg.solve(solution.covariance(last), e))
    nees = np.array(nees)
    assert abs(nees.mean() - 4.0) < 3 * np.sqrt(8.0 / len(nees))  # chi2(4): variance 8
    assert stats.kstest(nees, stats.chi2(4).cdf).pvalue > 0.01


@pytest.mark.parametrize("trial", range(5))
def test_body_shot_jacobians_match_numerical_derivatives(trial: int) -> None:
    rng = np.random.default_rng(100 + trial)
    T = random_pose(rng)
    p = T.translation() + rng.uniform(-80, 80, 3)
    z = shot_from_offset(T.rotation().matrix().T @ (p - T.translation())) + rng.normal(0, 1e-3, 3)
    _, H_pose, H_point = factors.body_shot_error_and_jacobians(T, p, z)
    num_pose = numerical_pose_jacobian(lambda X: factors.body_shot_error_and_jacobians(X, p, z)[0], T)
    num_point = numerical_point_jacobian(lambda q: factors.body_shot_error_and_jacobians(T, q, z)[0], p)
    assert relative_difference(H_pose, num_pose) < 1e-6
    assert relative_difference(H_point, num_point) < 1e-6


MASKS = [(1, 1, 1), (1, 0, 0), (0, 1, 1), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1)]


@pytest.mark.parametrize("mask", MASKS)
def test_fast_partial_shot_factor_equals_reference(mask: tuple[int, int, int]) -> None:
    """Information (whitened Gram matrix) and gradient of the fast factor (GTSAM's C++ Range/
    Bearing/BearingRange where one exists) equal the reference CustomFactor's near the measurement.
    (Far from it they differ at second order: the Unit3 tangent is mapped at the measured bearing.)"""
    rng = np.random.default_rng(sum(m << k for k, m in enumerate(mask)))
    T = random_pose(rng)
    p = T.translation() + rng.uniform(-60, 60, 3)
    z = shot_from_offset(T.rotation().matrix().T @ (p - T.translation())) + rng.normal(0, 2e-7, 3)
    z[np.array(mask) == 0] = np.nan
    sig = np.array([0.004, 2e-5, 3e-5])
    values = gtsam.Values()
    values.insert(1, T)
    values.insert(2, p)
    fast = factors.fast_partial_shot_factor(1, 2, z, sig)
    reference = factors.reference_shot_factor(1, 2, z, sig, frame="instrument")
    expected_type = {
        (1, 1, 1): gtsam.BearingRangeFactor3D,
        (1, 0, 0): gtsam.RangeFactor3D,
        (0, 1, 1): gtsam.BearingFactor3D,
    }
    if mask in expected_type:
        assert isinstance(fast, expected_type[mask])
    assert fast.error(values) == pytest.approx(reference.error(values), rel=1e-3)
    A_fast, b_fast = fast.linearize(values).jacobian()
    A_ref, b_ref = reference.linearize(values).jacobian()
    # the Unit3 tangent basis differs from (az, el) by a rotation: compare Gram matrices and b norms
    assert np.allclose(A_fast.T @ A_fast, A_ref.T @ A_ref, rtol=1e-5, atol=1e-6 * np.abs(A_ref.T @ A_ref).max())
    assert np.allclose(A_fast.T @ b_fast, A_ref.T @ b_ref, rtol=1e-3, atol=1e-3 * np.abs(A_ref.T @ b_ref).max())


# --- a total-station network: setups over points, instrument and target heights -------------------

MARKS = {
    "A": (0.0, 0.0, 100.0),
    "B": (300.0, 40.0, 104.0),
    "C": (120.0, 260.0, 98.0),
    "N1": (150.0, 90.0, 101.5),
    "N2": (230.0, 200.0, 99.0),
}
SETUPS = [  # station, point, instrument height, yaw, shots (target, target height, which components)
    ("A1", "A", 1.55, 0.3, [("B", 0.0, "d"), ("N1", 1.5, "rde"), ("C", 0.0, "d")]),
    ("N1a", "N1", 1.60, -1.1, [("A", 1.5, "rde"), ("B", 1.3, "rde"), ("N2", 1.5, "rde"), ("C", 0.0, "d")]),
    ("N1b", "N1", 1.40, 2.0, [("A", 1.5, "rde"), ("N2", 1.5, "re"), ("C", 1.5, "de")]),  # a second setup on N1
    ("N2a", "N2", 1.62, 0.7, [("N1", 1.5, "rde"), ("C", 1.5, "rde"), ("B", 0.0, "d")]),
]


def network_log(rng: np.random.Generator | None) -> CampaignLog:
    sig = np.array([0.002, 1.5e-5, 1.5e-5])
    stations, targets, z, heights = [], [], [], []
    for station, point, hi, yaw, shots in SETUPS:
        instrument = np.array(MARKS[point]) + [0, 0, hi]
        for target, ht, kinds in shots:
            d = np.array(MARKS[target]) + [0, 0, ht] - instrument
            c, s = np.cos(yaw), np.sin(yaw)
            rae = shot_from_offset(np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]))
            if rng is not None:
                rae = rae + rng.normal(size=3) * sig
            rae[[k not in kinds for k in "rde"]] = np.nan
            stations.append(station)
            targets.append(target)
            z.append(rae)
            heights.append(ht)
    fixed = np.zeros(3)
    control = {m: ControlEntry(m, np.array(MARKS[m]), None, fixed, 0.0) for m in ("A", "B", "C")}
    return CampaignLog(
        stations,
        targets,
        np.array(z),
        np.tile(sig, (len(z), 1)),
        {s[0]: (0.0, 0.0) for s in SETUPS},
        {s[0]: (1e-4, 1e-4) for s in SETUPS},
        control,
        settings=LogSettings(),
        shot_target_height_m=np.array(heights),
        station_point={s[0]: s[1] for s in SETUPS},
        station_instrument_height_m={s[0]: s[2] for s in SETUPS},
    )


@pytest.mark.parametrize("model", ["fast", "reference"])
def test_network_without_noise_solves_to_the_truth(model: str) -> None:
    solution = solve(network_log(None), model=model)
    for name in ("N1", "N2"):
        assert np.abs(solution.position(name) - MARKS[name]).max() < 1e-6
    assert np.abs(solution.position("N1b") - (np.array(MARKS["N1"]) + [0, 0, 1.40])).max() < 1e-6
    assert solution.yaw("N1b") == pytest.approx(2.0, abs=1e-8)


def test_network_round_trips_through_the_log_folder(tmp_path) -> None:
    log = network_log(np.random.default_rng(3))
    again = read_log(write_log(log, tmp_path / "net"))
    assert (tmp_path / "net" / "log.yaml").is_file()
    assert np.array_equal(np.isnan(again.shots_rae), np.isnan(log.shots_rae))
    assert np.allclose(np.nan_to_num(again.shots_rae), np.nan_to_num(log.shots_rae), rtol=0, atol=0)
    assert np.array_equal(again.shot_target_height_m, log.shot_target_height_m)
    assert (
        again.station_point == log.station_point
        and again.station_instrument_height_m == log.station_instrument_height_m
    )
    a, b = solve(log), solve(again)
    assert np.array_equal(a.position("N2"), b.position("N2"))
    fast, reference = solve(again), solve(again, model="reference")
    assert np.abs(fast.position("N2") - reference.position("N2")).max() < 1e-7
    assert np.allclose(np.diag(fast.covariance("N2")), np.diag(reference.covariance("N2")), rtol=0.01)


def test_network_monte_carlo_covariance_is_consistent() -> None:
    rng = np.random.default_rng(5)
    errors, covariances = [], []
    for _ in range(100):
        solution = solve(network_log(rng))
        errors.append(solution.position("N2") - MARKS["N2"])
        covariances.append(solution.covariance("N2"))
    nees = np.array([e @ np.linalg.solve(C, e) for e, C in zip(errors, covariances, strict=True)])
    assert abs(nees.mean() - 3.0) < 3 * np.sqrt(6.0 / len(nees))


V2_BAD = {
    "unknown setting": ("log.yaml", "format_version: 2\nshot_fram: instrument\n", "log.yaml: shot_fram"),
    "bad frame": ("log.yaml", "shot_frame: tilted\n", "log.yaml: shot_frame"),
    "bad alpha": ("log.yaml", "tests: {alpha: 1.5}\n", "log.yaml: tests.alpha"),
}


@pytest.mark.parametrize("case", sorted(V2_BAD))
def test_bad_settings_give_one_line(tmp_path, case: str) -> None:
    folder = write_log(network_log(None), tmp_path / "net")
    name, text, expected = V2_BAD[case]
    (folder / name).write_text(text)
    with pytest.raises(LogFormatError) as info:
        read_log(folder)
    assert expected in str(info.value) and "\n" not in str(info.value)


def test_all_empty_shot_and_version_1_empty_cell(tmp_path) -> None:
    folder = write_log(network_log(None), tmp_path / "net")
    lines = (folder / "shots.csv").read_text().splitlines()
    cells = lines[2].split(",")
    cells[2:5] = ["", "", ""]
    lines[2] = ",".join(cells)
    (folder / "shots.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match="shots.csv: row 3: range_m, azimuth_rad and elevation_rad are all empty"):
        read_log(folder)
    (folder / "log.yaml").unlink()  # format 1: an empty cell is an error, and so are the new columns
    with pytest.raises(LogFormatError, match="shots.csv: unknown column"):
        read_log(folder)


def test_levelled_settings_read_as_before(tmp_path) -> None:
    log = simulate(scenario(n_stops=4)).log
    folder = write_log(log, tmp_path / "v1")
    assert not (folder / "log.yaml").exists()
    (folder / "log.yaml").write_text("format_version: 2\nshot_frame: levelled\n")
    assert np.array_equal(solve(read_log(folder)).position("P0003"), solve(log).position("P0003"))
