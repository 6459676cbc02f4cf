"""The ``cpsgraph`` command: a thin typer layer over library functions (parse -> call -> print).

Results (the lines and tables a command ends with) go to stdout, diagnostics (errors, warnings, notes,
progress) to stderr: ``cpsgraph solve LOG --out DIR > result.txt`` keeps the result and shows the rest.
Progress is rich's bar on a terminal and plain lines otherwise (:func:`cpsgraph.progress.progress_lines`).
Every ``CpsError`` becomes one line on stderr and exit code 2, a file-system error one line and exit 1,
Ctrl-C (or SIGTERM) exit 130 (143) with no partial output left.  Every ``--out`` is checked before
any work (:func:`cpsgraph.io.atomic.prepare_output`): a non-empty folder or a file is refused unless
``--overwrite`` is given, and never may it be, hold or replace something inside an input: every file the
command reads, directly or through a config, scene or campaign (:func:`cpsgraph.studies.config.command_inputs`).
User text (names, paths) is printed as text, never as rich markup.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from cpsgraph.errors import CpsError
from cpsgraph.progress import progress_lines, restore_signals, stop_on_signals, stop_signal

stop_on_signals(program_only=True)  # before numpy, pydantic load (0.2 + 0.5 s): a signal then exits 130/143 too

from cpsgraph.io.atomic import prepare_output  # noqa: E402
from cpsgraph.studies.config import command_inputs  # noqa: E402

if TYPE_CHECKING:  # the solve command's helpers (their modules load when the command runs)
    from cpsgraph.campaign.crs import GridReduction
    from cpsgraph.campaign.log import CampaignLog
    from cpsgraph.estimation.adjusted import AdjustedSolution
    from cpsgraph.estimation.relative_precision import RelativePrecisions, Tolerance
    from cpsgraph.io.report_worker import FigureWorker

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="CPS factor-graph estimation: simulate, solve, run experiments."
)
console = Console(stderr=True)  # diagnostics: errors, warnings, notes, progress
results_console = Console()  # results: a command's final lines and tables (stdout)


def _print(*objects: object, **options: Any) -> None:
    """A result on stdout: ``console.print`` with user text never read as markup: a name or path may hold
    ``[/]`` or ``[bold]`` (rich tags: a MarkupError, or a path printed without its brackets, naming no real
    folder).  A line of text is never wrapped either: piped, rich wraps at 80 columns, splitting a long path
    in two; a table is printed at its natural width (piped at 80 columns, rich cut compare's headers to
    "final_e…")."""
    _print_to(results_console, *objects, **options)


def _warn(*objects: object, **options: Any) -> None:
    """A diagnostic (warning, note) on stderr, printed as :func:`_print` prints."""
    _print_to(console, *objects, **options)


def _print_to(target: Console, *objects: object, **options: Any) -> None:
    from rich.measure import Measurement

    options.setdefault("soft_wrap", all(isinstance(o, str) for o in objects))
    tables = [o for o in objects if isinstance(o, Table)]
    if tables and "width" not in options:
        unbounded = target.options.update_width(10_000)
        natural = max(Measurement.get(target, unbounded, t).maximum for t in tables)
        if natural > target.width:  # print's width= only narrows: a console of the table's width
            target = Console(file=target.file, width=natural, force_terminal=target.is_terminal)
    target.print(*objects, markup=False, **options)


def _add_row(table: Table, *cells: str) -> None:
    table.add_row(*(Text(cell) for cell in cells))  # a str cell would be parsed as markup


Overwrite = Annotated[bool, typer.Option("--overwrite", help="replace an existing --out (refused otherwise)")]


def _scenario_path(path_or_name: str) -> Path:
    """A scenario YAML as given, else the built-in scenario of that name; neither: one line listing the
    built-in scenarios."""
    from cpsgraph.sim.scenarios import SCENARIO_DIR, builtin_scenario_path

    path = Path(path_or_name)
    builtin = None if path.exists() else builtin_scenario_path(path_or_name)
    if builtin is not None:
        return Path(builtin)
    if not path.exists():
        names = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml") if not p.stem.endswith("_scene")))
        raise CpsError(f"unknown scenario {path_or_name!r}: built-in scenarios are {names} (or give a scenario YAML)")
    return path


def _scenario(path: Path):
    from cpsgraph.config import load_config
    from cpsgraph.sim.scenario import ScenarioConfig

    return load_config(path, ScenarioConfig)


@app.command()
def simulate(
    scenario: Annotated[str, typer.Argument(help="scenario YAML, or the name of a built-in one (default)")],
    out: Annotated[Path, typer.Option("--out", help="log folder to write (log + truth.csv)")],
    seed: Annotated[int | None, typer.Option(min=0, help="override the scenario's seed (>= 0)")] = None,
    overwrite: Overwrite = False,
) -> None:
    """Simulate a campaign: write the campaign log and the ground truth (truth.csv, trajectory_truth.tum)."""
    from cpsgraph.campaign.log import write_log
    from cpsgraph.io.formats import write_tum
    from cpsgraph.sim.simulate import simulate as run_simulation
    from cpsgraph.sim.truth import TRUTH_COLUMNS, TRUTH_TUM, truth_rows, truth_trajectory
    from cpsgraph.studies.schedule import stop_times_s

    scenario_path = _scenario_path(scenario)
    prepare_output(out, overwrite, inputs=command_inputs(scenario_path))
    config = _scenario(scenario_path)
    campaign = run_simulation(config, seed=seed)
    truth = {"truth.csv": (TRUTH_COLUMNS, truth_rows(campaign))}
    stops, poses = truth_trajectory(campaign)
    times_s = stop_times_s(campaign)  # seconds of the planner's schedule (0.5 m/s, 37.8 s per scan)
    write_log(campaign.log, out, extra_files=truth, overwrite=overwrite)
    # Beside truth.csv, atomically (write_log's extra files are CSV tables; a scratch folder inside
    # another's cannot be renamed into place: "cannot write"): interrupted here, the log has no TUM yet.
    write_tum(out / TRUTH_TUM, [times_s[s] for s in stops], poses)
    _print(
        f"wrote {out}: {len(campaign.parent_stops)} parent stops, {campaign.log.n_shots} shots, "
        f"{campaign.distance_traveled_m:.1f} m travelled"
    )


def _truth_files(log_dir: Path) -> tuple[Path, Path]:
    """Where a simulated log's truth is: the legacy ``LOG/truth.csv``, or the campaign folder's ``truth/``."""
    return log_dir / "truth.csv", log_dir.parent / "truth" / "poses.csv"


def _truth_positions(log_dir: Path) -> dict | None:
    """Simulated logs: true positions from the first of :func:`_truth_files` that exists."""
    from cpsgraph.campaign.truth import read_truth_poses

    for truth in _truth_files(log_dir):
        if truth.is_file():
            stations, points = read_truth_poses(truth)
            return {**{name: T[:3, 3] for name, T in stations.items()}, **points}
    return None


# Exit codes of a command that adjusts: 0 the global test passes, 3 it fails (results written),
# 4 no test was possible (dof 0) or the result is unverifiable (a removal the adapted network could
# not have detected); 2 bad input.
EXIT_CODES = {"passed": 0, "failed": 3, "no test": 4, "unverifiable": 4}


def _test_line(adjustment) -> str:  # noqa: ANN001 (an Adjustment; imported lazily)
    """The global test in one phrase: passed / FAILED with its bounds, not possible at dof 0, or
    unverifiable after snooping."""
    t = adjustment.global_test
    if adjustment.status == "no test":
        return "no global test possible (dof 0: no redundancy; nothing is checked)"
    bounds = f"({t.lower:.1f} <= {t.statistic:.1f} <= {t.upper:.1f})"
    if adjustment.status == "unverifiable":
        return f"global test passed {bounds} only after removals it could not have detected: UNVERIFIABLE"
    return f"global test {'passed' if t.passed else 'FAILED'} {bounds}"


def _summary_test_line(block: dict) -> str:
    """:func:`_test_line` of a summary.json ``"adjustment"`` block (``map``, ``run`` and ``demo``)."""
    t = block["global_test"]
    if block["status"] == "no test":
        return "no global test possible (dof 0: no redundancy; nothing is checked)"
    bounds = f"({t['lower']:.1f} <= {t['statistic']:.1f} <= {t['upper']:.1f})"
    if block["status"] == "unverifiable":
        return f"global test passed {bounds} only after removals it could not have detected: UNVERIFIABLE"
    return f"global test {'passed' if block['status'] == 'passed' else 'FAILED'} {bounds}"


def _consider_phrase(summary: dict) -> str:
    """' (consider 12.3 mm with the error budget)' when log.yaml has an error budget."""
    budget = summary.get("error_budget")
    if not budget:
        return ""
    return f" (consider {budget['last_sigma_xy_consider_m'] * 1000:.2f} mm with the error budget of log.yaml)"


def _exit_on_test(block: dict | None) -> None:
    """Print the test line and exit like ``solve`` (0 passed, 3 failed, 4 no test; outputs written)."""
    if not block:
        return
    sigma0 = "n/a" if block["sigma0"] is None else f"{block['sigma0']:.3f}"
    _print(f"adjustment: dof {block['dof']}, sigma0 {sigma0}, {_summary_test_line(block)}", highlight=False)
    if block["status"] != "passed":
        raise typer.Exit(EXIT_CODES[block["status"]])


# Python's cyclic collector every GC_ALLOCATIONS allocations instead of every 700 while `solve` runs:
# its passes over the objects the imports, the design and the quality control make were 0.43-0.47 s of
# CPU of a 1000-cycle solve (gc.callbacks, 519 passes), 0.10 s so (15 passes); reference counting frees
# everything else as before, and nothing it computes depends on when a cycle is collected.
GC_ALLOCATIONS = 20_000


def _fewer_gc_passes(command: Callable[..., None]) -> Callable[..., None]:
    """``command`` run with the collector's first threshold at :data:`GC_ALLOCATIONS` (restored after)."""

    @functools.wraps(command)
    def run(*args: Any, **kwargs: Any) -> None:
        previous = gc.get_threshold()
        gc.set_threshold(max(previous[0], GC_ALLOCATIONS), *previous[1:])
        try:
            command(*args, **kwargs)
        finally:
            gc.set_threshold(*previous)

    return run


