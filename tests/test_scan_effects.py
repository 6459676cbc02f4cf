"""Scanner effects of the simulated LMS200 + yaw table against their stated models."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scan import ScannerEffectsConfig, _edges, grid_shape, simulate_scan
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.terrain import TerrainConfig


def walls(*boxes: dict) -> SceneRaycaster:
    return SceneRaycaster.from_scene(SceneConfig.model_validate({"boxes": list(boxes)}), TerrainConfig())


def wall(distance_m: float) -> dict:
    return {"center_xyz_m": [distance_m + 0.5, 0.0, 0.0], "size_xyz_m": [1.0, 1000.0, 1000.0]}


def bare(**overrides: object) -> LaserScannerConfig:
    fields: dict[str, object] = dict(
        range_sigma_m=0.0, mount_xyz_m=(0.0, 0.0, 0.0), body_mask=None, slit_step_deg=1.0, table_step_deg=2.0
    )
    fields.update(overrides)
    return LaserScannerConfig.model_validate(fields)


def horizontal_beams(scan, config: LaserScannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(table angle, measured range) of the elevation-0 beams that returned."""
    n_table, n_beams = grid_shape(config)
    d = config.directions_scanner()[scan.ray_index]
    level = np.abs(d[:, 2]) < 1e-9
    psi = np.arctan2(d[level, 1], d[level, 0])
    return psi, scan.ranges_m[level]


def test_range_bias_and_axis_offset_shift_ranges_exactly() -> None:
    d, bias, offset = 10.0, 0.015, 0.02
    config = bare()
    plain = simulate_scan(walls(wall(d)), np.eye(4), config, np.random.default_rng(0))
    biased = simulate_scan(
        walls(wall(d)), np.eye(4), config, np.random.default_rng(0), ScannerEffectsConfig(range_bias_m=bias)
    )
    np.testing.assert_allclose(biased.ranges_m - plain.ranges_m, bias, atol=2e-5)
    # Optical centre `offset` ahead of the axis along the slit: a level beam starts `offset` closer to
    # the wall along its own direction, so its range is d / cos(psi) - offset (reported unmodelled).
    shifted = simulate_scan(
        walls(wall(d)),
        np.eye(4),
        config,
        np.random.default_rng(0),
        ScannerEffectsConfig(axis_offset_m=(offset, 0.0, 0.0)),
    )
    psi, r = horizontal_beams(shifted, config)
    front = np.abs(psi) < np.deg2rad(60)
    np.testing.assert_allclose(r[front], d / np.cos(psi[front]) - offset, atol=5e-4)


def test_encoder_error_has_its_stated_sigma() -> None:
    """A table-angle error eps turns a level beam at psi: range d / cos(psi + eps) on a wall at x = d."""
    d, sigma_deg = 10.0, 0.05
    config = bare()
    scan = simulate_scan(
        walls(wall(d)), np.eye(4), config, np.random.default_rng(1), ScannerEffectsConfig(encoder_sigma_deg=sigma_deg)
    )
    psi, r = horizontal_beams(scan, config)
    use = (np.abs(psi) > np.deg2rad(15)) & (np.abs(psi) < np.deg2rad(70))
    eps = np.arccos(np.clip(d / r[use], -1, 1)) * np.sign(psi[use]) - psi[use]
    n = len(eps)
    ratio = np.var(eps) / np.deg2rad(sigma_deg) ** 2
    assert n > 40 and chi2.ppf(1e-4, n - 1) / (n - 1) < ratio < chi2.ppf(1 - 1e-4, n - 1) / (n - 1)


PANEL_X_M, WALL_X_M = 5.0, 6.0  # a thin panel's front face before a far wall; the panel's edge at 1 m


def panel_scene(edge: str) -> SceneRaycaster:
    """A 1 mm panel at x = 5 covering y > 1 (vertical edge) or z > 1 (horizontal edge), a wall at x = 6."""
    centre, size = [PANEL_X_M + 0.0005, 0.0, 0.0], [0.001, 1000.0, 1000.0]
    axis = 1 if edge == "vertical" else 2
    centre[axis], size[axis] = 251.0, 500.0
    return walls({"center_xyz_m": centre, "size_xyz_m": size}, wall(WALL_X_M))


def analytic_ranges(config: LaserScannerConfig, edge: str) -> tuple[np.ndarray, np.ndarray]:
    """(n_table, n_beams) true range of every ray from the scene's geometry alone (inf: a miss), and on-panel."""
    d = config.directions_scanner()
    lateral = d[:, 1] if edge == "vertical" else d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        on_panel = (d[:, 0] > 0) & (PANEL_X_M * lateral / d[:, 0] >= 1.0)
        r = np.where(on_panel, PANEL_X_M, WALL_X_M) / d[:, 0]
        hit = (d[:, 0] > 0) & np.all(np.abs(r[:, None] * d[:, 1:]) < 499.0, axis=1)
    shape = grid_shape(config)
    return np.where(hit, r, np.inf).reshape(shape), on_panel.reshape(shape)


