"""The error budget the simulated crew writes into its ``log.yaml``: the sigmas of the systematic errors
the simulator draws (:mod:`cpsgraph.sim.error_sources`, where each magnitude's source is cited).

The budget states the distributions, never the values drawn for the campaign: a crew knows its
instrument's calibration uncertainty, not the error it happens to have today.  The random sources
(pointing, tilt noise of measured-tilt levelling) are in the shot sigmas already; the tilt noise is
also here, once per stop (``inclinometer_reading_arcsec``: the budget takes it out of the shot sigmas).
"""

from __future__ import annotations

from cpsgraph.campaign.settings import CornerCube, CyclicError, ErrorBudget, LevellingReading, Magnitude
from cpsgraph.geometry import ARCSEC_TO_RAD
from cpsgraph.sim.error_sources import ErrorSourcesConfig

RUEGER_7 = "Rueger, Electronic Distance Measurement (1996), ch. 7"
RUEGER_8 = "Rueger (1996), ch. 8: corner cube seen off its axis"


def crew_budget(
    errors: ErrorSourcesConfig, ring_targets: list[str] | None = None, sigma_tilt_rad: float = 0.0
) -> ErrorBudget | None:
    """The budget of the enabled systematic sources (None: none is enabled); ``ring_targets`` are the
    landmarks the crew fitted with a 360-degree prism (it knows which reflector it installed).
    ``sigma_tilt_rad``: the attitude sensor's white noise; with ``levels_shots`` every shot of a stop
    is levelled with its one reading, an error common to the stop's shots (the logged shot sigmas hold
    it per shot with ``logged_sigmas: datasheet+random``: the budget says so)."""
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
        inclinometer_reading_arcsec=LevellingReading(
            sigma=sigma_tilt_rad / ARCSEC_TO_RAD,
            in_shot_sigmas=errors.logged_sigmas == "datasheet+random",
            source="attitude sensor white noise (stations.csv sigma); one reading levels all shots of a stop",
        )
        if i.levels_shots and sigma_tilt_rad > 0
        else None,
    )
    return budget if budget.model_dump(exclude_none=True) else None


def _m(sigma: float, source: str) -> Magnitude | None:
    return Magnitude(sigma=sigma, source=source) if sigma > 0 else None