# Set by a command once everything it wrote is closed and in place (``solve``): the ``cpsgraph``
# program then ends without the interpreter's teardown, which frees every module and object the
# command made one by one and collects once more: 0.17-0.25 s after a 1000-cycle solve's last line
# (wall to exit, against os._exit at that point; measured at load ~1).  Exit handlers still run.
_AT_EXIT = {"skip_teardown": False}


def _solve_wrote_everything() -> None:
    _AT_EXIT["skip_teardown"] = True


def _is_program() -> bool:
    """This process is the ``cpsgraph`` program (its console script, ``python -m cpsgraph.cli``),
    not a caller of :func:`main` (the tests, a benchmark), whose interpreter goes on."""
    main_module = sys.modules.get("__main__")
    spec = getattr(main_module, "__spec__", None)
    script = os.path.basename(getattr(main_module, "__file__", None) or "")
    return script == "cpsgraph" or getattr(spec, "name", None) == "cpsgraph.cli"


def _leave_without_teardown(code: int) -> None:
    """Exit handlers, stdout and stderr flushed, then ``os._exit(code)``; an ordinary return where a
    thread that is no daemon still runs (the interpreter would wait for it) or the handlers cannot
    be run."""
    import atexit
    import threading

    run_handlers = getattr(atexit, "_run_exitfuncs", None)
    others = [t for t in threading.enumerate() if t is not threading.main_thread()]
    if run_handlers is None or any(t.is_alive() and not t.daemon for t in others):
        return
    run_handlers()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


