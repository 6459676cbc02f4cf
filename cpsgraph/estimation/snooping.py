"""Acting on the quality control: Baarda's data snooping (remove, re-adjust, repeat) and robust
down-weighting of the shot components with GTSAM's M-estimators.

Both replace a shot's factor by per-shot ``CustomFactor``s built on the same shot model as the
quality control (:data:`cpsgraph.estimation.quality.SHOT_MODELS`), so a removed component is
exactly one row less in the adjustment, whatever factor the graph used for the full shot.
"""

from __future__ import annotations

import dataclasses
import logging
from functools import partial
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.factors import hdist_factor, void_factor
from cpsgraph.estimation.quality import (
    COMPONENTS,
    DEFAULT_ALPHA,
    DEFAULT_ALPHA_W,
    HDISTANCE,
    SHOT_MODELS,
    Adjustment,
    ShotModel,
    _height_to_add,
    adjust,
    shot_factor_ids,
    shot_frame,
    shot_keys,
    target_heights,
)
from cpsgraph.estimation.solve import Solution, solve_built
from cpsgraph.geometry import FloatArray

logger = logging.getLogger(__name__)

Robust = Literal["huber", "cauchy"]
# Tuning constants on the whitened residual for 95 % efficiency under Gaussian noise
# (Huber 1981; Holland & Welsch 1977): Huber 1.345, Cauchy 2.3849.
ROBUST_K = {"huber": 1.345, "cauchy": 2.3849}


def _components_callback(
    model: ShotModel,
    measured: FloatArray,
    height_m: float,
    keep: tuple[int, ...],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    keys = this.keys()
    p = np.asarray(values.atPoint3(keys[1]), float) + np.array([0.0, 0.0, height_m])
    error, H_pose, H_point = model(values.atPose3(keys[0]), p, measured)
    rows = list(keep)
    if not rows:  # every component removed: a row with no information keeps the factor slot
        if H is not None:
            H[0] = np.zeros((1, 6))
            H[1] = np.zeros((1, 3))
        return np.zeros(1)
    if H is not None:
        H[0] = np.ascontiguousarray(H_pose[rows])
        H[1] = np.ascontiguousarray(H_point[rows])
    return np.ascontiguousarray(error[rows])


def component_factor(
    built: BuiltGraph, shot: int, keep: tuple[int, ...], robust: Robust | None = None
) -> gtsam.CustomFactor:
    """A factor on the shot's (station, target) keys for the components ``keep`` (0 range, 1
    azimuth, 2 elevation), optionally with a robust noise model."""
    log = built.log
    keys = shot_keys(built, shot)
    sigmas = np.asarray(log.shot_sigmas_rae[shot], float)[list(keep)] if keep else np.ones(1)
    noise = _robust_noise(robust, sigmas)
    measured = np.nan_to_num(np.asarray(log.shots_rae[shot], float))
    model = SHOT_MODELS[shot_frame(built)]
    height = _height_to_add(built, shot, keys, target_heights(built))
    return gtsam.CustomFactor(noise, keys, partial(_components_callback, model, measured, height, tuple(keep)))


def _robust_noise(robust: Robust | None, sigmas: FloatArray) -> gtsam.noiseModel.Base:
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float))
    if robust is not None:
        estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[robust]
        noise = gtsam.noiseModel.Robust.Create(estimator.Create(ROBUST_K[robust]), noise)
    return noise


def _copy(built: BuiltGraph, values: gtsam.Values) -> BuiltGraph:
    graph = gtsam.NonlinearFactorGraph()
    for f in range(built.graph.size()):
        graph.add(built.graph.at(f))
    updates = [(list(ids), list(names)) for ids, names in built.updates]
    return dataclasses.replace(built, graph=graph, initial=values, updates=updates)


def measured_components(built: BuiltGraph, shot: int) -> list[int]:
    return [c for c in range(3) if np.isfinite(built.log.shots_rae[shot][c])]


