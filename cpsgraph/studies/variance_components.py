"""Monte Carlo of the variance component estimation: in each trial one observation group's true
noise is ``--ratio`` (2) times its logged sigma; the estimate must name that group (its σ factor
near the ratio) and leave the others near 1.

Run the full figures with ``python -m cpsgraph.studies.variance_components --trials 100``
(docs/quality_control.md, "Variance components").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.solve import solve_built
from cpsgraph.estimation.variance_components import VarianceComponents, estimate_variance_components
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate

# Seven children around the parent: every group has redundancy (azimuths ~30 of 170 dof at 11
# stops).  With the paper's two children the azimuths' redundancy is 0.2-2 (each stop's yaw absorbs
# them): their factor cannot be estimated there (measured, 5 trials: 0.27 to 7.5 for a true 4).
SEVEN_CHILDREN = ((5.0, 10.0), (5.0, -10.0), (10.0, 0.0), (0.0, 15.0), (0.0, -15.0), (12.0, 8.0), (12.0, -8.0))
GROUPS = ("range", "azimuth", "elevation")


def study_scenario(n_stops: int = 11, seed: int = 3) -> ScenarioConfig:
    """A sloped straight route with seven children (no error sources: the logged sigmas are the truth)."""
    return ScenarioConfig.model_validate(
        {
            "name": "vce",
            "seed": seed,
            "terrain": {"slope_x": 0.05, "slope_y": 0.02, "undulation_amplitude_m": 0.3},
            "route": {"waypoints_xy_m": [(0.0, 0.0), (1000.0, 0.0)], "step_m": 10.0, "n_stops": n_stops},
            "formation": {
                "children": [
                    {"name": f"c{i + 1}", "forward_m": f, "left_m": left} for i, (f, left) in enumerate(SEVEN_CHILDREN)
                ]
            },
        }
    )


def noisier(log: CampaignLog, component: int, ratio: float, rng: np.random.Generator) -> CampaignLog:
    """The log with extra white noise on one component, √(ratio² - 1)·σ_logged: its true noise is
    ``ratio`` times what the log says (the simulation already drew 1·σ)."""
    shots = np.array(log.shots_rae, float, copy=True)
    extra = math.sqrt(ratio**2 - 1.0) * np.asarray(log.shot_sigmas_rae, float)[:, component]
    shots[:, component] += rng.normal(0.0, 1.0, len(shots)) * extra
    return dataclasses.replace(log, shots_rae=shots)


def trial(config: ScenarioConfig, group: str, ratio: float, seed: int) -> VarianceComponents:
    campaign = simulate(config, seed=seed)
    log = noisier(campaign.log, GROUPS.index(group), ratio, np.random.default_rng(10_000 + seed))
    built = build_graph(log)
    solution = solve_built(built)
    return estimate_variance_components(built, solution.values)


def run(trials: int, ratio: float = 2.0, n_stops: int = 11, groups: tuple[str, ...] = GROUPS) -> dict:
    """Per noisy group: the median (and 5-95 % range) σ factor of every group over ``trials``."""
    config = study_scenario(n_stops)
    out: dict[str, object] = {"trials": trials, "ratio": ratio, "n_stops": n_stops, "children": len(SEVEN_CHILDREN)}
    for noisy in groups:
        factors = []
        converged = 0
        not_estimable = dict.fromkeys(GROUPS, 0)  # trials in which the group was held at 1
        for t in range(trials):
            vc = trial(config, noisy, ratio, seed=1000 + t)
            factors.append([vc.factor(g) for g in GROUPS])
            converged += vc.converged
            for g in vc.groups:
                not_estimable[g.group] += not g.estimated
        sigma = np.sqrt(np.array(factors))
        out[noisy] = {
            "median_sigma_factor": dict(zip(GROUPS, np.median(sigma, axis=0).round(4).tolist(), strict=True)),
            "p05_sigma_factor": dict(zip(GROUPS, np.percentile(sigma, 5, axis=0).round(3).tolist(), strict=True)),
            "p95_sigma_factor": dict(zip(GROUPS, np.percentile(sigma, 95, axis=0).round(3).tolist(), strict=True)),
            "converged": converged,
            "not_estimable": not_estimable,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--ratio", type=float, default=2.0)
    parser.add_argument("--stops", type=int, default=11)
    args = parser.parse_args()
    print(json.dumps(run(args.trials, args.ratio, args.stops), indent=2))


if __name__ == "__main__":
    main()
