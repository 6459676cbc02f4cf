"""The report's sections a surveyor reads first (report.html, :mod:`cpsgraph.io.report`): when and with
what it was made, the observations observed and adjusted in survey units (directions and zenith
angles in DMS, gon or mrad), each component's estimated blunder, each stop's yaw with its sigma, the
error budget's consider covariance, and the plan's labels, control and ellipse scale bar.

Settings read from the report's settings (``cpsgraph solve --angle-unit dms|gon|mrad --sigma-act
apriori|aposteriori``): ``angle_unit`` (default DMS with sigmas in arc-seconds) and ``sigma_act``
(Gama's ``sigma-act``: aposteriori multiplies every reported sigma by σ0).
"""

from __future__ import annotations

import datetime
import html
import math
from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING

import numpy as np

from cpsgraph.estimation.quality import Adjustment, Component
from cpsgraph.io.report_figures import PlanLabels

if TYPE_CHECKING:
    from cpsgraph.estimation.solve import Solution

ANGLE_UNITS = ("dms", "gon", "mrad")
SIGMA_ACTS = ("apriori", "aposteriori")
LOW_REDUNDANCY = 0.1  # a w-test of a component below it means little (it controls < 10 % of itself)
MAX_LABELS = 80  # names written in the plan; beyond, every k-th stop
# The observation kinds as a surveyor names them; an elevation is shown as its zenith angle (90° - el).
SURVEY_NAMES = {
    "range": "slope distance",
    "azimuth": "direction",
    "elevation": "zenith angle",
    "hdistance": "horizontal distance",
}
_RHO_ARCSEC = 180 * 3600 / math.pi
_RHO_GON = 200 / math.pi


def angle_unit_of(settings: dict[str, object]) -> str:
    unit = str(settings.get("angle_unit", "dms"))
    return unit if unit in ANGLE_UNITS else "dms"


def sigma_scale_of(settings: dict[str, object], adjustment: Adjustment) -> float:
    """σ0 when the settings ask for a-posteriori sigmas (and σ0 exists), else 1."""
    if settings.get("sigma_act") == "aposteriori" and math.isfinite(adjustment.sigma0):
        return float(adjustment.sigma0)
    return 1.0


def angle_text(rad: float, unit: str) -> str:
    """An angle as a surveyor writes it: 123°04′05.6″, 136.7234 gon or 2148.123 mrad."""
    if not math.isfinite(rad):
        return "&ndash;"
    if unit == "gon":
        return f"{rad * _RHO_GON:.5f} gon"
    if unit == "mrad":
        return f"{rad * 1000:.4f} mrad"
    sign = "-" if rad < 0 else ""
    seconds = round(abs(rad) * _RHO_ARCSEC, 1)
    d, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{sign}{int(d)}°{int(m):02d}′{s:04.1f}″"


def small_angle_text(rad: float, unit: str) -> str:
    """A residual or sigma: arc-seconds (dms), cc (gon: 1e-4 gon) or mrad."""
    if not math.isfinite(rad):
        return "&ndash;"
    if unit == "gon":
        return f"{rad * _RHO_GON * 1e4:.1f} cc"
    if unit == "mrad":
        return f"{rad * 1000:.4f} mrad"
    return f"{rad * _RHO_ARCSEC:.1f}″"


def header_rows(source: str) -> list[tuple[str, str]]:
    """Date (UTC), software and version, the input as given."""
    from cpsgraph import __version__

    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return [("date", now), ("software", f"cpsgraph {__version__}"), ("input", html.escape(source))]


# --------------------------------------------------------------------------- observations


def _shown(c: Component) -> tuple[float, float]:
    """(observed, adjusted) as shown: an elevation as its zenith angle."""
    if c.component == "elevation":
        zenith = math.pi / 2 - c.observed
        return zenith, zenith - c.residual
    return c.observed, c.observed + c.residual


def _value(c: Component, x: float, unit: str, small: bool) -> str:
    if c.component in ("azimuth", "elevation"):
        return small_angle_text(x, unit) if small else angle_text(x, unit)
    return f"{x * 1000:.2f} mm" if small else f"{x:.4f} m"


def blunder_estimate(c: Component) -> float:
    """Baarda's estimate of a single blunder in this component: ∇ = -v / r (residual adjusted - observed)."""
    if not (math.isfinite(c.redundancy) and c.redundancy > 1e-9):
        return float("nan")
    return -c.residual / c.redundancy