@app.command()
@_fewer_gc_passes
def solve(
    log_dir: Annotated[Path, typer.Argument(help="campaign log folder")],
    out: Annotated[Path, typer.Option("--out", help="output folder for estimates.csv")],
    method: Annotated[str, typer.Option(help="batch | isam2")] = "batch",
    model: Annotated[str, typer.Option(help="fast (C++ factors) | reference (Python CustomFactor)")] = "fast",
    alpha: Annotated[
        float | None, typer.Option("--alpha", help="global test level (default: log.yaml, else 0.05)")
    ] = None,
    alpha_w: Annotated[float, typer.Option("--alpha-w", help="level of the per-component w-test")] = 0.001,
    snoop: Annotated[
        bool,
        typer.Option(
            "--snoop",
            help="DIA: remove the worst component or shot, or undo a target swap; repeat until the test passes",
        ),
    ] = False,
    robust: Annotated[
        str | None, typer.Option("--robust", help="huber | cauchy | gnc: down-weight shot components instead")
    ] = None,
    vce: Annotated[
        bool,
        typer.Option("--vce", help="estimate each observation group's variance factor (Förstner) and re-weight"),
    ] = False,
    pair: Annotated[
        list[str] | None,
        typer.Option("--pair", help="A,B: a pair of stops or points for the relative precision (repeatable)"),
    ] = None,
    tolerance: Annotated[
        str, typer.Option("--tolerance", help="relative precision allowed, A,B = A metres + B ppm (ALTA/NSPS)")
    ] = "0.02,50",
    angle_unit: Annotated[
        str, typer.Option("--angle-unit", help="angles in report.html: dms (sigmas in arc-seconds) | gon | mrad")
    ] = "dms",
    sigma_act: Annotated[
        str, typer.Option("--sigma-act", help="report.html sigmas: apriori | aposteriori (times sigma0, as Gama)")
    ] = "apriori",
    overwrite: Overwrite = False,
) -> None:
    """Solve a campaign log with quality control; write estimates.csv (world-frame sigmas),
    observations.csv, relative_precision.csv, trajectory.tum, summary.json and report.html (variance
    components of the observation groups, 95 % relative ellipses of consecutive stops, every stop to
    the first and each --pair, against --tolerance).  Exit 0: the global test
    passes; 3: it fails (results written); 4: no test possible (dof 0) or unverifiable after
    --snoop (results written); 2: bad input, a rank-deficient network or a solve that did not converge."""
    from cpsgraph.estimation.adjusted import solve_adjusted
    from cpsgraph.estimation.quality import DEFAULT_ALPHA, log_alpha
    from cpsgraph.estimation.relative_precision import Tolerance, parse_pair
    from cpsgraph.io.estimates import write_solution
    from cpsgraph.io.report_worker import FigureWorker

    settings = {
        "method": method,
        "model": model,
        "alpha_w": alpha_w,
        "snoop": snoop,
        "robust": robust or "none",
        "vce": vce,
        "angle_unit": angle_unit,
        "sigma_act": sigma_act,
    }
    _check_solve_options(settings, robust)
    named_pairs = [parse_pair(p) for p in pair or []]
    allowed = Tolerance.parse(tolerance)
    for name, value in (("--alpha", alpha), ("--alpha-w", alpha_w)):
        if value is not None and not 0.0 < value < 1.0:
            raise CpsError(f"{name} must be in (0, 1), not {value}")
    inputs = command_inputs(log_dir, *_truth_files(log_dir))  # the truth outside the log is read too
    prepare_output(out, overwrite, inputs=inputs)
    log, grid = _solve_input(log_dir, named_pairs)
    figures = FigureWorker.start()  # report.html's figures: a forked process imports matplotlib meanwhile
    alpha = alpha if alpha is not None else (log_alpha(log) or DEFAULT_ALPHA)
    # Raises on a rank-deficient network before anything is written.
    solution = solve_adjusted(
        log,
        method,
        model,
        alpha=alpha,
        alpha_w=alpha_w,
        snoop=snoop,
        robust=robust,
        vce=vce,  # type: ignore[arg-type]
    )
    relative = _marginals_and_figures(solution, figures, named_pairs, allowed)
    summary = _solve_summary(solution, log_dir, model, robust, grid, relative)
    write_solution(
        out,
        solution,
        summary,
        solution.adjustment,
        settings,
        overwrite=overwrite,
        inputs=inputs,
        components=solution.variance_components,
        relative=relative,
        figures=figures,
    )
    _print_solved(out, method, vce, solution, summary, relative, allowed)
    _solve_wrote_everything()
    if solution.adjustment.status != "passed":
        raise typer.Exit(EXIT_CODES[solution.adjustment.status])


