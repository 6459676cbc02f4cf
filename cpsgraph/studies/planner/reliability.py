"""Reliability by design: the plan's internal and external reliability, by the product's own quality control.

The planned campaign is replayed noise-free (``candidate.replay``), solved, and given to
``cpsgraph.estimation.quality.adjust`` - the same adjustment statistics ``cpsgraph solve`` reports
- so every shot component's redundancy number r, its MDB and the largest position shift one
undetected MDB-sized blunder causes (external reliability; over every stop and child point, so a
bound on the scan stations' shift) are the ones the run will show, to first order (they depend on
the geometry and the sigmas, not on the noise).  A constraint (``budgets.min_redundancy``,
``budgets.max_mdb_effect_m``) is met as a crew would meet it: with another child robot in every
cycle (a third, then a fourth), whose extra shots give every cycle's resection redundancy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.solve import solve
from cpsgraph.sim.simulate import SimulatedCampaign

MAX_EXTRA_CHILDREN = 2  # a crew adds a third and a fourth child robot, no more


@dataclass
class Reliability:
    dof: int
    redundancy: np.ndarray  # (C,) per shot component
    external_m: np.ndarray  # (C,) largest position shift of one undetected MDB (NaN where r = 0)
    component: list[str]  # range / azimuth / elevation ...

    def meets(self, min_redundancy: float | None, max_mdb_effect_m: float | None) -> bool:
        ok = min_redundancy is None or float(self.redundancy.min()) >= min_redundancy
        if max_mdb_effect_m is not None:
            ok &= bool(np.all(np.isfinite(self.external_m))) and float(np.nanmax(self.external_m)) <= max_mdb_effect_m
        return ok

    def summary(self) -> dict[str, object]:
        kinds = sorted(set(self.component))
        by_kind = {k: [i for i, c in enumerate(self.component) if c == k] for k in kinds}
        finite = self.external_m[np.isfinite(self.external_m)]
        return {
            "dof": self.dof,
            "n_components": len(self.component),
            "min_redundancy": float(self.redundancy.min()),
            "mean_redundancy": float(self.redundancy.mean()),
            "min_redundancy_by_component": {k: float(self.redundancy[i].min()) for k, i in by_kind.items()},
            "share_below_0.2": float((self.redundancy < 0.2).mean()),
            "max_mdb_effect_m": float(finite.max()) if len(finite) == len(self.external_m) else None,
            "n_without_mdb": int(len(self.external_m) - len(finite)),
        }


def predicted_reliability(campaign: SimulatedCampaign, method: str = "batch") -> Reliability:
    """Redundancy numbers and external reliability of a (noise-free) campaign, by ``quality.adjust``."""
    solution = solve(campaign.log, method=method)
    adjustment = adjust(solution.built, solution.values, external=True)
    comps = adjustment.components
    return Reliability(
        adjustment.dof,
        np.array([c.redundancy for c in comps]),
        np.array([c.external_m for c in comps]),
        [c.component for c in comps],
    )


def constraint_text(min_redundancy: float | None, max_mdb_effect_m: float | None) -> str:
    parts = [] if min_redundancy is None else [f"--min-redundancy {min_redundancy:g}"]
    parts += [] if max_mdb_effect_m is None else [f"--max-mdb-effect {max_mdb_effect_m * 1000:g}mm"]
    return " and ".join(parts)
