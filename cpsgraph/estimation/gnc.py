"""Graduated non-convexity with the truncated-least-squares loss (Yang, Antonante, Tzoumas, Carlone
2020, "Graduated Non-Convexity for Robust Spatial Perception"), over any factor of the graph.

GTSAM has it as ``GncOptimizer``, but that class re-weights a factor by cloning it with a new noise
model (``makeWeightedGraph`` -> ``NoiseModelFactor::cloneWithNewNoiseModel`` -> ``clone()``), and a
Python ``CustomFactor`` has no ``clone()`` in GTSAM 4.3's bindings: "NonlinearFactor::clone():
Attempting to clone factor with no clone() implemented!" (measured: a one-factor graph fails in the
constructor).  Every log with a horizontal distance, a partial shot, a tie set other than one whole
vector or coordinate, or the reference model has such factors.  So the loop is GTSAM's own
(``GncOptimizer<GncLMParams>::optimize``, Linear scheduler, TLS) written over the product's factors:
a factor of weight w is its whitened linearisation times √w (a CustomFactor wrapping it: no clone
needed), weight 1 the factor itself, weight 0 left out.  On a graph of C++ factors it gives GTSAM's
``GncLMOptimizer`` weights and values (tests/test_gnc.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from cpsgraph.estimation.quantiles import chi2_ppf
from cpsgraph.geometry import FloatArray

# GncParams' defaults (GTSAM 4.3): mu grows by this factor per iteration (Linear scheduler), the loop
# stops when the cost changes by less than RELATIVE_COST_TOL or every weight is within WEIGHTS_TOL of
# 0 or 1, after at most MAX_ITERATIONS.
MU_STEP = 1.4
RELATIVE_COST_TOL = 1e-5
WEIGHTS_TOL = 1e-4
MAX_ITERATIONS = 100


@dataclass
class GncResult:
    values: gtsam.Values
    weights: FloatArray  # per factor of the graph (1 for the known inliers)
    iterations: int


def _weighted(factor: gtsam.NonlinearFactor, weight: float, dims: dict[int, int]) -> gtsam.CustomFactor:
    """``factor`` with its information times ``weight``: its whitened rows times √weight."""
    root = math.sqrt(weight)
    keys = list(factor.keys())
    splits = np.cumsum([dims[k] for k in keys])[:-1]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        A, b = factor.linearize(values).jacobian()  # whitened; b is minus the whitened error
        if H is not None:
            for n, block in enumerate(np.split(A, splits, axis=1)):
                H[n] = np.ascontiguousarray(root * block)
        return -root * np.asarray(b, float)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(factor.dim()), keys, error)


def _weighted_graph(
    graph: gtsam.NonlinearFactorGraph, weights: FloatArray, dims: dict[int, int]
) -> gtsam.NonlinearFactorGraph:
    out = gtsam.NonlinearFactorGraph()
    for k in range(graph.size()):
        factor = graph.at(k)
        if factor is None or weights[k] == 0.0:
            continue
        out.add(factor if weights[k] == 1.0 else _weighted(factor, float(weights[k]), dims))
    return out


def _errors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, index: list[int]) -> FloatArray:
    """0.5 ||whitened error||² of each factor ``index``."""
    return np.array([graph.at(k).error(values) for k in index])


def _initial_mu(u2: FloatArray, barc2: FloatArray) -> float:
    """GTSAM's initializeMu (TLS, Remark 5 of the paper): the least barc²/(2 u² - barc²) over the
    factors beyond their threshold, at least 1e-6; -1 when none is (least squares is the answer)."""
    excess = 2.0 * u2 - barc2
    mu = float(np.min(barc2[excess > 0] / excess[excess > 0])) if (excess > 0).any() else math.inf
    if 0.0 <= mu < 1e-6:
        mu = 1e-6
    return mu if mu > 0 and math.isfinite(mu) else -1.0


def _tls_weights(u2: FloatArray, barc2: FloatArray, mu: float) -> FloatArray:
    """Equation (14) of the paper (GTSAM's calculateWeights, TLS, Linear scheduler)."""
    upper, lower = (mu + 1.0) / mu * barc2, mu / (mu + 1.0) * barc2
    with np.errstate(divide="ignore"):
        transition = np.clip(np.sqrt(barc2 * mu * (mu + 1.0) / u2) - mu, 0.0, 1.0)
    return np.where(u2 >= upper, 0.0, np.where(u2 <= lower, 1.0, transition))


def gnc_tls(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    observations: list[int],
    dims: dict[int, int],
    params: gtsam.LevenbergMarquardtParams,
    inlier_probability: float,
) -> GncResult:
    """GNC-TLS over the factors ``observations`` (the others known inliers), each an inlier while its
    0.5 ||whitened error||² is below 0.5 χ²_dim(inlier_probability); LM (``params``) from ``initial``
    at every step, as GTSAM does.  ``dims``: the tangent width of every key."""
    weights = np.ones(graph.size())
    barc2 = np.array([0.5 * chi2_ppf(inlier_probability, graph.at(k).dim()) for k in observations])
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    mu = _initial_mu(_errors(graph, initial, observations), barc2)
    if mu <= 0 or not observations:
        return GncResult(result, weights, 0)
    prev_cost = graph.error(result)
    for iteration in range(1, MAX_ITERATIONS + 1):
        weights[observations] = _tls_weights(_errors(graph, result, observations), barc2, mu)
        weighted = _weighted_graph(graph, weights, dims)
        result = gtsam.LevenbergMarquardtOptimizer(weighted, initial, params).optimize()
        cost = weighted.error(result)
        if (
            abs(cost - prev_cost) / max(prev_cost, 1e-7) < RELATIVE_COST_TOL
            or np.abs(weights - np.round(weights)).max() <= WEIGHTS_TOL
        ):
            return GncResult(result, weights, iteration)
        mu *= MU_STEP
        prev_cost = cost
    return GncResult(result, weights, MAX_ITERATIONS)