def _check_solve_options(settings: dict[str, Any], robust: str | None) -> None:
    """``solve``'s choices checked before anything is read: one line naming the option."""
    from cpsgraph.estimation.snooping import ROBUST_K

    method, model = settings["method"], settings["model"]
    if method not in ("batch", "isam2"):
        raise CpsError(f"--method must be batch or isam2, not {method!r}")
    if model not in ("fast", "reference"):
        raise CpsError(f"--model must be fast or reference, not {model!r}")
    if robust is not None and robust not in ROBUST_K:
        raise CpsError(f"--robust must be huber, cauchy or gnc, not {robust!r}")
    if settings["snoop"] and robust:
        raise CpsError("--snoop and --robust are alternatives: give one")
    if settings["angle_unit"] not in ("dms", "gon", "mrad"):
        raise CpsError(f"--angle-unit must be dms, gon or mrad, not {settings['angle_unit']!r}")
    if settings["sigma_act"] not in ("apriori", "aposteriori"):
        raise CpsError(f"--sigma-act must be apriori or aposteriori, not {settings['sigma_act']!r}")
    if settings["vce"] and robust:
        raise CpsError("--vce and --robust are alternatives: variance components need least squares")


def _solve_input(log_dir: Path, named_pairs: list[tuple[str, str]]) -> tuple[CampaignLog, GridReduction | None]:
    """The log reduced to its CRS grid (log.yaml ``crs``; None without) with every ``--pair`` name
    checked against its stops and points."""
    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.campaign.log import read_log

    log, grid = reduce_to_crs(read_log(log_dir))  # log.yaml crs: reduced to its grid (campaign/crs.py)
    known = set(log.stations) | set(log.points)
    for a, b in named_pairs:
        for name in (a, b):
            if name not in known:
                raise CpsError(f"--pair {a},{b}: {name!r} is no stop or point of {log_dir}")
    return log, grid


def _marginals_and_figures(
    solution: AdjustedSolution,
    figures: FigureWorker | None,
    named_pairs: list[tuple[str, str]],
    allowed: Tolerance,
) -> RelativePrecisions:
    """The marginals and the relative precisions from the adjustment's elimination, which is then
    freed (peak memory); the figures' data handed to the worker as soon as each is known (it draws
    the histogram while the marginals are computed here, then the plan while the files are written)."""
    adjustment = solution.adjustment
    assert adjustment is not None
    if figures is not None:
        from cpsgraph.io.report import histogram_figure, plan_of

        figures.submit_histogram(histogram_figure(adjustment))
    solution.keep_marginals()  # estimates.csv's sigmas from the same elimination (no second factorisation)
    if figures is not None:
        figures.submit_plan(plan_of(solution, adjustment))
    relative = solution.relative_precision(named_pairs, allowed)
    adjustment.linear = None  # its last user: the elimination freed before the outputs (peak memory)
    return relative


def _solve_summary(
    solution: AdjustedSolution,
    log_dir: Path,
    model: str,
    robust: str | None,
    grid: GridReduction | None,
    relative: RelativePrecisions,
) -> dict:
    """summary.json's content: the solution's, the adjustment's, the CRS, the error budget and the deliverables."""
    from cpsgraph.io.estimates import add_deliverables, solution_summary

    summary = solution_summary(solution, str(log_dir), model, _truth_positions(log_dir))
    summary.update(robust=robust, adjustment=solution.adjustment.summary())
    if grid is not None:  # every coordinate written is the CRS's
        summary["crs"] = grid.summary()
    summary["error_budget"] = solution.budget.summary(solution) if solution.budget is not None else None
    add_deliverables(summary, solution.variance_components, relative)
    return summary


def _print_solved(
    out: Path,
    method: str,
    vce: bool,
    solution: AdjustedSolution,
    summary: dict,
    relative: RelativePrecisions,
    allowed: Tolerance,
) -> None:
    """``solve``'s result lines: the variance factors, the relative precision, what was written and the test."""
    adjustment = solution.adjustment
    if solution.variance_components is not None:
        factors = ", ".join(f"{g.group} {g.sigma_factor:.2f}" for g in solution.variance_components.groups)
        _print(f"sigma factors ({'re-weighted' if vce else 'one step; --vce iterates and re-weights'}): {factors}")
    exceeding = int(len(relative) - int(relative.passed.sum()))
    _print(
        f"relative precision: {len(relative)} pairs, {exceeding} exceed {allowed.a_m * 1000:g} mm + "
        f"{allowed.b_ppm:g} ppm (relative_precision.csv)"
    )
    _print(
        f"wrote {out}/estimates.csv, observations.csv, trajectory.tum, summary.json, report.html ({method}): "
        f"last stop {summary['last_station']} "
        f"sigma_xy = {summary['last_sigma_xy_m'] * 1000:.2f} mm{_consider_phrase(summary)}; "
        f"dof {adjustment.dof}, sigma0 {adjustment.sigma0:.3f}, "
        f"{_test_line(adjustment)}, "
        f"{len(adjustment.suspected)} flagged, {len(adjustment.removed)} removed",
        highlight=False,
    )


