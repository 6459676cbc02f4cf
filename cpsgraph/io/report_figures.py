"""The report's two figures drawn from plain data (numbers and names, no solution): the network plan
and the histogram of the standardized residuals, each a base64 PNG.

:mod:`cpsgraph.io.report` chooses what to draw (decimation, ellipse scale, labels, title) and hands
it here as a :class:`PlanFigure` and a :class:`HistogramFigure`, so that the drawing can run in a
worker process (:mod:`cpsgraph.io.report_worker`) that imports matplotlib and nothing of the
estimation.  Drawn in the same calls, in the same order, as before the split: the same pixels.
"""

from __future__ import annotations

import base64
import io
import math
from dataclasses import dataclass

import numpy as np

from cpsgraph.geometry import FloatArray

PNG_DPI = 110


@dataclass(frozen=True)
class PlanLabels:
    """The plan's annotations (:func:`cpsgraph.io.report_survey.plan_labels`): names written beside
    their positions, the control drawn apart, the ellipses' scale bar (data units)."""

    names: list[str]
    names_xy: FloatArray  # (l, 2)
    control_xy: FloatArray | None  # (c, 2), None without control
    bar_length: float  # drawn length of the bar, its label and height
    bar_label: str
    bar_height: float


@dataclass(frozen=True)
class PlanFigure:
    """What the plan draws, chosen by :func:`cpsgraph.io.report.plan_figure` (world metres)."""

    segments: FloatArray  # (k, 2, 2) the sight lines drawn
    centres: FloatArray  # (e, 2) the ellipses drawn
    a_m: FloatArray  # (e,) their semi-axes and direction (rad from east), true size
    b_m: FloatArray
    angle_rad: FloatArray
    colours: list[str]  # (e,) edge colour of each
    scale: float  # the ellipses' exaggeration
    stations_xy: FloatArray  # (s, 2)
    points_xy: FloatArray  # (p, 2)
    title: str
    labels: PlanLabels


@dataclass(frozen=True)
class HistogramFigure:
    """The standardized residuals (finite ones) and the w-test's critical value and level."""

    w: FloatArray
    critical_w: float
    alpha_w: float


def _figure(width_in: float, height_in: float):  # noqa: ANN202 (matplotlib Figure and Axes)
    """A figure and its axes without pyplot: no global figure manager to close, no backend switch
    for the process that called."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in))
    return figure, figure.subplots()


def _png(figure) -> str:  # noqa: ANN001 (a matplotlib Figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=PNG_DPI, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def plan_png(plan: PlanFigure) -> str:
    """Plan view of the network: sight lines, the ellipses (exaggerated), stops, points, labels,
    control and the ellipses' scale bar."""
    from matplotlib.collections import LineCollection

    figure, axes = _figure(8, 6)
    if len(plan.segments):
        axes.add_collection(LineCollection(plan.segments, colors="0.75", linewidths=0.5, zorder=1))
    if len(plan.centres):
        _draw_ellipses(axes, plan)
    axes.plot(
        plan.stations_xy[:, 0], plan.stations_xy[:, 1], "^", color="tab:red", markersize=4, label="stops", zorder=4
    )
    axes.plot(plan.points_xy[:, 0], plan.points_xy[:, 1], "o", color="tab:blue", markersize=3, label="points", zorder=4)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("east x (m)")
    axes.set_ylabel("north y (m)")
    axes.set_title(plan.title)
    draw_plan_labels(axes, plan.labels)
    _placed_once(axes.legend(loc="best"))
    axes.grid(alpha=0.3)
    return _png(figure)


def _placed_once(legend) -> None:  # noqa: ANN001 (a matplotlib Legend)
    """A legend at loc="best" searches its place over every artist of the axes at each of savefig's
    layouts (its tight bounding box draws the plan twice and measures it once: three searches, each
    over every label, ellipse centre and marker; 0.1 s of a 1000-cycle plan).  The first search's
    answer is one of the fixed locations; it is kept for the other two, which (the layout only
    translated by the tight box) would find the same one: the same pixels
    (tests/test_report_worker.py draws it both ways)."""
    from matplotlib.transforms import Bbox

    search = getattr(legend, "_find_best_position", None)
    anchored = getattr(legend, "_get_anchored_bbox", None)
    if search is None or anchored is None:  # another matplotlib: search each time
        return
    chosen: list[int] = []

    def placed(width: float, height: float, renderer) -> tuple[float, float]:  # noqa: ANN001
        box, parent = Bbox.from_bounds(0, 0, width, height), legend.get_bbox_to_anchor()
        if chosen:
            x, y = anchored(chosen[0], box, parent, renderer)
            return x, y
        x, y = search(width, height, renderer)
        chosen.extend(i for i in range(1, len(legend.codes)) if tuple(anchored(i, box, parent, renderer)) == (x, y))
        return x, y

    legend._find_best_position = placed


