"""The paper's 1 km analysis (section 2.2): 100 Fig. 1 cycles of 10 m, sigma_r = 3 mm, 5 arcsec.

The paper reports sigma_x^2 + sigma_y^2 = 0.0203 m^2 for the last parent stop but gives neither the
formation nor an unambiguous recursion: printed Eq. (20) leaves out the lever arm of the parent's
heading error, and Eq. (7) shares ONE error vector Theta between the shots of a resection.  So the
result is the sweep, not a fit: for every formation of the grid (children ``forward_m`` ahead of the
parent's next stop and ``left_m`` to each side) the recursion under the four readings

    lever_arm / no_lever_arm  x  per_shot / shared Theta

and, for the ``practice`` formation (robots a few metres to tens of metres apart, as the paper's
experiments), batch LM and iSAM2 marginals of the same campaign (they equal the lever-arm, per-shot
reading: the estimator the graph implements).  Formations whose value lands within 10 % of the
paper's are listed per reading, labelled as what one would have to FIT.

Each reading is checked against a Monte Carlo of the chain itself (simulated shots, weighted
resections, polar locations; shared Theta = one standard-normal 3-vector per resection scaled by
each shot's sigmas, no lever arm = children placed with the stop's true heading): 20 000 trials
agree to within 2 % for all four (tests/test_kilometre_readings.py).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from cpsgraph.config import StrictModel, validate_config
from cpsgraph.errors import SimulationError
from cpsgraph.estimation.analytic import analytic_covariances
from cpsgraph.estimation.solve import solve
from cpsgraph.io.atomic import atomic_output_dir, atomic_write_json
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate

logger = logging.getLogger(__name__)

PAPER_SIGMA_XY2_M2 = 0.0203
READINGS = {  # label -> (heading_lever_arm, theta)
    "lever_arm/per_shot": (True, "per_shot"),
    "lever_arm/shared": (True, "shared"),
    "no_lever_arm/per_shot": (False, "per_shot"),
    "no_lever_arm/shared": (False, "shared"),
}
MATCH_TOLERANCE = 0.10


class FormationCandidate(StrictModel):
    forward_m: float
    left_m: float = Field(gt=0.0, description="children at +left and -left")


# Formations in one sweep: 10 000 campaigns of 1 km each (~0.1 s apiece here, estimated) are a quarter
# of an hour; a sweep beyond that is refused at validation, before any work.
SWEEP_MAX_FORMATIONS = 10_000


class FormationGrid(StrictModel):
    forward_m: list[float] = Field(min_length=1)
    left_m: list[float] = Field(min_length=1)

    @model_validator(mode="after")
    def _bounded(self) -> FormationGrid:
        n = len(self.forward_m) * len(self.left_m)
        if n > SWEEP_MAX_FORMATIONS:
            raise ValueError(
                f"{len(self.forward_m)} x {len(self.left_m)} = {n} formations (at most {SWEEP_MAX_FORMATIONS}, "
                "~0.1 s each): sweep fewer"
            )
        return self

    def candidates(self) -> list[FormationCandidate]:
        return [FormationCandidate(forward_m=f, left_m=left) for f in self.forward_m for left in self.left_m]


class KilometreConfig(StrictModel):
    kind: Literal["kilometre"] = "kilometre"
    scenario: ScenarioConfig
    sweep: FormationGrid
    practice: FormationCandidate = Field(
        default_factory=lambda: FormationCandidate(forward_m=5.0, left_m=10.0),
        description="the formation solved in batch and iSAM2 (robots metres to tens of metres apart)",
    )
    paper_sigma_xy2_m2: float = PAPER_SIGMA_XY2_M2

    @property
    def formations(self) -> list[FormationCandidate]:
        """Every formation of the sweep grid."""
        return self.sweep.candidates()


def with_formation(scenario: ScenarioConfig, candidate: FormationCandidate) -> ScenarioConfig:
    data = scenario.model_dump()
    names = [c["name"] for c in data["formation"]["children"]][:2]
    data["formation"]["children"] = [
        {"name": names[0], "forward_m": candidate.forward_m, "left_m": candidate.left_m},
        {"name": names[1], "forward_m": candidate.forward_m, "left_m": -candidate.left_m},
    ]
    return ScenarioConfig.model_validate(data)


def sigma_xy2(C: np.ndarray) -> float:
    return float(C[0, 0] + C[1, 1])


def readings_of(scenario: ScenarioConfig) -> dict[str, float]:
    """sigma_x^2 + sigma_y^2 of the last parent stop under every reading of the printed recursion."""
    campaign = simulate(scenario)
    last = campaign.parent_stops[-1]
    positions, yaws = campaign.truth_geometry()
    return {
        label: sigma_xy2(
            analytic_covariances(campaign.log, positions, yaws, heading_lever_arm=lever, theta=theta)[last]
        )
        for label, (lever, theta) in READINGS.items()
    }


def formation_sweep(config: KilometreConfig) -> list[dict]:
    sweep = []
    for candidate in config.sweep.candidates():
        try:
            values = readings_of(with_formation(config.scenario, candidate))
        except SimulationError as exc:  # e.g. a shot under the 4 m minimum: not a formation the AP-L1 can run
            logger.info("formation %s skipped: %s", candidate, exc)
            continue
        sweep.append({"forward_m": candidate.forward_m, "left_m": candidate.left_m, "sigma_xy2_m2": values})
        logger.info("formation %s: %s", candidate, {k: f"{v:.4g} m^2" for k, v in values.items()})
    return sweep


def paper_matches(sweep: list[dict], paper: float) -> dict[str, list[dict]]:
    """Per reading, the formations within MATCH_TOLERANCE of the paper's figure (a FIT, not a result)."""
    return {
        label: [
            {"forward_m": s["forward_m"], "left_m": s["left_m"], "sigma_xy2_m2": s["sigma_xy2_m2"][label]}
            for s in sweep
            if abs(s["sigma_xy2_m2"][label] / paper - 1.0) <= MATCH_TOLERANCE
        ]
        for label in READINGS
    }


