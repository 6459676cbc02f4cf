"""The report's sections for what a surveyor signs: the variance components of the observation
groups and the relative precision of pairs against a tolerance (report.html, :mod:`cpsgraph.io.report`)."""

from __future__ import annotations

import html
import math
from collections.abc import Collection
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cpsgraph.estimation.relative_precision import RelativePrecisions
    from cpsgraph.estimation.variance_components import VarianceComponent, VarianceComponents

MAX_PAIR_ROWS = 2000  # pairs listed in the HTML (named ones, then the worst); all of them in the CSV
# Sigmas shown in mm / mrad (the log's m / rad times 1000), as the observation tables.
_SCALE = {"m": (1000.0, "mm"), "rad": (1000.0, "mrad")}


def _number(x: float, digits: int) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "&ndash;"


def _group_rows(groups: list[VarianceComponent]) -> str:
    body = []
    for g in groups:
        scale, unit = _SCALE.get(g.unit, (1.0, g.unit))
        estimated = "" if g.estimated else f" ({g.status})"
        body.append(
            f"<tr><td>{html.escape(g.group)}{estimated}</td><td>{g.n_rows}</td><td>{_number(g.redundancy, 2)}</td>"
            f"<td>{_number(g.factor, 3)} &plusmn; {_number(g.factor_sd, 3)}</td><td>{_number(g.sigma_factor, 3)}</td>"
            f"<td>{_number(g.sigma_apriori * scale, 3)} {unit}</td>"
            f"<td>{_number(g.sigma_aposteriori * scale, 3)} {unit}</td></tr>"
        )
    head = (
        "<tr><th>group</th><th>n</th><th>redundancy r</th>"
        "<th>variance factor &sigma;&#770;&sup2; (&plusmn; approx. sd)</th>"
        "<th>&sigma; factor</th><th>a-priori &sigma; (median)</th><th>a-posteriori &sigma;</th></tr>"
    )
    return f"<table>{head}{''.join(body)}</table>"


def variance_components_section(components: VarianceComponents | None) -> str:
    """The groups' factors: 1 where the logged sigmas are right; with ``--vce``, the factors the
    solution was re-weighted with and the ones estimated again after it."""
    if components is None:
        return "<p>Not estimated (a robust solve down-weights the observations instead).</p>"
    if components.iterations == 1 and not components.reweighted:
        how = (
            "One step at the logged weights, &sigma;&#770;&sup2;<sub>k</sub> = v<sub>k</sub>&#7488;P<sub>k</sub>"
            "v<sub>k</sub> / r<sub>k</sub> (<code>--vce</code> iterates Förstner's estimator and re-weights)."
        )
    else:
        state = "converged" if components.converged else "NOT converged"
        how = f"Förstner's estimator, iterated: {components.iterations} iterations, {state}."
    text = (
        f"<p>{how} Overall &sigma;0 with the logged sigmas: {_number(components.sigma0, 4)} "
        f"(dof {components.dof}).</p>{_group_rows(components.groups)}"
    )
    if components.reweighted:
        text += (
            "<p>The solution below is re-solved with every estimated group's sigmas multiplied by its &sigma; factor. "
            "Estimated again after re-weighting (near 1 when the re-weighting took):</p>"
            + _group_rows(components.after)
        )
    return text


def relative_precision_section(relative: RelativePrecisions | None, linked: Collection[str] = ()) -> str:
    """Actual (semi-major axis of the relative ellipse) against Allowed (a + b·ppm) per pair."""
    if relative is None:
        return "<p>Not computed.</p>"
    t = relative.tolerance
    n = len(relative)
    exceeding = int(n - int(relative.passed.sum()))
    verdict = (
        '<span class="pass">all within</span>' if exceeding == 0 else f'<span class="fail">{exceeding} exceed</span>'
    )
    order = relative.order_for_listing(MAX_PAIR_ROWS)
    file = "relative_precision.csv"
    where = f'<a href="{file}">{file}</a>' if file in linked else file
    more = ""
    if len(order) < n:
        more = f" The named pairs and the {len(order)} of largest Actual/Allowed are listed; all are in {where}."
    head = (
        "<tr><th>from</th><th>to</th><th>pair</th><th>distance (m)</th><th>Actual a95 (mm)</th>"
        "<th>b95 (mm)</th><th>&theta; (deg from east)</th><th>&sigma;&Delta;z (mm)</th>"
        "<th>Allowed (mm)</th><th>Actual / Allowed</th></tr>"
    )
    body = []
    passed, allowed, ratio = relative.passed, relative.allowed_m, relative.ratio  # each an array: computed once
    for i in order:
        cls = "" if passed[i] else ' class="flag"'
        body.append(
            f"<tr{cls}><td>{html.escape(relative.start[i])}</td><td>{html.escape(relative.end[i])}</td>"
            f"<td>{html.escape(relative.kind[i])}</td><td>{relative.distance_m[i]:.3f}</td>"
            f"<td>{relative.a95_m[i] * 1000:.2f}</td><td>{relative.b95_m[i] * 1000:.2f}</td>"
            f"<td>{math.degrees(relative.theta_rad[i]):.1f}</td><td>{relative.sigma_dz_m[i] * 1000:.2f}</td>"
            f"<td>{allowed[i] * 1000:.2f}</td><td>{ratio[i]:.3f}</td></tr>"
        )
    return (
        f"<p>{relative.probability * 100:g} % relative error ellipses (a priori) of {n} pairs against "
        f"{t.a_m * 1000:g} mm + {t.b_ppm:g} ppm of the horizontal distance (ALTA/NSPS 2021: 20 mm + 50 ppm): "
        f"{verdict}.{more}</p><table>{head}{''.join(body)}</table>"
    )
