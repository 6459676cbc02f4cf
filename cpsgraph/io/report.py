"""The adjustment's outputs: observations.csv, the summary.json block, and report.html (a
self-contained adjustment report: tables, a plan plot with 95 % error ellipses and a histogram of
the standardized residuals, images embedded as base64 PNG).

The report scales: the plan is drawn as two matplotlib collections (one for the sight lines, one for
the ellipses), decimated beyond :data:`MAX_PLOT_ELLIPSES` / :data:`MAX_PLOT_SHOTS`, and a long table
lists its worst rows first, the full table one click away (the CSV beside the report)."""

from __future__ import annotations

import html
import math
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.estimation.quality import Adjustment, Component
from cpsgraph.estimation.solve import Solution
from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import atomic_path, atomic_write_columns, atomic_write_rows  # noqa: F401 (observation_rows)
from cpsgraph.io.report_figures import (  # noqa: F401 (_figure, _png: the drawing's, named here as before)
    HistogramFigure,
    PlanFigure,
    _figure,
    _png,
    _unit_circle_limit_points,
    histogram_png,
    plan_png,
)
from cpsgraph.io.report_survey import annotate_plan, header_rows, plan_labels  # noqa: F401 (annotate_plan)

if TYPE_CHECKING:
    from cpsgraph.estimation.relative_precision import RelativePrecisions
    from cpsgraph.estimation.variance_components import VarianceComponents

OBSERVATION_COLUMNS = [
    "row",
    "station",
    "target",
    "component",
    "observed",
    "residual",
    "sigma",
    "redundancy",
    "w",
    "mdb",
    "flagged",
]
# Above these sizes the HTML and the plan are summarised (a 20 000-stop chain: 60 000 stops and points,
# 240 000 components; listed whole it was an HTML page a browser takes minutes to open).
MAX_REPORT_ROWS = 2000  # observations listed in each HTML table (all of them are in observations.csv)
MAX_COORDINATE_ROWS = 1000  # stops and points listed in the HTML (all of them are in estimates.csv)
MAX_PLOT_ELLIPSES = 2000  # error ellipses drawn in the plan; beyond, every k-th and the ones that matter
MAX_PLOT_SHOTS = 8000  # sight lines drawn in the plan; beyond, every k-th and the flagged ones
# Full tables the report links to when beside it.
LINKABLE = ("observations.csv", "estimates.csv", "relative_precision.csv")

Ellipse = tuple[float, float, float]  # semi-major a (m), semi-minor b (m), direction (rad from east)


def _number(x: float) -> float | str:
    """A finite number as a float (the writer spells it with ``repr``), an undefined one empty.  As a
    float rather than its text: the writer's check of text cells (a ``-`` could start a formula) was
    0.1 s of a 1000-cycle observations.csv."""
    return float(x) if math.isfinite(x) else ""


def observation_rows(adjustment: Adjustment) -> list[list[object]]:
    return [
        [
            c.row,
            c.station,
            c.target,
            c.component,
            _number(c.observed),
            _number(c.residual),
            _number(c.sigma),
            _number(c.redundancy),
            _number(c.w),
            _number(c.mdb),
            "true" if c.flagged else "false",
        ]
        for c in adjustment.components
    ]


# observations.csv's number columns: a non-finite one written empty (w and mdb where r = 0).
_OBSERVATION_NUMBERS = ("observed", "residual", "sigma", "redundancy", "w", "mdb")


def observation_columns(adjustment: Adjustment) -> list[object]:
    """:func:`observation_rows` column by column (numbers as float arrays), for
    :func:`~cpsgraph.io.atomic.atomic_write_columns`: the same file."""
    components = adjustment.components
    texts = [[c.row for c in components], [c.station for c in components], [c.target for c in components]]
    texts.append([c.component for c in components])
    numbers = [np.array([getattr(c, name) for c in components], float) for name in _OBSERVATION_NUMBERS]
    return [*texts, *numbers, ["true" if c.flagged else "false" for c in components]]


def write_observations(adjustment: Adjustment, path: Path) -> None:
    """observations.csv: one line per measured component (w and mdb empty where r = 0)."""
    atomic_write_columns(path, OBSERVATION_COLUMNS, observation_columns(adjustment), _OBSERVATION_NUMBERS)