@app.command("map")
def map_command(
    campaign: Annotated[Path, typer.Argument(help="campaign folder: log/, scans/, rig.yaml (docs/campaign.md)")],
    out: Annotated[Path, typer.Option("--out", help="output folder (written whole, or not at all)")],
    method: Annotated[str | None, typer.Option("--method", help="batch | isam2 (default: campaign.yaml)")] = None,
    refine: Annotated[str | None, typer.Option("--refine", help="icp: refine with calibrated ICP factors")] = None,
    landmarks: Annotated[
        bool | None, typer.Option("--landmarks/--no-landmarks", help="use the shots to the landmarks")
    ] = None,
    overwrite: Overwrite = False,
    executor: Annotated[
        str, typer.Option("--executor", help="who merges the voxel map's tiles: local (here) | ray (RAY_ADDRESS)")
    ] = "local",
    copc: Annotated[
        bool, typer.Option("--copc", help="also map.copc.laz: map.laz's points in an octree (Potree, QGIS, PDAL)")
    ] = False,
) -> None:
    """Solve a campaign, put every scan into the world: map.ply/.laz, trajectory, recording.rrd, summary.json."""
    from cpsgraph.pipeline import map_campaign
    from cpsgraph.studies.executor import tile_executor

    s = map_campaign(
        campaign,
        out,
        method=method,
        landmarks=landmarks,
        refine=refine,
        overwrite=overwrite,
        tile_executor=tile_executor(executor),
        copc=copc,
    )
    _print(
        f"{s['name']}: {s['n_scans']} scans, {s['n_stops']} stops, {s['n_map_points']} map points "
        f"({s['map_voxel_m']:g} m voxels); last stop sigma_xy = {s['last_sigma_xy_m'] * 1000:.2f} mm"
    )
    if "final_position_error_m" in s:
        _print(
            f"against truth/: final error {s['final_position_error_m']:.4f} m ({s['final_error_percent']:.3f} %), "
            f"map RMS {s['map_accuracy_rms_m'] * 1000:.2f} mm "
            f"(floor {s['map_accuracy_true_poses_rms_m'] * 1000:.2f} mm)"
        )
    adjustment = s["adjustment"]
    _print(f"{len(adjustment['suspected'])} shot component(s) flagged (report.html)")
    copc_file = ", map.copc.laz" if copc else ""
    _print(
        f"wrote {out}: map.ply, map.laz{copc_file}, map.e57, trajectory_estimate.tum, summary.json, report.html, "
        "recording.rrd"
    )
    _print(f"open the recording: rerun {out / 'recording.rrd'}", highlight=False, soft_wrap=True)
    _exit_on_test(adjustment)


@app.command()
def run(
    config: Annotated[Path, typer.Argument(help="experiment YAML (experiments/*.yaml)")],
    out: Annotated[Path, typer.Option("--out", help="output folder (written whole, or not at all)")],
    overwrite: Overwrite = False,
) -> None:
    """Run an experiment config end to end and write results.json and its outputs."""
    from cpsgraph.studies import run_experiment

    prepare_output(out, overwrite, inputs=command_inputs(config))
    results = run_experiment(config, out, overwrite=overwrite)
    if "_meta" in results:  # a kind: compare config
        _print_comparison(results, out)
        return
    table = Table(title=Text(f"{config.name} -> {out}"))
    table.add_column("result")
    table.add_column("value", justify="right")
    for key, value in results.items():
        if isinstance(value, (int, float, str)):
            _add_row(table, key, f"{value:.6g}" if isinstance(value, float) else str(value))
    _print(table)
    _exit_on_test(results.get("adjustment"))


def _print_comparison(comparison: dict, out: Path) -> None:
    from cpsgraph.studies.compare import METRICS, format_stat

    table = Table(title=Text(f"{comparison['_meta']['name']}: {comparison['_meta']['trials']} trials -> {out}"))
    table.add_column("method")
    for metric in METRICS:
        table.add_column(metric, justify="right")
    for method, row in comparison.items():
        if not method.startswith("_"):
            _add_row(table, method, *(format_stat(row[m]) for m in METRICS))
    _print(table)


@app.command()
def compare(
    config: Annotated[Path, typer.Argument(help="comparison YAML (experiments/compare_*.yaml)")],
    out: Annotated[Path, typer.Option("--out", help="output folder (written whole, or not at all)")],
    trials: Annotated[int | None, typer.Option("--trials", help="override the config's number of trials")] = None,
    executor: Annotated[
        str, typer.Option("--executor", help="local (process pool) | ray (RAY_ADDRESS or a local Ray)")
    ] = "local",
    overwrite: Overwrite = False,
) -> None:
    """CPS vs CPS+back-projection vs CPS+ICP vs ICP alone vs dead reckoning, same campaigns and seeds."""
    from cpsgraph.studies.compare import run_compare
    from cpsgraph.studies.executor import check_executor

    check_executor(executor)
    prepare_output(out, overwrite, inputs=command_inputs(config))
    comparison = run_compare(config, out, trials=trials, executor=executor, overwrite=overwrite)
    _print_comparison(comparison, out)