def run_kilometre(data: dict, config_path: Path, out_dir: Path, overwrite: bool = False) -> dict:
    config = validate_config(data, KilometreConfig, str(config_path))
    start = time.perf_counter()
    sweep = formation_sweep(config)
    scenario = with_formation(config.scenario, config.practice)
    campaign = simulate(scenario)
    last = campaign.parent_stops[-1]
    positions, _yaws = campaign.truth_geometry()
    practice = readings_of(scenario)
    batch = solve(campaign.log, "batch")
    isam2 = solve(campaign.log, "isam2")
    results = {
        "last_parent_stop": last,
        "n_cycles": len(campaign.parent_stops) - 1,
        "distance_traveled_m": campaign.distance_traveled_m,
        "practice_formation": {
            **config.practice.model_dump(),
            "sigma_xy2_m2": practice,
            "description": f"children {config.practice.forward_m:g} m ahead of the parent's next stop, "
            f"{config.practice.left_m:g} m to each side",
        },
        "sigma_xy2_analytic_m2": practice["lever_arm/per_shot"],
        "sigma_xy2_batch_m2": sigma_xy2(batch.covariance(last)),
        "sigma_xy2_isam2_m2": sigma_xy2(isam2.covariance(last)),
        "paper_sigma_xy2_m2": config.paper_sigma_xy2_m2,
        "practice_over_paper": {label: v / config.paper_sigma_xy2_m2 for label, v in practice.items()},
        "formations_matching_paper_FITTED": paper_matches(sweep, config.paper_sigma_xy2_m2),
        "total_station": scenario.instruments.total_station.model_dump(),
        "formation_sweep": sweep,
        "final_position_error_m": float(np.linalg.norm(batch.position(last) - positions[last])),
        "runtime_s": time.perf_counter() - start,
    }
    with atomic_output_dir(out_dir, overwrite=overwrite, inputs=[config_path]) as scratch:
        atomic_write_json(scratch / "results.json", results)
        _plot_sweep(sweep, config.paper_sigma_xy2_m2, config.practice, scratch / "formation_sweep.png")
    return results


def _plot_sweep(sweep: list[dict], paper: float, practice: FormationCandidate, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True, sharey=True)
    for ax, label in zip(axes.ravel(), READINGS, strict=False):
        for forward in sorted({s["forward_m"] for s in sweep}):
            rows = sorted((s for s in sweep if s["forward_m"] == forward), key=lambda s: s["left_m"])
            ax.loglog(
                [s["left_m"] for s in rows],
                [s["sigma_xy2_m2"][label] for s in rows],
                "o-",
                ms=3,
                label=f"forward {forward:g} m",
            )
        ax.axhline(paper, color="k", ls="--", label=f"paper {paper:g} m²")
        ax.axvline(
            practice.left_m, color="grey", ls=":", label=f"practice ({practice.forward_m:g} m, ±{practice.left_m:g} m)"
        )
        ax.set_title(label.replace("_", " ").replace("/", ", Θ "), fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("child lateral offset (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("σx² + σy² of last parent stop (m²)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle('1 km, 100 Fig. 1 cycles of 10 m, σr 3 mm, 5": the four readings of Eqs. 7 and 20')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
