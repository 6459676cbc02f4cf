"""The error budget the simulated crew writes into its ``log.yaml``: the sigmas of the systematic errors
the simulator draws (:mod:`cpsgraph.sim.error_sources`, where each magnitude's source is cited).

The budget states the distributions, never the values drawn for the campaign: a crew knows its
instrument's calibration uncertainty, not the error it happens to have today.  The random sources
(pointing, tilt noise of measured-tilt levelling) are in the shot sigmas already, not here.
"""

from __future__ import annotations

from cpsgraph.campaign.settings import CornerCube, CyclicError, ErrorBudget, Magnitude
from cpsgraph.sim.error_sources import ErrorSourcesConfig

RUEGER_7 = "Rueger, Electronic Distance Measurement (1996), ch. 7"
RUEGER_8 = "Rueger (1996), ch. 8: corner cube seen off its axis"


def crew_budget(errors: ErrorSourcesConfig, ring_targets: list[str] | None = None) -> ErrorBudget | None:
    """The budget of the enabled systematic sources (None: none is enabled); ``ring_targets`` are the
    landmarks the crew fitted with a 360-degree prism (it knows which reflector it installed)."""
    e, p, i = errors.edm, errors.prism, errors.inclinometer
    budget = ErrorBudget(
        edm_zero_m=_m(e.additive_constant_sigma_m, f"{RUEGER_7}: baseline calibration ~1 mm, drifts a few mm"),
        edm_cyclic=CyclicError(
            amplitude_m=e.cyclic_amplitude_m, period_m=e.cyclic_period_m, source=f"{RUEGER_7}.3 (period assumed)"
        )
        if e.cyclic_amplitude_m > 0
        else None,
        prism_constant_m=_m(p.constant_error_sigma_m, "manufacturers quote +-1 mm on the dialled constant"),
        prism_centring_m=_m(p.eccentricity_sigma_m, "mechanical tolerance of the prism mount (assumed)"),
        corner_cube=CornerCube(
            glass_depth_m=p.glass_depth_m,
            refractive_index=p.refractive_index,
            pivot_depth_m=p.pivot_depth_m,
            aim=p.aim,
            max_incidence_deg=p.max_incidence_deg,
            aim_sigma_deg=p.aim_sigma_deg,
            ring_targets=sorted(ring_targets or []),
            source=f"{RUEGER_8}; aiming error assumed",
        )
        if p.tilt_effects
        else None,
        inclinometer_offset_arcsec=_m(
            i.offset_sigma_arcsec if i.levels_shots else 0.0, "MD900-T class: temperature and mounting (assumed)"
        ),
        inclinometer_drift_arcsec_per_stop=_m(
            i.drift_arcsec_per_stop if i.levels_shots else 0.0, "random walk per parent stop (assumed)"
        ),
    )
    return budget if budget.model_dump(exclude_none=True) else None


def _m(sigma: float, source: str) -> Magnitude | None:
    return Magnitude(sigma=sigma, source=source) if sigma > 0 else None
