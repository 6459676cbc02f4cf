"""The quality control's shot rows, built for all shots at once (numpy over stacked poses), are the
rows the shot model gives shot by shot: :func:`cpsgraph.estimation.kinds.error_and_jacobians`, the
function the graph's factors and snooping's per-component factors use, called once per shot.
Levelled and instrument frames, partial shots, target heights (prism variables or not), horizontal
distances, excluded components, repeated shots and Gama imports; the whitened rows equal to 1e-12 of
their largest entry, the errors to 1e-14 of the measured value (rounding)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cpsgraph import solve
from cpsgraph.campaign import kinds as log_kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.estimation import kinds, quality
from cpsgraph.estimation.build import BuiltGraph, build_graph
from cpsgraph.estimation.screening import screened_gama_import
from cpsgraph.sim.instrument_frame import instrument_frame_log
from cpsgraph.sim.simulate import simulate

from helpers import scenario, with_hdist

GAMA = Path(__file__).parent / "data" / "gama"


def _reference_rows(built: BuiltGraph, values, excluded: frozenset) -> list[tuple]:  # noqa: ANN001
    """Shot by shot: (shot, [(key, width)...], whitened row over those keys, whitened error, raw error)."""
    log = built.log
    frame = quality.shot_frame(built)
    measured = log_kinds.measured_values(log)
    sigmas = log_kinds.measured_sigmas(log)
    heights = quality.target_heights(built)
    out = []
    for i, f in enumerate(quality.shot_factor_ids(built)):
        keys = list(built.graph.at(f).keys())
        pose = values.atPose3(keys[0])
        mark = np.asarray(values.atPoint3(keys[1]), float)
        lift = heights[i] if keys[1] == built.keys[log.shot_target[i]] else 0.0
        prism = mark + np.array([0.0, 0.0, lift])
        rows = [k for k in range(len(kinds.KINDS)) if math.isfinite(measured[i, k]) and (i, k) not in excluded]
        if not rows:
            continue
        error, H_pose, H_point = kinds.error_and_jacobians(frame, pose, prism, mark, measured[i], rows)
        for j, k in enumerate(rows):
            s = sigmas[i, k]
            out.append((i, keys, np.concatenate([H_pose[j], H_point[j]]) / s, error[j] / s, error[j]))
    return out


def _compare(built: BuiltGraph, values, excluded: frozenset = frozenset()) -> int:  # noqa: ANN001
    D = quality.design(built, values, excluded)
    column = {(name, dim): j for j, (name, dim) in enumerate(zip(D.names, D.dims, strict=True))}
    name_of = {key: name for name, key in built.keys.items()}
    reference = _reference_rows(built, values, excluded)
    assert len(D.components) == len(reference)
    A = D.A.tocsr()
    scale = max(float(abs(A[: len(reference)]).max()), 1.0)
    for r, (shot, keys, row, e_w, e) in enumerate(reference):
        expected = np.zeros(A.shape[1])
        cols = [column[(name_of[k], d)] for k in keys for d in range(6 if built.is_station(name_of[k]) else 3)]
        expected[cols] = row
        got = A[r].toarray().ravel()
        assert np.abs(got - expected).max() <= 1e-12 * scale, (shot, r)
        c = D.components[r]
        # the errors to rounding of the measured value (an azimuth's 4e-16 rad is 2e-11 whitened)
        assert c.shot == shot and abs(c.residual - e) <= 1e-14 * max(1.0, abs(c.observed))
        assert abs(D.e[r] - e_w) <= 1e-14 * max(1.0, abs(c.observed)) / c.sigma
        k = kinds.index_of(c.component)
        assert c.sigma == log_kinds.measured_sigmas(built.log)[shot, k]
        assert c.observed == log_kinds.measured_values(built.log)[shot, k]
        assert c.row == quality.shot_rows(built)[shot]
    shot_groups = quality._component_groups(D)  # noqa: SLF001
    assert [D.components[g.lo].shot for g in shot_groups] == sorted({c.shot for c in D.components})
    for g in shot_groups:
        assert {D.components[k].shot for k in range(g.lo, g.hi)} == {D.components[g.lo].shot}
        dense = A[g.lo : g.hi].toarray()
        for key, block in zip(g.keys, g.blocks, strict=True):
            cols = [column[(name_of[key], d)] for d in range(block.shape[1])]
            assert np.array_equal(dense[:, cols], block)
    return len(reference)


def _solved(log: CampaignLog, model: str = "fast"):  # noqa: ANN202
    built = build_graph(log, model)
    return built, solve(log, model=model).values


@pytest.fixture(scope="module")
def campaign():  # noqa: ANN201
    return simulate(scenario(n_stops=8, children=((5.0, 10.0), (5.0, -10.0), (-4.0, 12.0)), slope=(0.12, 0.05)))


def _awkward(log: CampaignLog) -> CampaignLog:
    """Partial shots (range only, angles only, one angle), target heights, a repeated shot."""
    n = log.n_shots
    out = log.with_shots([*range(6), 5, *range(6, n)])  # shot 5 twice in a row: two factors on the same keys
    out.shots_rae[3, 0] = np.nan
    out.shots_rae[6, 1:] = np.nan
    out.shots_rae[9, 2] = np.nan
    out.shot_target_height_m[[2, 7, 11]] = [1.5, 0.3, 2.1]
    return out


def test_levelled_rows_equal_the_shot_model_shot_by_shot(campaign) -> None:  # noqa: ANN001
    for model in ("fast", "reference"):
        assert _compare(*_solved(campaign.log, model)) == 3 * campaign.log.n_shots


def test_partial_shots_heights_repeats_and_horizontal_distances(campaign) -> None:  # noqa: ANN001
    log = _awkward(with_hdist(campaign))
    log.shot_parts["hdistance"][[4, 8], 0] = np.nan
    built, values = _solved(log)
    n = _compare(built, values)
    assert n == int(np.isfinite(log_kinds.measured_values(log)).sum())
    excluded = frozenset({(1, 0), (2, 3), (10, 1), (10, 2), (10, 0), (10, 3)})  # shot 10 wholly removed
    assert _compare(built, values, excluded) == n - len(excluded)


def test_target_heights_on_a_factor_that_ends_on_the_mark(campaign) -> None:  # noqa: ANN001
    """A graph whose shots end on the marks while the log has target heights (no prism variables):
    the rows see the prism at its height above the mark, as shot by shot."""
    log = _awkward(campaign.log)
    flat = dataclasses.replace(log, shot_target_height_m=np.zeros(log.n_shots))
    built, values = _solved(flat)
    assert _compare(dataclasses.replace(built, log=log), values) > 0
    lifted = quality.design(dataclasses.replace(built, log=log), values)
    assert not np.allclose(lifted.e, quality.design(built, values).e)


def test_instrument_frame_rows(campaign) -> None:  # noqa: ANN001
    log = _awkward(instrument_frame_log(campaign, np.random.default_rng(1)))
    assert _compare(*_solved(log)) > 0


@pytest.mark.parametrize("name", ["gama-local.gkf", "zoltan-test_3d_dms.gkf"])
def test_gama_imports(name: str) -> None:
    log = screened_gama_import(GAMA / name, heights="gama").log
    assert _compare(*_solved(log)) > 0


def test_coincident_horizontal_distance_is_refused_as_before(campaign) -> None:  # noqa: ANN001
    log = with_hdist(campaign)
    built, values = _solved(log)
    shot = 0
    p = values.atPoint3(built.keys[log.shot_target[shot]])
    pose = values.atPose3(built.keys[log.shot_station[shot]])
    values.update(built.keys[log.shot_target[shot]], np.array([*pose.translation()[:2], p[2]]))
    with pytest.raises(quality.GraphError, match="horizontal distance between coincident points"):
        quality.design(built, values)


def test_target_on_the_stops_vertical_is_refused_by_name(campaign) -> None:  # noqa: ANN001
    """A measured polar shot whose target is moved plumb above its stop has no azimuth Jacobian: one error
    naming the shot (before, NaN rows went on into the quality control with a divide warning)."""
    log = campaign.log
    built, values = _solved(log)
    shot = 0
    p = values.atPoint3(built.keys[log.shot_target[shot]])
    pose = values.atPose3(built.keys[log.shot_station[shot]])
    values.update(built.keys[log.shot_target[shot]], np.array([*pose.translation()[:2], p[2]]))
    with (
        np.errstate(all="raise"),
        pytest.raises(quality.GraphError, match=r"shot \d+: the target lies on the stop's vertical"),
    ):
        quality.design(built, values)


def _reference_information_one_by_one(D, columns):  # noqa: ANN001, ANN202
    """The rank test's reference information by its definition, variable by variable."""
    loose: dict = {}
    tight: dict = {}
    for g in D.groups:
        rows_tight = D.tight[g.lo : g.hi]
        for key, block in zip(g.keys, g.blocks, strict=True):
            if (~rows_tight).any():
                loose.setdefault(key, []).append(block[~rows_tight].T @ block[~rows_tight])
            if rows_tight.any():
                tight.setdefault(key, []).append(block[rows_tight].T @ block[rows_tight])
    out = {}
    for key, cols in columns.items():
        n = len(cols)
        B = quality._typical_information(loose[key]) if key in loose else np.zeros((n, n))  # noqa: SLF001
        null = quality._null_basis(B)  # noqa: SLF001
        if null.shape[1] and key in tight:
            T = null.T @ np.mean(tight[key], axis=0) @ null
            B = B + null @ T @ null.T
            null = null @ quality._null_basis(T)  # noqa: SLF001
        out[key] = (B + null @ null.T, null)
    return out


@pytest.mark.parametrize("case", ["levelled", "awkward", "instrument", "gama-local.gkf", "zoltan-test_3d_dms.gkf"])
def test_reference_information_all_at_once_equals_one_by_one(campaign, case: str) -> None:  # noqa: ANN001
    if case == "levelled":
        log = campaign.log
    elif case == "awkward":
        log = _awkward(with_hdist(campaign))
    elif case == "instrument":
        log = instrument_frame_log(campaign, np.random.default_rng(1))
    else:
        log = screened_gama_import(GAMA / case, heights="gama").log
    built, values = _solved(log)
    D = quality.design(built, values)
    normal = quality._Normal(D, built.keys)  # noqa: SLF001
    got = quality._reference_information(D, normal.columns)  # noqa: SLF001
    expected = _reference_information_one_by_one(D, normal.columns)
    assert got.keys() == expected.keys()
    for key, (B, null) in expected.items():
        scale = max(float(np.abs(B).max()), 1.0)
        assert np.abs(got[key][0] - B).max() <= 1e-12 * scale, key
        assert got[key][1].shape == null.shape, key
        # the same null space (the basis may differ by signs or a rotation within it)
        assert np.allclose(got[key][1] @ got[key][1].T, null @ null.T, atol=1e-12), key
