"""Consider covariance of a campaign's final stop: the white-noise marginal plus every systematic error.

The solver weighs the shots with their logged (white) sigmas; the simulator also draws systematic
errors (``cpsgraph.sim.error_sources``: EDM zero and cyclic error, prism eccentricity and constant,
prism aiming, inclinometer offset and drift) and applies the deterministic corner-cube geometry.
Schmidt's consider analysis (Schmidt 1966; Bierman, *Factorization Methods for Discrete Sequential
Estimation*, 1977, ch. VIII) adds to the estimator's own covariance what each unmodelled parameter
does to the estimate, linearly:

    C_total = C_white + b b^T + sum_i g_i g_i^T,

``g_i`` the shift of the final stop's solved xy when the i-th systematic draw is one sigma, ``b``
the shift of the noise-free campaign (the deterministic corner-cube offsets).  The sensitivities are
found by finite differences THROUGH the simulator and the solver: the campaign is simulated with
scripted random streams (white noise zero; every systematic draw zero except the one perturbed, by
+1 standard deviation, so the magnitudes are exactly the simulator's), solved, and the final-stop
shift taken.  The EDM cyclic error's phase is uniform on [0, 2 pi): its error
``A sin(2 pi r / P + phi) = A cos(phi) s(r) + A sin(phi) c(r)`` is linear in (cos phi, sin phi),
whose variances are 1/2 each, so four phases (0, pi/2, pi, 3 pi/2) give its covariance and the
bias without it.  One solve per systematic draw: ~5 + 2 per parent stop + 1 per child stop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cpsgraph.estimation.solve import solve
from cpsgraph.geometry import FloatArray
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

LineOfSight = Callable[[FloatArray, FloatArray], bool]

DETERMINISTIC = "prism_tilt_geometry"
CYCLIC = "edm_cyclic"


class ScriptedDraws:
    """A stand-in for ``numpy.random.Generator``: every scalar drawn is ``loc + scale * z[i]``.

    ``z`` maps the index of a scalar draw (in the order the simulator draws) to its value in
    standard deviations; every other draw is 0.  ``uniform`` returns ``phase`` (the EDM cyclic
    error's phase, the only uniform draw).  ``calls`` records (method, first index, size).
    """

    def __init__(self, z: dict[int, float] | None = None, phase: float = 0.0) -> None:
        self.z = dict(z or {})
        self.phase = phase
        self.n = 0
        self.calls: list[tuple[str, int, int]] = []

    def _take(self, method: str, size: Any) -> tuple[np.ndarray, bool]:
        shape = () if size is None else (size,) if np.isscalar(size) else tuple(size)
        k = int(np.prod(shape, dtype=int))
        values = np.array([self.z.get(self.n + i, 0.0) for i in range(k)]).reshape(shape)
        self.calls.append((method, self.n, k))
        self.n += k
        return values, size is None

    def standard_normal(self, size: Any = None) -> Any:
        z, scalar = self._take("standard_normal", size)
        return float(z) if scalar else z

    def normal(self, loc: float = 0.0, scale: float = 1.0, size: Any = None) -> Any:
        z, scalar = self._take("normal", size)
        out = loc + scale * z
        return float(out) if scalar else out

    def uniform(self, low: float = 0.0, high: float = 1.0, size: Any = None) -> Any:
        _, scalar = self._take("uniform", size)
        return self.phase if scalar else np.full(size, self.phase)


@dataclass
class ConsiderBudget:
    """The final stop's horizontal error budget (metres; ``*_cov`` 2x2 in m^2)."""

    white_cov: FloatArray
    bias_xy_m: FloatArray  # deterministic shift of the noise-free campaign (corner-cube geometry, odometry bias)
    source_cov: dict[str, FloatArray] = field(default_factory=dict)  # systematic source -> its covariance
    n_solves: int = 0

    @property
    def total_cov(self) -> FloatArray:
        return self.white_cov + np.outer(self.bias_xy_m, self.bias_xy_m) + sum(self.source_cov.values())

    @property
    def sigma_xy_m(self) -> float:
        return float(np.sqrt(np.trace(self.total_cov)))

    def budget_m(self) -> dict[str, float]:
        """Each term's share as a sigma: sqrt(trace); their squares add to ``sigma_xy_m ** 2``."""
        out = {
            "white_noise": float(np.sqrt(np.trace(self.white_cov))),
            DETERMINISTIC: float(np.linalg.norm(self.bias_xy_m)),
        }
        out.update({k: float(np.sqrt(max(np.trace(C), 0.0))) for k, C in sorted(self.source_cov.items())})
        return out


def label_draws(calls: list[tuple[str, int, int]], children: list[str]) -> list[str]:
    """The source of every scalar systematic draw, from the order ``CampaignErrors.draw`` and the dance draw in.

    ``CampaignErrors.draw``: EDM constant (1), cyclic phase (uniform), inclinometer offset (2), per
    child eccentricity (3) and prism constant (1); then per parent stop the inclinometer drift (2,
    ``standard_normal``) and per child stop (and re-aim) the prism aim (``normal``).  A sequence that
    does not start that way is labelled by position only (the total stays right).
    """
    prefix = [
        ("standard_normal", 1, "edm_additive_constant"),
        ("uniform", 1, CYCLIC),
        ("standard_normal", 2, "inclinometer_offset"),
    ]
    prefix += [
        e
        for _ in children
        for e in (("standard_normal", 3, "prism_eccentricity"), ("standard_normal", 1, "prism_constant"))
    ]
    known = len(calls) >= len(prefix) and all(
        (m, k) == (pm, pk) for (m, _, k), (pm, pk, _) in zip(calls, prefix, strict=False)
    )
    labels: list[str] = []
    for j, (method, _, k) in enumerate(calls):
        if not known:
            label = f"systematic_{method}"
        elif j < len(prefix):
            label = prefix[j][2]
        else:
            label = "inclinometer_drift" if method == "standard_normal" else "prism_aim"
        labels += [label] * k
    return labels


def _final_xy(
    scenario: ScenarioConfig, line_of_sight: LineOfSight | None, method: str, systematic: ScriptedDraws
) -> tuple[FloatArray, SimulatedCampaign, Any]:
    campaign = simulate(scenario, line_of_sight=line_of_sight, generators=(ScriptedDraws(), systematic))
    solution = solve(campaign.log, method=method)
    last = campaign.parent_stops[-1]
    return solution.position(last)[:2] - campaign.T_world_station[last].translation()[:2], campaign, solution


def consider_budget(
    scenario: ScenarioConfig,
    line_of_sight: LineOfSight | None = None,
    method: str = "batch",
    map_: Callable[[Callable[[int], FloatArray], list[int]], list[FloatArray]] | None = None,
) -> ConsiderBudget:
    """The final stop's consider covariance of this campaign (``scenario.noise`` must be True).

    ``map_(f, indices)`` evaluates the per-draw shifts (default: in this process, in order).
    """
    scenario = scenario.model_copy(update={"noise": True})
    x = {}
    draws = {}
    for phase in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
        draws[phase] = ScriptedDraws(phase=phase)
        x[phase], campaign, solution = _final_xy(scenario, line_of_sight, method, draws[phase])
        if phase == 0.0:
            white = solution.covariance(campaign.parent_stops[-1])[:2, :2]
            children = [c.name for c in scenario.formation.children]
    base = x[0.0]
    bias = 0.25 * sum(x.values())
    g_sin, g_cos = 0.5 * (x[0.0] - x[np.pi]), 0.5 * (x[0.5 * np.pi] - x[1.5 * np.pi])
    sources: dict[str, FloatArray] = {CYCLIC: 0.5 * (np.outer(g_sin, g_sin) + np.outer(g_cos, g_cos))}
    calls = draws[0.0].calls
    labels = label_draws(calls, children)
    indices = [i for i, label in enumerate(labels) if label != CYCLIC]

    def shift(i: int) -> FloatArray:
        return _final_xy(scenario, line_of_sight, method, ScriptedDraws({i: 1.0}))[0] - base

    shifts = (map_ or (lambda f, items: [f(i) for i in items]))(shift, indices)
    for i, g in zip(indices, shifts, strict=True):
        sources[labels[i]] = sources.get(labels[i], np.zeros((2, 2))) + np.outer(g, g)
    return ConsiderBudget(np.asarray(white, float), np.asarray(bias, float), sources, 4 + len(indices))