def across_edge_pairs(
    r: np.ndarray, on_panel: np.ndarray, effects: ScannerEffectsConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per grid axis (table, slit): the (first, second) beams of the pairs the stated model calls an edge.

    One beam on the panel, one on the wall, a gap in the band, and (the model's test for a
    discontinuity rather than a steep surface) a gap over 4x the steps of the pairs before and after
    along the same axis, which exist and hit.  Written pair by pair from the geometry's ranges.
    """
    pairs = []
    for axis in (0, 1):
        first, second = [], []
        step = (1, 0) if axis == 0 else (0, 1)
        for i, j in zip(*np.nonzero(np.isfinite(r)), strict=True):
            k = (i + step[0], j + step[1])
            if k[0] >= r.shape[0] or k[1] >= r.shape[1] or on_panel[i, j] == on_panel[k]:
                continue
            gap = abs(r[i, j] - r[k])
            if not (effects.mixed_pixel_min_gap_m < gap < effects.mixed_pixel_max_gap_m) or not np.isfinite(gap):
                continue
            before, after = (i - step[0], j - step[1]), (k[0] + step[0], k[1] + step[1])
            if min(before) >= 0 and not abs(r[before] - r[i, j]) * 4 < gap:
                continue
            if after[0] < r.shape[0] and after[1] < r.shape[1] and not abs(r[after] - r[k]) * 4 < gap:
                continue
            first.append((i, j))
            second.append(k)
        pairs.append((np.array(first, int).reshape(-1, 2), np.array(second, int).reshape(-1, 2)))
    return pairs


@pytest.mark.parametrize("edge", ["vertical", "horizontal"])
def test_edge_finder_finds_exactly_the_pairs_across_the_panel_edge(edge: str) -> None:
    """On the geometry's own ranges the finder returns the across-edge pairs: none on the smooth wall."""
    config, effects = bare(), ScannerEffectsConfig(beam_divergence_mrad=4.4)
    r64, on_panel = analytic_ranges(config, edge)
    r = r64.astype(np.float32)
    expected = across_edge_pairs(r64, on_panel, effects)
    for axis, pairs in ((0, r[:-1, :]), (1, r[:, :-1])):
        found = np.stack(np.unravel_index(_edges(r, axis, effects), pairs.shape), 1)
        np.testing.assert_array_equal(found, expected[axis][0])
    n0, n1 = len(expected[0][0]), len(expected[1][0])
    assert (n0 > 100 and n1 == 0) if edge == "vertical" else (n1 > 50 and n0 > 5)


def edges_by_the_rule(a: np.ndarray, b: np.ndarray, axis: int, effects: ScannerEffectsConfig) -> np.ndarray:
    """The edge rule written out on whole float32 arrays (band test, then each neighbour; misses are nan)."""
    mid = 0.5 * (effects.mixed_pixel_min_gap_m + effects.mixed_pixel_max_gap_m)
    half = 0.5 * (effects.mixed_pixel_max_gap_m - effects.mixed_pixel_min_gap_m)
    with np.errstate(invalid="ignore"):
        gap = np.abs(a - b)
        edge = np.abs(gap - mid) < half
        lead, rest = (np.s_[:, 1:], np.s_[:, :-1]) if axis == 1 else (np.s_[1:, :], np.s_[:-1, :])
        edge[lead] &= gap[lead] > gap[rest] * 4.0  # the step before
        edge[rest] &= gap[rest] > gap[lead] * 4.0  # the step after
    return np.flatnonzero(edge)


@pytest.mark.parametrize("shape", [(40, 30), (1, 7), (7, 1), (2, 2)])
def test_edge_finder_is_the_rule_on_rough_ranges_with_misses(shape: tuple[int, int]) -> None:
    """Random depth jumps, ties, misses (inf) and gaps on the band's limits: the same pairs as the rule."""
    rng = np.random.default_rng(11)
    effects = ScannerEffectsConfig(beam_divergence_mrad=4.4, mixed_pixel_min_gap_m=0.05, mixed_pixel_max_gap_m=2.0)
    for _ in range(20):
        r = 5.0 + rng.choice([0.0, 0.01, 0.05, 0.3, 1.0, 2.0, 3.0], size=shape) * rng.choice([-1, 1], size=shape)
        r = r.astype(np.float32)
        r[rng.random(shape) < 0.1] = np.inf
        for axis, (a, b) in ((0, (r[:-1, :], r[1:, :])), (1, (r[:, :-1], r[:, 1:]))):
            expected = edges_by_the_rule(a, b, axis, effects)
            np.testing.assert_array_equal(_edges(r, axis, effects), expected)
    assert shape != (40, 30) or len(expected) > 0  # the comparison is not vacuous


@pytest.mark.parametrize("edge", ["vertical", "horizontal"])
def test_mixed_pixels_follow_the_footprint_model(edge: str) -> None:
    """Count, weight and side of the mixed returns against the stated model.

    A pair across an edge mixes with probability divergence / (its axis's beam spacing), into
    ``w r_a + (1 - w) r_b`` with ``w ~ U(0, 1)``, given to either beam with probability 1/2.
    Expected pairs come from the scene's geometry (:func:`analytic_ranges`), not from the raycaster.
    """
    from scipy.stats import kstest

    config, effects = bare(), ScannerEffectsConfig(beam_divergence_mrad=4.4)
    raycaster = panel_scene(edge)
    r, on_panel = analytic_ranges(config, edge)
    pairs = across_edge_pairs(r, on_panel, effects)
    p_axis = [4.4e-3 / np.deg2rad(config.table_step_deg), 4.4e-3 / np.deg2rad(config.slit_step_deg)]
    expected = sum(p * len(a) for p, (a, _) in zip(p_axis, pairs, strict=True))
    variance = sum(p * (1 - p) * len(a) for p, (a, _) in zip(p_axis, pairs, strict=True))
    n_seeds, counts, weights, lower_side = 30, [], [], []
    single = {}  # ray -> its pair, for rays in exactly one across-edge pair
    for a, b in pairs:
        for ra, rb in zip(map(tuple, a), map(tuple, b), strict=True):
            for ray in (ra, rb):
                single[ray] = None if ray in single else (ra, rb)
    for seed in range(n_seeds):
        scan = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(seed), effects)
        truth = r.reshape(-1)[scan.ray_index]
        mixed = np.flatnonzero(np.abs(scan.ranges_m - truth) > 1e-3)
        counts.append(len(mixed))
        for k in mixed:
            ray = tuple(int(v) for v in np.unravel_index(scan.ray_index[k], r.shape))
            pair = single.get(ray)
            assert ray in single, f"mixed return at {ray} is not in an across-edge pair"
            if pair is None:
                continue
            ra, rb = r[pair[0]], r[pair[1]]
            weights.append((scan.ranges_m[k] - rb) / (ra - rb))
            lower_side.append(ray == pair[0])
    # Returns with w within 1e-3 / gap of 0 or 1 are not counted as mixed: < 0.2 % of them.
    assert abs(np.mean(counts) - expected) < 4 * np.sqrt(variance / n_seeds) + 0.002 * expected
    assert kstest(weights, "uniform").pvalue > 1e-3 and len(weights) > 200
    n = len(lower_side)
    assert abs(np.mean(lower_side) - 0.5) < 4 * np.sqrt(0.25 / n)


