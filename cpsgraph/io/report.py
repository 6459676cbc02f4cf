"""The adjustment's outputs: observations.csv, the summary.json block, and report.html (a
self-contained adjustment report: tables, a plan plot with 95 % error ellipses and a histogram of
the standardized residuals, images embedded as base64 PNG)."""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path

import numpy as np

from cpsgraph.estimation.quality import Adjustment, Component, error_ellipse
from cpsgraph.estimation.solve import Solution
from cpsgraph.io.atomic import atomic_path, atomic_write_rows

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
MAX_REPORT_ROWS = 2000  # observations listed in the HTML (all of them are in observations.csv)


def _number(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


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


def write_observations(adjustment: Adjustment, path: Path) -> None:
    """observations.csv: one line per measured component (w and mdb empty where r = 0)."""
    atomic_write_rows(path, OBSERVATION_COLUMNS, observation_rows(adjustment))


def ellipses(solution: Solution) -> dict[str, tuple[float, float, float]]:
    """95 % horizontal error ellipse (a, b, direction) of every stop and point (a-priori σ)."""
    return {name: error_ellipse(solution.covariance(name)[:2, :2]) for name in solution.stations + solution.points}


def _png(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def plan_plot(solution: Solution, ellipse_of: dict[str, tuple[float, float, float]]) -> str:
    """Plan view of the network: shots, stops, points and their 95 % ellipses (exaggerated)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    figure, axes = plt.subplots(figsize=(8, 6))
    log = solution.log
    xyz = {name: solution.position(name) for name in solution.stations + solution.points}
    segments = np.array([[xyz[s][:2], xyz[t][:2]] for s, t in zip(log.shot_station, log.shot_target, strict=True)])
    if len(segments):
        from matplotlib.collections import LineCollection

        axes.add_collection(LineCollection(segments, colors="0.75", linewidths=0.5, zorder=1))
    extent = max(np.ptp(np.array(list(xyz.values()))[:, :2], axis=0).max(), 1.0)
    largest = max((a for a, _, _ in ellipse_of.values()), default=0.0)
    scale = _round_scale(0.04 * extent / largest) if largest > 0 else 1.0
    for name, (a, b, angle) in ellipse_of.items():
        colour = "tab:red" if solution.is_station(name) else "tab:blue"
        axes.add_patch(
            Ellipse(
                xyz[name][:2],
                2 * a * scale,
                2 * b * scale,
                angle=math.degrees(angle),
                fill=False,
                edgecolor=colour,
                linewidth=0.8,
                zorder=3,
            )
        )
    stations = np.array([xyz[s][:2] for s in solution.stations])
    points = np.array([xyz[p][:2] for p in solution.points]) if solution.points else np.zeros((0, 2))
    axes.plot(stations[:, 0], stations[:, 1], "^", color="tab:red", markersize=4, label="stops", zorder=4)
    axes.plot(points[:, 0], points[:, 1], "o", color="tab:blue", markersize=3, label="points", zorder=4)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("east x (m)")
    axes.set_ylabel("north y (m)")
    axes.set_title(f"Network plan; 95 % error ellipses x{scale:g}")
    axes.legend(loc="best")
    axes.grid(alpha=0.3)
    out = _png(figure)
    plt.close(figure)
    return out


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = np.array([c.w for c in adjustment.components if math.isfinite(c.w)])
    figure, axes = plt.subplots(figsize=(7, 3.6))
    if len(w):
        limit = max(4.0, float(np.abs(w).max()) + 0.5) if len(w) else 4.0
        limit = min(limit, 50.0)
        bins = np.linspace(-limit, limit, int(min(80, max(10, 4 * limit))))
        axes.hist(
            np.clip(w, -limit, limit),
            bins=bins,
            density=True,
            color="tab:blue",
            alpha=0.6,
            label=f"w ({len(w)} components)",
        )
        x = np.linspace(-limit, limit, 400)
        axes.plot(x, np.exp(-(x**2) / 2) / math.sqrt(2 * math.pi), "k-", label="N(0, 1)")
    for sign in (-1, 1):
        axes.axvline(sign * adjustment.critical_w, color="tab:red", linestyle="--", linewidth=1)
    axes.set_xlabel("standardized residual w")
    axes.set_ylabel("density")
    axes.set_title(
        f"Standardized residuals; critical |w| = {adjustment.critical_w:.2f} (alpha_w = {adjustment.alpha_w:g})"
    )
    axes.legend(loc="upper right")
    out = _png(figure)
    plt.close(figure)
    return out


def _format(x: float, unit_scale: float = 1.0, digits: int = 4) -> str:
    return f"{x * unit_scale:.{digits}f}" if math.isfinite(x) else "&ndash;"


def _component_unit(c: Component) -> tuple[float, str]:
    return (1000.0, "mm") if c.component in ("range", "hdistance") else (1000.0, "mrad")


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


def _coordinate_table(solution: Solution, ellipse_of: dict[str, tuple[float, float, float]]) -> str:
    head = (
        "<tr><th>name</th><th>kind</th><th>x (m)</th><th>y (m)</th><th>z (m)</th>"
        "<th>&sigma;x (mm)</th><th>&sigma;y (mm)</th>"
        "<th>&sigma;z (mm)</th><th>a95 (mm)</th><th>b95 (mm)</th><th>&theta; (deg from east)</th></tr>"
    )
    body = []
    for name in solution.stations + solution.points:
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


STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; background: #fff; }
h1 { font-size: 1.6em; } h2 { font-size: 1.2em; margin-top: 1.5em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eef; } tr.flag td { background: #fdd; }
.pass { color: #070; font-weight: bold; } .fail { color: #b00; font-weight: bold; }
img { max-width: 100%; border: 1px solid #ddd; }
"""


def report_html(solution: Solution, adjustment: Adjustment, source: str, settings: dict[str, object]) -> str:
    ellipse_of = ellipses(solution)
    test = adjustment.global_test
    verdict = '<span class="pass">passed</span>' if test.passed else '<span class="fail">FAILED</span>'
    rows = [
        ("campaign log", html.escape(source)),
        ("solver", html.escape(", ".join(f"{k} = {v}" for k, v in settings.items()))),
        ("observations (rows) / unknowns", f"{adjustment.n_rows} / {adjustment.n_unknowns}"),
        ("shot components", str(len(adjustment.components))),
        ("degrees of freedom", str(adjustment.dof)),
        ("vᵀPv", f"{adjustment.vtpv:.4f}"),
        ("a-posteriori σ0 (a priori 1)", f"{adjustment.sigma0:.4f}" if math.isfinite(adjustment.sigma0) else "&ndash;"),
        (
            f"global test (χ², two-sided, α = {test.alpha:g})",
            f"{test.lower:.3f} ≤ {test.statistic:.3f} ≤ {test.upper:.3f}: {verdict}",
        ),
        ("w-test critical value", f"{adjustment.critical_w:.3f} (α_w = {adjustment.alpha_w:g}, power 0.8 for the MDB)"),
    ]
    summary = (
        "<table>"
        + "".join(f"<tr><th style='text-align:left'>{k}</th><td style='text-align:left'>{v}</td></tr>" for k, v in rows)
        + "</table>"
    )
    suspected = adjustment.suspected
    flagged = _observation_table(suspected) if suspected else "<p>No component exceeds the critical value.</p>"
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
    hypotheses = _hypotheses_list(adjustment.hypotheses)
    listed = adjustment.components[:MAX_REPORT_ROWS]
    more = (
        f"<p>First {MAX_REPORT_ROWS} of {len(adjustment.components)}; all are in observations.csv.</p>"
        if len(adjustment.components) > MAX_REPORT_ROWS
        else ""
    )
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
<h2>Network plan</h2>
<img alt="network plan with error ellipses" src="data:image/png;base64,{plan_plot(solution, ellipse_of)}">
<h2>Coordinates, a-priori σ and 95 % error ellipses</h2>
{_coordinate_table(solution, ellipse_of)}
<h2>Standardized residuals</h2>
<img alt="histogram of standardized residuals" src="data:image/png;base64,{residual_histogram(adjustment)}">
<h2>All observations</h2>
<p>Residual = adjusted &minus; observed; r = redundancy number; w = Baarda's standardized residual; MDB = minimal
detectable bias (power 0.8); MDB effect = largest coordinate shift an undetected bias of one MDB causes.</p>
{_observation_table(listed)}{more}
</body></html>
"""


_HYPOTHESIS_WORDS = {
    "component": "one component wrong",
    "shot": "the whole shot wrong (a moved or wrong target)",
    "swap": "target names of two shots exchanged (adapted: exchanged back)",
}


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
    solution: Solution, adjustment: Adjustment, path: Path, source: str, settings: dict[str, object]
) -> None:
    text = report_html(solution, adjustment, source, settings)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