def without(built: BuiltGraph, excluded: set[tuple[int, int]], values: gtsam.Values) -> BuiltGraph:
    """A copy of the graph with the components ``excluded`` ((shot, component) pairs) removed,
    starting from ``values``; factors are shared, only the touched shots' factors are new."""
    out = _copy(built, values)
    ids = shot_factor_ids(built)
    for shot in sorted({s for s, _ in excluded}):
        keep = tuple(c for c in measured_components(built, shot) if (shot, c) not in excluded)
        out.graph.replace(ids[shot], component_factor(built, shot, keep))
    _without_hdist(built, out, excluded)
    return out


def _without_hdist(built: BuiltGraph, out: BuiltGraph, excluded: set[tuple[int, int]]) -> None:
    """Removed horizontal distances (component 3) leave a row with no information in their slot;
    kept ones of touched hdist-only shots are put back (their slot is the shot's)."""
    hdist_ids = getattr(built, "hdist_factor_index", {})
    for shot in sorted({s for s, _ in excluded}):
        f = hdist_ids.get(shot)
        if f is None:
            continue
        keys = shot_keys(built, shot)
        out.graph.replace(f, void_factor(*keys) if (shot, HDISTANCE) in excluded else built.graph.at(f))


def robustified(built: BuiltGraph, robust: Robust) -> BuiltGraph:
    """A copy whose every shot component is its own factor with a robust noise model (so a blunder
    in one component does not down-weight the other two)."""
    if robust not in ROBUST_K:
        raise GraphError(f"--robust must be one of {', '.join(ROBUST_K)}, not {robust!r}")
    out = _copy(built, built.initial)
    update_of = {f: k for k, (ids, _) in enumerate(out.updates) for f in ids}
    for shot, f in enumerate(shot_factor_ids(built)):
        components = measured_components(built, shot)
        out.graph.replace(f, component_factor(built, shot, tuple(components[:1]), robust))
        for c in components[1:]:
            out.updates[update_of[f]][0].append(out.graph.size())
            out.graph.add(component_factor(built, shot, (c,), robust))
    for shot, f in getattr(built, "hdist_factor_index", {}).items():
        log = built.log
        noise = _robust_noise(robust, np.array([log.shot_sigma_hdist_m[shot]]))
        out.graph.replace(f, hdist_factor(*shot_keys(built, shot), float(log.shot_hdist_m[shot]), 1.0, noise))
    return out


@dataclasses.dataclass
class QualityControlled:
    """A solution with its adjustment statistics (after snooping or robust down-weighting)."""

    solution: Solution
    adjustment: Adjustment
    robust: Robust | None = None


def solve_with_quality_control(
    built: BuiltGraph,
    method: str = "batch",
    *,
    alpha: float = DEFAULT_ALPHA,
    alpha_w: float = DEFAULT_ALPHA_W,
    snoop: bool = False,
    robust: Robust | None = None,
    max_removals: int | None = None,
) -> QualityControlled:
    """Solve, adjust; with ``snoop`` remove the component of largest |w| above the critical value
    and re-adjust until the global test passes or nothing is flagged (each removal recorded)."""
    solving = robustified(built, robust) if robust else built
    solution = solve_built(solving, method)  # type: ignore[arg-type]
    adjustment = adjust(built, solution.values, alpha=alpha, alpha_w=alpha_w)
    excluded: set[tuple[int, int]] = set()
    removed: list[dict[str, object]] = []
    while snoop and not adjustment.global_test.passed and adjustment.suspected:
        if max_removals is not None and len(removed) >= max_removals:
            break
        worst = adjustment.suspected[0]
        trial = excluded | {(worst.shot, COMPONENTS.index(worst.component))}
        try:
            candidate = solve_built(without(solving, trial, solution.values), method)  # type: ignore[arg-type]
            candidate_adjustment = adjust(
                built, candidate.values, alpha=alpha, alpha_w=alpha_w, excluded=frozenset(trial)
            )
        except GraphError as exc:
            logger.warning("snooping stops: removing %s leaves %s", worst.identity(), exc)
            adjustment.notes.append(
                f"not removed (the network would be rank-deficient): row {worst.row} {worst.component}"
            )
            break
        removed.append(worst.identity())
        logger.info("snooping removed row %d %s (w = %.2f)", worst.row, worst.component, worst.w)
        excluded, solution, adjustment = trial, candidate, candidate_adjustment
    adjustment.removed = removed
    return QualityControlled(solution, adjustment, robust)