def test_mixed_pixel_probability_uses_each_axis_spacing() -> None:
    """The same edge seen with a coarser table step mixes proportionally less often across table positions."""
    effects = ScannerEffectsConfig(beam_divergence_mrad=4.4)
    raycaster = panel_scene("vertical")
    rates = []
    for step_deg in (1.0, 4.0):
        config = bare(table_step_deg=step_deg)
        r, on_panel = analytic_ranges(config, "vertical")
        n_pairs = len(across_edge_pairs(r, on_panel, effects)[0][0])
        mixed = 0
        for seed in range(20):
            scan = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(seed), effects)
            mixed += int(np.sum(np.abs(scan.ranges_m - r.reshape(-1)[scan.ray_index]) > 1e-3))
        rates.append(mixed / (20 * n_pairs))
        p = 4.4e-3 / np.deg2rad(step_deg)
        assert abs(rates[-1] - p) < 4 * np.sqrt(p * (1 - p) / (20 * n_pairs)) + 0.002 * p


@pytest.mark.parametrize("decimation", [1, 4])
def test_no_effects_keep_the_nominal_scan(decimation: int) -> None:
    config = LaserScannerConfig(decimation=decimation, range_sigma_m=0.0)
    a = simulate_scan(walls(wall(7.0)), np.eye(4), config, np.random.default_rng(0))
    b = simulate_scan(walls(wall(7.0)), np.eye(4), config, np.random.default_rng(0), ScannerEffectsConfig())
    np.testing.assert_array_equal(a.points_scanner_xyz, b.points_scanner_xyz)
    assert a.n_rays == len(config.directions_scanner())