def observation_table(components: Sequence[Component], unit: str, sigma_scale: float) -> str:
    head = (
        "<tr><th>row</th><th>station</th><th>target</th><th>observation</th><th>observed</th><th>adjusted</th>"
        "<th>residual</th><th>&sigma;</th><th>r</th><th>w</th><th>est. blunder &nabla;</th><th>MDB</th></tr>"
    )
    body = []
    for c in components:
        observed, adjusted = _shown(c)
        residual = adjusted - observed
        low = math.isfinite(c.redundancy) and c.redundancy < LOW_REDUNDANCY
        cls = ' class="flag"' if c.flagged else (' class="low"' if low else "")
        warn = " &#9888;" if low else ""
        w = f"{c.w:.2f}" if math.isfinite(c.w) else "&ndash;"
        body.append(
            f"<tr{cls}><td>{c.row}</td><td>{html.escape(c.station)}</td><td>{html.escape(c.target)}</td>"
            f"<td style='text-align:left'>{SURVEY_NAMES.get(c.component, c.component)}</td>"
            f"<td>{_value(c, observed, unit, False)}</td><td>{_value(c, adjusted, unit, False)}</td>"
            f"<td>{_value(c, residual, unit, True)}</td><td>{_value(c, c.sigma * sigma_scale, unit, True)}</td>"
            f"<td>{c.redundancy:.3f}{warn}</td><td>{w}</td><td>{_value(c, blunder_estimate(c), unit, True)}</td>"
            f"<td>{_value(c, c.mdb, unit, True)}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


def low_redundancy_warning(components: Sequence[Component]) -> str:
    low = [c for c in components if math.isfinite(c.redundancy) and c.redundancy < LOW_REDUNDANCY]
    if not low:
        return ""
    kinds = sorted({SURVEY_NAMES.get(c.component, c.component) for c in low})
    return (
        f"<p class='fail'>&#9888; {len(low)} of {len(components)} components have redundancy below "
        f"{LOW_REDUNDANCY:g} ({', '.join(kinds)}): their w-test means little (they control less than "
        f"{LOW_REDUNDANCY:.0%} of themselves; a blunder there is mostly absorbed by the unknowns). Marked &#9888;.</p>"
    )


def survey_observations_section(
    adjustment: Adjustment, linked: Collection[str], settings: dict[str, object], limit: int
) -> str:
    """Every component up to ``limit`` (beyond, the largest |w| first) observed and adjusted in the
    chosen angle unit, with the estimated blunder and a warning on low redundancy."""
    unit = angle_unit_of(settings)
    scale = sigma_scale_of(settings, adjustment)
    components = adjustment.components
    listed = components
    note = ""
    if len(components) > limit:
        size = np.array([abs(c.w) if math.isfinite(c.w) else -1.0 for c in components])
        listed = [components[i] for i in np.argsort(-size, kind="stable")[:limit]]
        file = '<a href="observations.csv">observations.csv</a>' if "observations.csv" in linked else "observations.csv"
        note = f"<p>The {limit} of largest |w| of {len(components)}, largest first; all of them are in {file}.</p>"
    sigma_note = f"a-posteriori (a-priori &times; &sigma;0 = {scale:.3f})" if scale != 1.0 else "a-priori"
    legend = (
        f"<p>Angles in {'DMS, residuals and sigmas in arc-seconds' if unit == 'dms' else unit}; zenith angle = "
        f"90&deg; &minus; elevation; residual = adjusted &minus; observed; &sigma; {sigma_note}; est. blunder "
        "&nabla; = &minus;v/r (Baarda: the bias that would explain the residual if this component alone were "
        "wrong).</p>"
    )
    return legend + low_redundancy_warning(components) + note + observation_table(listed, unit, scale)


# --------------------------------------------------------------------------- stops and the budget


def stops_table(solution: Solution, settings: dict[str, object], adjustment: Adjustment, names: Sequence[str]) -> str:
    """Each stop's position, yaw and their sigmas (white, and consider when the log has an error budget)."""
    unit = angle_unit_of(settings)
    scale = sigma_scale_of(settings, adjustment)
    budget = getattr(solution, "budget", None)
    control = set(solution.log.control)
    head = (
        "<tr><th>stop</th><th>x (m)</th><th>y (m)</th><th>z (m)</th><th>yaw (orientation)</th><th>&sigma; yaw</th>"
        "<th>&sigma;xy (mm)</th><th>&sigma;z (mm)</th>"
        + ("<th>consider &sigma;xy (mm)</th><th>consider &sigma; yaw</th>" if budget is not None else "")
        + "</tr>"
    )
    body = []
    for name in names:
        p = solution.position(name)
        C = solution.covariance(name) * scale**2
        yaw = (solution.yaw(name) + 2 * math.pi) % (2 * math.pi)
        row = (
            f"<tr><td>{html.escape(name)}{' (control)' if name in control else ''}</td>"
            + "".join(f"<td>{v:.4f}</td>" for v in p)
            + f"<td>{angle_text(yaw, unit)}</td><td>{small_angle_text(math.sqrt(max(C[3, 3], 0.0)), unit)}</td>"
            f"<td>{1000 * math.sqrt(max(C[0, 0] + C[1, 1], 0.0)):.2f}</td>"
            f"<td>{1000 * math.sqrt(max(C[2, 2], 0.0)):.2f}</td>"
        )
        if budget is not None:
            K = budget.consider.get(name, solution.covariance(name)) * scale**2
            row += (
                f"<td>{1000 * math.sqrt(max(K[0, 0] + K[1, 1], 0.0)):.2f}</td>"
                f"<td>{small_angle_text(math.sqrt(max(K[3, 3], 0.0)), unit)}</td>"
            )
        body.append(row + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def stops_section(solution: Solution, settings: dict[str, object], adjustment: Adjustment, limit: int) -> str:
    names = solution.stations
    listed = (
        names
        if len(names) <= limit
        else [names[i] for i in np.unique(np.linspace(0, len(names) - 1, limit).astype(int))]
    )
    note = (
        f"<p>{len(listed)} of {len(names)} stops (evenly spaced); all of them are in estimates.csv.</p>"
        if len(listed) < len(names)
        else ""
    )
    return note + stops_table(solution, settings, adjustment, listed)


def budget_section(solution: Solution) -> str:
    """What the log's error budget did: corrections, the consider covariance of the last stop by
    source, and the global test under the budget beside the white one."""
    budget = getattr(solution, "budget", None)
    if budget is None:
        return (
            "<p>No error budget in log.yaml: every sigma is the white-noise marginal, and the global test "
            "assumes the shots carry no systematic error.</p>"
        )
    last = (solution.stations or solution.points)[-1]
    white = math.sqrt(max(float(np.trace(solution.covariance(last)[:2, :2])), 0.0))
    consider = math.sqrt(max(float(np.trace(budget.consider[last][:2, :2])), 0.0))
    rows = "".join(
        f"<tr><td style='text-align:left'>{html.escape(k)}</td><td>{budget.labels.count(k)}</td>"
        f"<td>{v * 1000:.2f}</td></tr>"
        for k, v in budget.by_source(last, solution).items()
    )
    t = budget.white_test
    most = budget.max_correction
    corrections = ""
    if budget.n_corrected:
        corrections = (
            f"<p>Corner cubes: {budget.n_corrected} shots corrected for the incidence (largest range correction "
            f"{most.get('max_range_m', 0.0) * 1000:.2f} mm, largest angle "
            f"{most.get('max_angle_rad', 0.0) * _RHO_ARCSEC:.1f}″); prisms found turned by the data at shots.csv rows "
            f"{', '.join(map(str, budget.turned)) or 'none'}.</p>"
        )
    white_test = f"{t.lower:.2f} &le; {t.statistic:.2f} &le; {t.upper:.2f}: {'passed' if t.passed else 'FAILED'}"
    return (
        corrections + f"<p>Last stop {html.escape(last)}: &sigma;xy white {white * 1000:.2f} mm, consider "
        f"{consider * 1000:.2f} mm. Expected vᵀPv under the budget {budget.expected_vtpv:.2f}; &sigma;0 "
        f"against it {budget.sigma0_budget:.3f}. The white-noise test alone: {white_test}.</p>"
        "<table><tr><th>systematic source</th><th>parameters</th><th>&sigma;xy at the last stop (mm)</th></tr>"
        + rows
        + "</table>"
    )


# --------------------------------------------------------------------------- the plan


def annotate_plan(axes, solution: Solution, ellipse_scale: float) -> None:  # noqa: ANN001 (matplotlib Axes)
    """Point labels (every stop and point up to :data:`MAX_LABELS`, then every k-th stop), control
    drawn apart (black squares), and a scale bar for the exaggerated ellipses."""
    from cpsgraph.io.report_figures import draw_plan_labels

    draw_plan_labels(axes, plan_labels(solution, ellipse_scale))


def plan_labels(solution: Solution, ellipse_scale: float) -> PlanLabels:
    """What :func:`annotate_plan` draws, as numbers and names (the worker process draws them)."""
    names = solution.stations + solution.points
    if len(names) > MAX_LABELS:
        step = math.ceil(len(solution.stations) / MAX_LABELS)
        names = solution.stations[::step]
    names_xy = np.array([solution.position(name)[:2] for name in names]).reshape(-1, 2)
    control = [n for n in solution.log.control if n in set(solution.stations) | set(solution.points)]
    control_xy = np.array([solution.position(n)[:2] for n in control]) if control else None
    xy_all = np.array([solution.position(n)[:2] for n in solution.stations + solution.points])
    extent = max(float(np.ptp(xy_all, axis=0).max()), 1.0) if len(xy_all) else 1.0
    length_m = _nice(0.15 * extent / ellipse_scale)  # an ellipse axis this long (true size) spans the bar
    return PlanLabels(
        names,
        names_xy,
        control_xy,
        length_m * ellipse_scale,
        f"ellipse scale: {_length_text(length_m)}",
        extent * 0.004,
    )


def _nice(x: float) -> float:
    exponent = math.floor(math.log10(x))
    for mantissa in (5, 2, 1):
        if mantissa * 10**exponent <= x:
            return float(mantissa * 10**exponent)
    return float(10**exponent)


def _length_text(m: float) -> str:
    return f"{m * 1000:g} mm" if m < 1 else f"{m:g} m"