@app.command()
def plan(
    scene: Annotated[Path, typer.Argument(help="scene parameter file (datasets/*.yaml) or a mesh (PLY/OBJ)")],
    out: Annotated[Path, typer.Option("--out", help="output folder (written whole, or not at all)")],
    config: Annotated[Path | None, typer.Option("--config", help="PLAN.yaml (defaults if omitted)")] = None,
    max_duration: Annotated[str | None, typer.Option("--max-duration", help="duration budget, e.g. 2h, 90min")] = None,
    target_sigma: Annotated[
        str | None, typer.Option("--target-sigma", help="consider σxy to reach, e.g. 20mm (minimises duration)")
    ] = None,
    min_coverage: Annotated[float | None, typer.Option("--min-coverage", help="share of the surfaces to cover")] = None,
    priority: Annotated[
        str | None, typer.Option("--priority", help="with a duration budget: sigma (default) or coverage first")
    ] = None,
    min_redundancy: Annotated[
        float | None, typer.Option("--min-redundancy", help="every shot component's redundancy number at least")
    ] = None,
    max_mdb_effect: Annotated[
        str | None, typer.Option("--max-mdb-effect", help="largest shift one undetected MDB may cause, e.g. 10mm")
    ] = None,
    from_campaign: Annotated[
        Path | None, typer.Option("--from", help="plan the rest of this campaign folder from its solved last stop")
    ] = None,
    overwrite: Overwrite = False,
) -> None:
    """Plan a campaign: scan stations, route, children's stops, the dance; predicted accuracy, coverage, time."""
    from cpsgraph.studies.planner import run_plan

    prepare_output(out, overwrite, inputs=command_inputs(scene, config, from_campaign))
    budgets = {
        "max_duration_s": max_duration,
        "target_sigma_m": target_sigma,
        "min_coverage": min_coverage,
        "priority": priority,
        "min_redundancy": min_redundancy,
        "max_mdb_effect_m": max_mdb_effect,
    }
    summary = run_plan(scene, out, config, overwrite=overwrite, budgets=budgets, from_campaign=from_campaign)
    table = Table(title=Text(f"plan {scene.name} -> {out}/plan.yaml"))
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        _add_row(table, key, f"{value:.6g}" if isinstance(value, float) else str(value))
    _print(table)


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="output folder (written whole, or not at all)")] = Path("out/demo"),
    overwrite: Overwrite = False,
) -> None:
    """A small simulated building measured end to end: campaign folder written, mapped, report and recording."""
    from cpsgraph.studies.demo import DEMO_CONFIG, DEMO_FIGURES, demo_outputs, run_demo

    prepare_output(out, overwrite, inputs=command_inputs(DEMO_CONFIG))
    results = run_demo(out, overwrite=overwrite)
    table = Table(title="cpsgraph demo: a small building (cpsgraph/sim/scenarios/demo_building.yaml)")
    for column in ("quantity", "value"):
        table.add_column(column)
    for key in DEMO_FIGURES:
        value = results[key]
        _add_row(table, key, f"{value:.6g}" if isinstance(value, float) else str(value))
    _print(table)
    paths = demo_outputs(out)
    for label, path in paths.items():
        _print(f"{label:>16}: {path}", highlight=False, soft_wrap=True)
    for line in (
        f"open the recording:  rerun {paths['recording']}",
        f"open the map:        CloudCompare {paths['map']}  (any LAS/LAZ viewer; map.ply for Open3D/MeshLab)",
        f"map it again:        cpsgraph map {paths['campaign folder']} --out {paths['campaign folder']}-remapped",
    ):
        _print(line, highlight=False, soft_wrap=True)
    _exit_on_test(results.get("adjustment"))


import_app = typer.Typer(no_args_is_help=True, help="Import a survey network from another program as a campaign log.")
app.add_typer(import_app, name="import")


@import_app.command("gama")
def import_gama_command(
    network: Annotated[Path, typer.Argument(help="GNU Gama gama-local XML network (.gkf)")],
    out: Annotated[Path, typer.Option("--out", help="campaign log folder to write (format 2)")],
    overwrite: Overwrite = False,
    heights: Annotated[
        str,
        typer.Option(
            "--heights",
            help="exact: instrument/target heights as setup and prism ties (default); "
            "gama: slope distances and zenith angles reduced to the marks as gama-local does",
        ),
    ] = "exact",
) -> None:
    """Import a gama-local network; say in one line each what is left out, as Gama does."""
    from cpsgraph.campaign.gama import HEIGHT_MODELS
    from cpsgraph.campaign.log import write_log
    from cpsgraph.estimation.screening import screened_gama_import

    if heights not in HEIGHT_MODELS:
        raise CpsError(f"--heights must be {' or '.join(HEIGHT_MODELS)}, not {heights!r}")
    prepare_output(out, overwrite, inputs=command_inputs(network))
    imported = screened_gama_import(network, heights)
    write_log(imported.log, out, overwrite=overwrite)
    for note in imported.notes:
        _warn(f"note: {note}", highlight=False, soft_wrap=True)
    log = imported.log
    n_observations = log.n_observations  # every kind: gama-local counts its distances too
    _print(f"wrote {out}: {len(log.stations)} setups, {len(log.points)} points, {n_observations} observations")