def error_ellipses(covariances_xy: FloatArray, probability: float = 0.95) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`cpsgraph.estimation.quality.error_ellipse` of a stack of (n, 2, 2) covariances at once:
    one χ² quantile and one batched eigen-decomposition, the same numbers (one by one, the quantile
    alone cost 0.23 ms a call: 14 s for the 60 000 stops and points of a 20 000-stop chain)."""
    from cpsgraph.estimation.quantiles import chi2_ppf

    C = np.asarray(covariances_xy, float).reshape(-1, 2, 2)
    eigenvalues, vectors = np.linalg.eigh(C)
    k = chi2_ppf(probability, 2)
    a = np.sqrt(np.maximum(eigenvalues[:, 1], 0.0) * k)
    b = np.sqrt(np.maximum(eigenvalues[:, 0], 0.0) * k)
    angle = np.arctan2(vectors[:, 1, 1], vectors[:, 0, 1])
    angle = np.where(angle <= -math.pi / 2, angle + math.pi, np.where(angle > math.pi / 2, angle - math.pi, angle))
    return a, b, angle


def ellipses(solution: Solution) -> dict[str, Ellipse]:
    """95 % horizontal error ellipse (a, b, direction) of every stop and point (a-priori σ)."""
    names = solution.stations + solution.points
    if not names:
        return {}
    a, b, angle = error_ellipses(np.array([solution.covariance(name)[:2, :2] for name in names]))
    return {name: (float(a[i]), float(b[i]), float(angle[i])) for i, name in enumerate(names)}


def decimated(n: int, limit: int, keep: Collection[int] = ()) -> np.ndarray:
    """Indices of ``n`` items to draw: all of them up to ``limit``, else every k-th (k = ⌈n/limit⌉),
    the last, and the ``keep`` ones, in order."""
    if n <= limit:
        return np.arange(n)
    every = np.arange(0, n, math.ceil(n / limit))
    wanted = np.array([i for i in keep if 0 <= i < n] + [n - 1], dtype=int)
    return np.union1d(every, wanted)


def plan_plot(solution: Solution, ellipse_of: dict[str, Ellipse], flagged_shots: Collection[int] = ()) -> str:
    """Plan view of the network: shots, stops, points and their 95 % ellipses (exaggerated).  Beyond
    :data:`MAX_PLOT_SHOTS` sight lines and :data:`MAX_PLOT_ELLIPSES` ellipses every k-th is drawn, with
    the ``flagged_shots`` (indices into the log's shots), their ends, the largest ellipse and the last
    stop; the title says how many."""
    return plan_png(plan_figure(solution, ellipse_of, flagged_shots))


def plan_figure(solution: Solution, ellipse_of: dict[str, Ellipse], flagged_shots: Collection[int] = ()) -> PlanFigure:
    """What :func:`plan_plot` draws, chosen here (the decimation, the ellipses' scale, the labels)."""
    log = solution.log
    names = solution.stations + solution.points
    index = {name: i for i, name in enumerate(names)}
    xy = np.array([solution.position(name)[:2] for name in names]).reshape(-1, 2)
    shot_ends = np.array(
        [[index[s], index[t]] for s, t in zip(log.shot_station, log.shot_target, strict=True)], dtype=int
    ).reshape(-1, 2)
    shots = decimated(len(shot_ends), MAX_PLOT_SHOTS, flagged_shots)
    segments = xy[shot_ends[shots]] if len(shots) else np.zeros((0, 2, 2))  # (shots, 2 ends, 2)
    flagged_ends = shot_ends[[i for i in flagged_shots if 0 <= i < len(shot_ends)]]
    drawn = _chosen_ellipses(solution, ellipse_of, xy, index, flagged_ends)
    n_stations = len(solution.stations)
    title = f"Network plan; 95 % error ellipses x{drawn['scale']:g}"
    if len(shots) < len(shot_ends) or drawn["n"] < len(ellipse_of):
        title += f"\n{drawn['n']} of {len(ellipse_of)} ellipses, {len(shots)} of {len(shot_ends)} sight lines drawn"
    return PlanFigure(
        segments,
        drawn["centres"],
        drawn["a"],
        drawn["b"],
        drawn["angle"],
        drawn["colours"],
        drawn["scale"],
        xy[:n_stations],
        xy[n_stations:],
        title,
        plan_labels(solution, drawn["scale"]),  # labels, control, the ellipses' scale bar
    )


def _chosen_ellipses(
    solution: Solution,
    ellipse_of: dict[str, Ellipse],
    xy: FloatArray,
    index: dict[str, int],
    keep_ends: np.ndarray,
) -> dict:
    """The ellipses drawn (every one up to :data:`MAX_PLOT_ELLIPSES`; beyond, every k-th, those at
    the ``keep_ends``, the largest and the last stop's) and the exaggeration that shows them."""
    extent = max(np.ptp(xy, axis=0).max(), 1.0) if len(xy) else 1.0
    names = list(ellipse_of)
    abt = np.array([ellipse_of[name] for name in names], float).reshape(-1, 3)
    largest = float(abt[:, 0].max()) if len(abt) else 0.0
    scale = _round_scale(0.04 * extent / largest) if largest > 0 else 1.0
    if not names:
        empty = np.zeros(0)
        return {
            "scale": scale,
            "n": 0,
            "centres": np.zeros((0, 2)),
            "a": empty,
            "b": empty,
            "angle": empty,
            "colours": [],
        }
    at = np.array([index[name] for name in names], dtype=int)
    position = {int(i): k for k, i in enumerate(at)}
    keep = [position[int(i)] for i in keep_ends.ravel() if int(i) in position]
    keep += [int(np.argmax(abt[:, 0]))] + ([position[index[solution.stations[-1]]]] if solution.stations else [])
    chosen = decimated(len(names), MAX_PLOT_ELLIPSES, keep)
    a, b, angle = (abt[chosen, j] for j in range(3))
    colours = ["tab:red" if solution.is_station(names[k]) else "tab:blue" for k in chosen]
    centres = xy[at[chosen]]
    return {"scale": scale, "n": len(chosen), "centres": centres, "a": a, "b": b, "angle": angle, "colours": colours}


def _round_scale(x: float) -> float:
    """1, 2 or 5 times a power of ten, not above ``x``."""
    exponent = math.floor(math.log10(x))
    for mantissa in (5, 2, 1):
        if mantissa * 10**exponent <= x:
            return float(mantissa * 10**exponent)
    return float(10**exponent)


def residual_histogram(adjustment: Adjustment) -> str:
    """Histogram of the standardized residuals w with the N(0, 1) density they follow if the data
    are as good as stated, and the critical values of the w-test."""
    return histogram_png(histogram_figure(adjustment))


def histogram_figure(adjustment: Adjustment) -> HistogramFigure:
    """What :func:`residual_histogram` draws: the finite w, the critical value and its level."""
    w = np.array([c.w for c in adjustment.components if math.isfinite(c.w)])
    return HistogramFigure(w, float(adjustment.critical_w), float(adjustment.alpha_w))


def figures_of(solution: Solution, adjustment: Adjustment) -> tuple[PlanFigure, HistogramFigure]:
    """The report's two figures as data (:mod:`cpsgraph.io.report_worker` draws them beside the rest)."""
    return plan_of(solution, adjustment), histogram_figure(adjustment)


def plan_of(solution: Solution, adjustment: Adjustment) -> PlanFigure:
    """The plan's data: :func:`plan_figure` with the solution's ellipses and the flagged shots."""
    return plan_figure(solution, ellipses(solution), _flagged_shots(adjustment))


def _flagged_shots(adjustment: Adjustment) -> set[int]:
    """The log's shots of the flagged components (a tie's component has no shot)."""
    return {c.shot for c in adjustment.suspected if c.shot is not None}


def _format(x: float, unit_scale: float = 1.0, digits: int = 4) -> str:
    return f"{x * unit_scale:.{digits}f}" if math.isfinite(x) else "&ndash;"


def _component_unit(c: Component) -> tuple[float, str]:
    return kinds.kind(c.component).report_scale  # mm for a length, mrad for an angle


def _observation_table(components: list[Component]) -> str:
    head = (
        "<tr><th>row</th><th>station</th><th>target</th><th>component</th><th>residual</th><th>&sigma;</th>"
        "<th>r</th><th>w</th><th>MDB</th><th>MDB effect (mm)</th></tr>"
    )
    body = []
    for c in components:
        scale, unit = _component_unit(c)
        cls = ' class="flag"' if c.flagged else ""
        body.append(
            f"<tr{cls}><td>{c.row}</td><td>{html.escape(c.station)}</td><td>{html.escape(c.target)}</td><td>{c.component}</td>"
            f"<td>{_format(c.residual, scale, 3)} {unit}</td><td>{_format(c.sigma, scale, 3)} {unit}</td>"
            f"<td>{_format(c.redundancy, 1, 3)}</td><td>{_format(c.w, 1, 2)}</td>"
            f"<td>{_format(c.mdb, scale, 2)} {unit}</td><td>{_format(c.external_m, 1000.0, 1)}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


def _coordinate_table(solution: Solution, ellipse_of: dict[str, Ellipse], names: Sequence[str]) -> str:
    head = (
        "<tr><th>name</th><th>kind</th><th>x (m)</th><th>y (m)</th><th>z (m)</th>"
        "<th>&sigma;x (mm)</th><th>&sigma;y (mm)</th>"
        "<th>&sigma;z (mm)</th><th>a95 (mm)</th><th>b95 (mm)</th><th>&theta; (deg from east)</th></tr>"
    )
    body = []
    for name in names:
        p = solution.position(name)
        sig = np.sqrt(np.clip(np.diag(solution.covariance(name))[:3], 0.0, None))
        a, b, angle = ellipse_of[name]
        body.append(
            f"<tr><td>{html.escape(name)}</td><td>{'stop' if solution.is_station(name) else 'point'}</td>"
            + "".join(f"<td>{v:.4f}</td>" for v in p)
            + "".join(f"<td>{v * 1000:.2f}</td>" for v in sig)
            + f"<td>{a * 1000:.2f}</td><td>{b * 1000:.2f}</td><td>{math.degrees(angle):.1f}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


def _full_table(file: str, linked: Collection[str]) -> str:
    return f'<a href="{file}">{file}</a>' if file in linked else file


def _worst_components(components: list[Component], limit: int) -> list[Component]:
    """The ``limit`` components of largest |w|, largest first (those without a w, r = 0, last)."""
    size = np.array([abs(c.w) if math.isfinite(c.w) else -1.0 for c in components])
    order = np.argsort(-size, kind="stable")[:limit]
    return [components[i] for i in order]


def _observations_section(adjustment: Adjustment, linked: Collection[str]) -> str:
    """Every component up to :data:`MAX_REPORT_ROWS`; beyond, the ones of largest |w| first and the
    full table linked."""
    components = adjustment.components
    if len(components) <= MAX_REPORT_ROWS:
        return _observation_table(components)
    listed = _observation_table(_worst_components(components, MAX_REPORT_ROWS))
    return (
        f"<p>The {MAX_REPORT_ROWS} of largest |w| of {len(components)}, largest first; all of them are in "
        f"{_full_table('observations.csv', linked)}.</p>{listed}"
    )


def _flagged_section(adjustment: Adjustment, linked: Collection[str]) -> str:
    suspected = adjustment.suspected
    if not suspected:
        return "<p>No component exceeds the critical value.</p>"
    more = (
        f"<p>The first {MAX_REPORT_ROWS} of {len(suspected)} flagged; all of them are in "
        f"{_full_table('observations.csv', linked)} (flagged = true).</p>"
        if len(suspected) > MAX_REPORT_ROWS
        else ""
    )
    return more + _observation_table(suspected[:MAX_REPORT_ROWS])


def _coordinates_section(solution: Solution, ellipse_of: dict[str, Ellipse], linked: Collection[str]) -> str:
    """Every stop and point up to :data:`MAX_COORDINATE_ROWS`; beyond, the worst (largest a95) first,
    the full table linked (estimates.csv) or, where the report has no estimates.csv beside it (the map
    command's folder), collapsed below."""
    names = solution.stations + solution.points
    if len(names) <= MAX_COORDINATE_ROWS:
        return _coordinate_table(solution, ellipse_of, names)
    a95 = np.array([ellipse_of[name][0] for name in names])
    worst = [names[i] for i in np.argsort(-a95, kind="stable")[:MAX_COORDINATE_ROWS]]
    listed = _coordinate_table(solution, ellipse_of, worst)
    head = f"<p>The {MAX_COORDINATE_ROWS} of largest a95 of {len(names)} stops and points, largest first; "
    if "estimates.csv" in linked:
        return f"{head}all of them are in {_full_table('estimates.csv', linked)}.</p>{listed}"
    full = _coordinate_table(solution, ellipse_of, names)
    return f"{head}all of them below.</p>{listed}<details><summary>All {len(names)}</summary>{full}</details>"


STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; background: #fff; }
h1 { font-size: 1.6em; } h2 { font-size: 1.2em; margin-top: 1.5em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eef; } tr.flag td { background: #fdd; } tr.low td { background: #ffe9c7; }
.pass { color: #070; font-weight: bold; } .fail { color: #b00; font-weight: bold; }
img { max-width: 100%; border: 1px solid #ddd; }
"""


def report_html(
    solution: Solution,
    adjustment: Adjustment,
    source: str,
    settings: dict[str, object],
    linked: Collection[str] = (),
    components: VarianceComponents | None = None,
    relative: RelativePrecisions | None = None,
    figures: Callable[[], tuple[str, str]] | None = None,
) -> str:
    """The report's text; ``linked``: the files of :data:`LINKABLE` beside it (a summarised table
    links to its full version there); ``components`` (VarianceComponents) and ``relative``
    (RelativePrecisions) add their sections (:mod:`cpsgraph.io.report_deliverables`).  ``figures``:
    gives the plan's and the histogram's base64 PNGs when the text is ready (a worker drew them
    meanwhile, :mod:`cpsgraph.io.report_worker`); without it they are drawn here."""
    from cpsgraph.io.report_deliverables import relative_precision_section, variance_components_section
    from cpsgraph.io.report_survey import budget_section, stops_section, survey_observations_section

    ellipse_of = ellipses(solution)
    test = adjustment.global_test
    verdict = _VERDICTS[adjustment.status]
    rows = [
        ("campaign log", html.escape(source)),
        *header_rows(source)[:2],  # date, software and version
        ("solver", html.escape(", ".join(f"{k} = {v}" for k, v in settings.items()))),
        ("observations (rows) / unknowns", f"{adjustment.n_rows} / {adjustment.n_unknowns}"),
        ("shot components", str(len(adjustment.components))),
        ("degrees of freedom", str(adjustment.dof)),
        ("vᵀPv", f"{adjustment.vtpv:.4f}"),
        ("a-posteriori σ0 (a priori 1)", f"{adjustment.sigma0:.4f}" if math.isfinite(adjustment.sigma0) else "&ndash;"),
        (
            f"global test (χ², two-sided, α = {test.alpha:g})",
            f"{_format(test.lower, 1, 3)} ≤ {_format(test.statistic, 1, 3)} ≤ {_format(test.upper, 1, 3)}: {verdict}",
        ),
        ("w-test critical value", f"{adjustment.critical_w:.3f} (α_w = {adjustment.alpha_w:g}, power 0.8 for the MDB)"),
        *_before_snooping_rows(adjustment.before_snooping),
    ]
    summary = (
        "<table>"
        + "".join(f"<tr><th style='text-align:left'>{k}</th><td style='text-align:left'>{v}</td></tr>" for k, v in rows)
        + "</table>"
    )
    flagged = _flagged_section(adjustment, linked)
    removed = (
        "<ul>"
        + "".join(
            f"<li>row {r['row']}: {html.escape(str(r['station']))} &rarr; {html.escape(str(r['target']))} "
            f"{r['component']} (w = {r['w']:.2f})</li>"
            for r in adjustment.removed
        )
        + "</ul>"
        if adjustment.removed
        else "<p>None.</p>"
    )
    notes = "".join(f"<p>{html.escape(n)}</p>" for n in adjustment.notes)
    hypotheses = _hypotheses_list(adjustment.hypotheses) + _unverifiable_list(adjustment.unverifiable)
    sections = {
        "budget": budget_section(solution),
        "coordinates": _coordinates_section(solution, ellipse_of, linked),
        "stops": stops_section(solution, settings, adjustment, MAX_COORDINATE_ROWS),
        "components": variance_components_section(components),
        "relative": relative_precision_section(relative, linked),
        "survey": survey_observations_section(adjustment, linked, settings, MAX_REPORT_ROWS),
        "reliability": _observations_section(adjustment, linked),
    }
    if figures is not None:
        plan, histogram = figures()
    else:
        plan = plan_plot(solution, ellipse_of, _flagged_shots(adjustment))
        histogram = residual_histogram(adjustment)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Adjustment report: {html.escape(source)}</title>
<style>{STYLE}</style></head>
<body>
<h1>Adjustment report</h1>
<h2>Summary and global model test</h2>
{summary}
<h2>Flagged observations (|w| above {adjustment.critical_w:.2f}), largest first</h2>
{flagged}
<h2>Identified and adapted (DIA: detection, identification, adaptation)</h2>
{hypotheses}
<h2>Removed by data snooping</h2>
{removed}{notes}
<h2>Error budget: systematic effects (log.yaml)</h2>
{sections["budget"]}
<h2>Network plan</h2>
<img alt="network plan with error ellipses" src="data:image/png;base64,{plan}">
<h2>Coordinates, a-priori σ and 95 % error ellipses</h2>
{sections["coordinates"]}
<h2>Stops: orientation (yaw) and sigmas</h2>
{sections["stops"]}
<h2>Variance components of the observation groups</h2>
{sections["components"]}
<h2>Relative precision</h2>
{sections["relative"]}
<h2>Standardized residuals</h2>
<img alt="histogram of standardized residuals" src="data:image/png;base64,{histogram}">
<h2>All observations: observed and adjusted</h2>
{sections["survey"]}
<h2>Reliability of the observations</h2>
<p>Residual = adjusted &minus; observed; r = redundancy number; w = Baarda's standardized residual; MDB = minimal
detectable bias (power 0.8); MDB effect = largest coordinate shift an undetected bias of one MDB causes.</p>
{sections["reliability"]}
</body></html>
"""


# Adjustment.status -> the summary's words (a test that was not possible is not "FAILED", and one that
# passes only after unverifiable removals is not "passed": summary.json says null for both).
_VERDICTS = {
    "passed": '<span class="pass">passed</span>',
    "failed": '<span class="fail">FAILED</span>',
    "no test": '<span class="fail">not possible</span> (dof 0: no redundancy, nothing can be checked)',
    "unverifiable": '<span class="fail">unverifiable</span> (passes only after removals the adapted network '
    "could not have detected)",
}


def _unverifiable_list(unverifiable: list[dict[str, object]]) -> str:
    """The removals the DIA's check could not confirm (why the result is not called passed)."""
    if not unverifiable:
        return ""
    items = "".join(
        f"<li>rows {html.escape(', '.join(str(r) for r in u.get('rows') or []))} "  # type: ignore[attr-defined]
        f"({html.escape(str(u.get('station', '')))}): {html.escape(str(u.get('reason', '')))}</li>"
        for u in unverifiable
    )
    return f"<p>Not verified:</p><ul>{items}</ul>"


_HYPOTHESIS_WORDS = {
    "component": "one component wrong",
    "shot": "the whole shot wrong (a moved or wrong target)",
    "swap": "target names of two shots exchanged (adapted: exchanged back)",
}


def _before_snooping_rows(before: dict[str, object] | None) -> list[tuple[str, str]]:
    """The global test before the DIA adapted anything (none when nothing was adapted)."""
    if before is None:
        return []
    t: dict = before["global_test"]  # type: ignore[assignment]

    def value(x: object, digits: int) -> str:
        return _format(float("nan") if x is None else float(x), 1, digits)  # type: ignore[arg-type]

    verdict = "failed" if before["converged"] else "failed (least squares not converged: a screening)"
    test = f"{value(t['lower'], 3)} ≤ {value(t['statistic'], 3)} ≤ {value(t['upper'], 3)}: {verdict}"
    return [("before snooping: dof, σ0, global test", f"{before['dof']}, {value(before['sigma0'], 4)}, {test}")]


def _hypotheses_list(hypotheses: list[dict[str, object]]) -> str:
    """The DIA's adapted hypotheses in order, with their test statistic and critical value."""
    if not hypotheses:
        return "<p>None (no --snoop, or the global test passed).</p>"
    items = []
    for h in hypotheses:
        what = _HYPOTHESIS_WORDS.get(str(h["kind"]), str(h["kind"]))
        rows = ", ".join(str(r) for r in h["rows"])  # type: ignore[attr-defined]
        component = f" {h['component']}" if "component" in h else ""
        targets = " / ".join(html.escape(str(t)) for t in h["targets"])  # type: ignore[attr-defined]
        partners = h.get("inseparable_rows") or []
        alike = f"; the data fit equally well rows {html.escape(str(partners))}" if partners else ""
        items.append(
            f"<li>rows {rows}{component} ({html.escape(str(h['station']))} &rarr; {targets}): {what}; "
            f"statistic {float(h['statistic']):.2f}, q = {h['q']}, critical {float(h['critical']):.2f}{alike}</li>"  # type: ignore[arg-type]
        )
    return "<ul>" + "".join(items) + "</ul>"


def write_report(
    solution: Solution,
    adjustment: Adjustment,
    path: Path,
    source: str,
    settings: dict[str, object],
    components: VarianceComponents | None = None,
    relative: RelativePrecisions | None = None,
    figures: Callable[[], tuple[str, str]] | None = None,
) -> None:
    linked = [name for name in LINKABLE if (path.parent / name).is_file()]  # written before the report
    text = report_html(solution, adjustment, source, settings, linked, components, relative, figures)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