def _draw_ellipses(axes, plan: PlanFigure) -> None:  # noqa: ANN001 (matplotlib Axes)
    """The ellipses as one EllipseCollection (one draw call instead of one patch each: 1516 patches
    cost 9.3 s of a 500-cycle report), the data limits they span as their patches did, so a plan with
    nothing decimated looks the same."""
    from matplotlib.collections import EllipseCollection

    a, b, angle, scale, centres = plan.a_m, plan.b_m, plan.angle_rad, plan.scale, plan.centres
    axes.add_collection(
        EllipseCollection(
            2 * a * scale,
            2 * b * scale,
            np.degrees(angle),
            units="xy",
            offsets=centres,
            offset_transform=axes.transData,
            facecolors="none",
            edgecolors=plan.colours,
            linewidths=0.8,
            joinstyle="miter",  # an Ellipse patch's, so a plan drawn whole is the one add_patch drew
            capstyle="butt",
            zorder=3,
        ),
        autolim=False,
    )
    # The data limits add_patch gave: the unit circle's Bézier end points and axis-aligned extrema
    # (in the circle's own frame), mapped through each ellipse: the rotated ellipse's true extent,
    # wider, moved the axes of a 50-cycle plan by a pixel.
    u = _unit_circle_limit_points()  # (k, 2)
    cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
    ux, uy = scale * a[:, None] * u[:, 0], scale * b[:, None] * u[:, 1]
    corners = np.stack([centres[:, :1] + cos * ux - sin * uy, centres[:, 1:] + sin * ux + cos * uy], axis=-1)
    axes.update_datalim(corners.reshape(-1, 2))


def _unit_circle_limit_points() -> FloatArray:
    """The points of matplotlib's unit circle its ``Axes._update_patch_limits`` takes for a patch."""
    from matplotlib.path import Path as MplPath

    points = [curve([0, *curve.axis_aligned_extrema()[1], 1]) for curve, _ in MplPath.unit_circle().iter_bezier()]
    return np.vstack(points)


def draw_plan_labels(axes, labels: PlanLabels) -> None:  # noqa: ANN001 (matplotlib Axes)
    """Point labels, the control drawn apart (black squares), and a scale bar for the exaggerated
    ellipses."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    for name, (x, y) in zip(labels.names, labels.names_xy, strict=True):
        axes.annotate(name, (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6, color="0.25", zorder=5)
    if labels.control_xy is not None:
        xy = labels.control_xy
        axes.plot(xy[:, 0], xy[:, 1], "s", mfc="none", mec="k", ms=8, mew=1.2, label="control", zorder=5)
    axes.add_artist(
        AnchoredSizeBar(
            axes.transData,
            labels.bar_length,
            labels.bar_label,
            "lower right",
            pad=0.4,
            frameon=True,
            size_vertical=labels.bar_height,
            fontproperties={"size": 7},
        )
    )


def histogram_png(histogram: HistogramFigure) -> str:
    """Histogram of the standardized residuals w with the N(0, 1) density they follow if the data
    are as good as stated, and the critical values of the w-test."""
    w = histogram.w
    figure, axes = _figure(7, 3.6)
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
        axes.axvline(sign * histogram.critical_w, color="tab:red", linestyle="--", linewidth=1)
    axes.set_xlabel("standardized residual w")
    axes.set_ylabel("density")
    axes.set_title(
        f"Standardized residuals; critical |w| = {histogram.critical_w:.2f} (alpha_w = {histogram.alpha_w:g})"
    )
    axes.legend(loc="upper right")
    return _png(figure)


def draw(figure: PlanFigure | HistogramFigure) -> str:
    """One figure's base64 PNG: :func:`plan_png` or :func:`histogram_png` by its data's type."""
    if isinstance(figure, PlanFigure):
        return plan_png(figure)
    if isinstance(figure, HistogramFigure):
        return histogram_png(figure)
    raise TypeError(f"no figure is drawn from a {type(figure).__name__}")


def warm_up() -> None:
    """Import what drawing needs and load the font once (the worker does it while the solve runs)."""
    import matplotlib.backends.backend_agg  # noqa: F401 (savefig's canvas)
    import matplotlib.collections  # noqa: F401
    import mpl_toolkits.axes_grid1.anchored_artists  # noqa: F401
    from PIL import PngImagePlugin  # noqa: F401 (the PNG writer savefig uses)

    figure, axes = _figure(1, 1)
    axes.set_title("warm")
    _png(figure)