export_app = typer.Typer(no_args_is_help=True, help="Export a campaign log for another program.")
app.add_typer(export_app, name="export")


@export_app.command("gama")
def export_gama_command(
    log_dir: Annotated[Path, typer.Argument(help="campaign log folder (levelled shots)")],
    out: Annotated[Path, typer.Option("--out", help="gama-local XML network to write (.gkf)")],
    overwrite: Overwrite = False,
) -> None:
    """Write a levelled log as a gama-local network, to cross-check it in GNU Gama."""
    from cpsgraph.campaign.gama_export import export_gama
    from cpsgraph.campaign.log import read_log
    from cpsgraph.io.atomic import atomic_path, prepare_output_file

    prepare_output_file(out, overwrite, inputs=command_inputs(log_dir))
    warnings: list[str] = []
    tree = export_gama(read_log(log_dir), out, warnings=warnings)
    with atomic_path(out) as tmp:
        tree.write(tmp, encoding="utf-8", xml_declaration=True)
    for line in warnings:
        _warn(f"warning: {line}")
    _print(f"wrote {out}")


def _host_port(text: str, option: str) -> tuple[str, int]:
    """HOST:PORT of ``live`` and ``sim-instrument`` options: one parser (cpsgraph.live.events)."""
    from cpsgraph.live.events import host_port

    return host_port(text, option)


@app.command("live")
def live_command(
    campaign: Annotated[Path, typer.Argument(help="campaign folder (log/control.csv given; the journal goes to log/)")],
    instrument: Annotated[str, typer.Option("--instrument", help="geocom+tcp://HOST:PORT or geocom+serial:///dev/DEVICE")],
    plan: Annotated[Path | None, typer.Option("--plan", help="plan.yaml: the stops of each robot, in order")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue the campaign's journal after a crash")] = False,
    events: Annotated[
        str | None,
        typer.Option("--events", help="robot events from tcp://HOST:PORT (answers back on it); default stdin/stdout"),
    ] = None,
    alpha: Annotated[
        float | None, typer.Option("--alpha", help="significance level of the innovation test [default: 0.01]")
    ] = None,
    reshoots: Annotated[
        int | None, typer.Option("--reshoots", min=0, help="re-measurements of a failing shot [default: 2]")
    ] = None,
    no_reshoot: Annotated[
        bool, typer.Option("--no-reshoot", help="log every shot as measured (failing ones flagged)")
    ] = False,
    timeout: Annotated[int, typer.Option("--timeout", min=1, help="seconds to wait for an instrument reply")] = 5,
    settings: Annotated[
        Path | None,
        typer.Option("--config", help="live settings YAML (sigmas, test, odometry); default CAMPAIGN/live.yaml"),
    ] = None,
    no_recording: Annotated[
        bool, typer.Option("--no-recording", help="do not stream CAMPAIGN/live/recording.rrd")
    ] = False,
    rerun_url: Annotated[
        str | None, typer.Option("--rerun", help="also stream to a rerun viewer: rerun+http://HOST:PORT/proxy")
    ] = None,
) -> None:
    """Run a campaign live: robot events in, GeoCOM shots tested at the shot, journaled, answered (docs/live.md)."""
    from cpsgraph.live.events import open_event_stream
    from cpsgraph.live.instrument import open_instrument
    from cpsgraph.live.run import LiveRun, read_plan, run_config

    live_settings = {"alpha": alpha, "max_reshoots": reshoots, "reshoot": False if no_reshoot else None}
    config = run_config(
        campaign, settings, live_settings, recording=False if no_recording else None, rerun_url=rerun_url
    )
    robots = read_plan(plan) if plan is not None else None
    device = open_instrument(instrument, timeout_s=timeout)
    stream = open_event_stream(events, sys.stdin, sys.stdout)
    run = LiveRun(campaign, device, stream.answer, config, resume=resume, plan=robots)
    try:
        run.run(stream.lines)
    finally:
        run.close()
        stream.close()
    if not run.ended:
        _warn("warning: the event stream ended without an end event")


@app.command("sim-instrument")
def sim_instrument_command(
    scenario: Annotated[str, typer.Argument(help="scenario YAML, or the name of a built-in one (default)")],
    listen: Annotated[str, typer.Option("--listen", help="HOST:PORT of the GeoCOM server (port 0: any free)")],
    robots: Annotated[
        str | None, typer.Option("--robots", help="HOST:PORT where the simulated robots serve their event stream")
    ] = None,
    campaign: Annotated[
        Path | None,
        typer.Option("--campaign", help="write this campaign folder's log/control.csv (the live run's start)"),
    ] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="override the scenario's seed")] = None,
    speed: Annotated[float, typer.Option("--speed", help="measuring time divided by this (inf: none)")] = 1.0,
    fault: Annotated[list[str] | None, typer.Option("--fault", help="KIND@N: a fault at the N-th measurement")] = None,
) -> None:
    """A simulated total station speaking GeoCOM over TCP, and the simulated robots' event stream."""
    from cpsgraph.sim.instrument_server import parse_faults, serve, write_control, write_live_settings

    config, line_of_sight, scene_seed = _instrument_world(_scenario_path(scenario))
    seed = scene_seed if seed is None else seed
    faults = parse_faults(fault or [])
    if not speed > 0:
        raise CpsError(f"--speed {speed}: must be > 0")

    def ready(addresses, world) -> None:
        if campaign is not None:
            write_control(world.campaign, campaign)
            write_live_settings(config, campaign)
        for name, (host, port) in zip(("geocom", "robots"), addresses, strict=False):
            _print(f"{name} {host}:{port}")
        sys.stdout.flush()

    serve(config, _host_port(listen, "--listen"), _host_port(robots, "--robots") if robots else None,
          seed=seed, speed=speed, faults=faults, ready=ready, line_of_sight=line_of_sight)


def _instrument_world(path: Path):
    """The simulated instrument's world: a scenario YAML (open field), or a ``kind: mapping`` experiment
    (experiments/indoor_hall.yaml): its scenario, its scene's line of sight and its seed, exactly as
    ``cpsgraph run`` simulates it (studies.mapping_run.position_campaign)."""
    from cpsgraph.config import read_yaml

    data = read_yaml(path)
    if not (isinstance(data, dict) and data.get("kind") == "mapping"):
        return _scenario(path), None, None
    from cpsgraph.sim.scene import SceneRaycaster, build_scene_mesh
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    config, scene, terrain = load_mapping_experiment(data, path)
    raycaster = SceneRaycaster(build_scene_mesh(scene, terrain))
    return config.scenario, raycaster.line_of_sight, config.effective_seed


@import_app.command("gsi")
def import_gsi_command(
    field_book: Annotated[Path, typer.Argument(help="Leica GSI-8 or GSI-16 field book")],
    out: Annotated[Path, typer.Option("--out", help="campaign log folder to write")],
    control: Annotated[
        Path | None, typer.Option("--control", help="control.csv (docs/campaign_log.md); else the book's WI84-86")
    ] = None,
    overwrite: Overwrite = False,
) -> None:
    """Import a Leica GSI field book (point ids, Hz, V, slope distance, heights) as a campaign log."""
    from cpsgraph.campaign.gsi import read_gsi
    from cpsgraph.campaign.log import write_log

    prepare_output(out, overwrite, inputs=command_inputs(field_book, control))
    log = read_gsi(field_book, control)
    write_log(log, out, overwrite=overwrite)
    _print(f"wrote {out}: {len(log.stations)} stations, {len(log.points)} points, {log.n_shots} shots")


def _terminated(signum: int, frame: object) -> None:
    """Leave at once with 128 + ``signum`` after an interrupted command (its outputs removed).

    Not ``sys.exit``: a SIGINT inside an extension's start-up code (GTSAM's, run by pybind11 through
    ``PyRun_String``) leaves CPython's "unhandled KeyboardInterrupt" mark set, and the interpreter then
    killed itself with SIGINT at exit (status -2 after printing "interrupted")."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(128 + signum)


def main() -> None:
    previous = stop_on_signals()  # again for in-process callers: forget the signals of an earlier run
    _AT_EXIT["skip_teardown"] = False
    lines_before = progress_lines(True)  # progress as plain lines when stderr is not a terminal (rich: only on one)
    logging.basicConfig(level=os.environ.get("CPSGRAPH_LOG", "WARNING"), format="%(levelname)s %(name)s: %(message)s")
    try:
        code = _run_command()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    except BaseException:
        if stop_signal() is None:
            raise
        code = 1
    signum = stop_signal()
    if signum is not None:  # whatever came out of the interrupted run: ImportError, click's Abort, even success
        console.print("interrupted" if signum == signal.SIGINT else "terminated")
        _terminated(signum, None)
    restore_signals(previous)  # the program: the import-time handlers again; an in-process caller: its own
    progress_lines(lines_before)
    if _AT_EXIT["skip_teardown"] and _is_program():
        _leave_without_teardown(code)
    if code:
        sys.exit(code)


def _run_command() -> int:
    try:
        code = app(standalone_mode=False)  # a command's typer.Exit(n) comes back as n here
    except BaseException as exc:
        if stop_signal() is not None:
            raise  # reported once, by main(), as the signal
        return _reported(exc)
    return code if isinstance(code, int) else 0


def _reported(exc: BaseException) -> int:
    """One line for ``exc`` on stderr; its exit code.  Anything else is raised again."""
    if isinstance(exc, CpsError):
        console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    if isinstance(exc, KeyboardInterrupt):
        console.print("interrupted")
        return 130
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        console.print(f"[bold red]error:[/] {escape(f'{where}{exc.strerror or exc}')}", highlight=False, soft_wrap=True)
        return 1
    if isinstance(exc, Exception):
        # typer vendors its own click: recognise its usage errors and exits by their interface.
        name = type(exc).__name__
        if name == "Exit":
            return int(getattr(exc, "exit_code", 0))
        if name == "Abort":
            console.print("aborted")
            return 1
        show, exit_code = getattr(exc, "show", None), getattr(exc, "exit_code", None)
        if callable(show) and isinstance(exit_code, int):
            show()
            return exit_code
    raise exc


if __name__ == "__main__":
    main()
