"""Which error source makes the paper's errors?  One source at a time, all together, over many seeds.

Positioning only (simulate with line of sight + batch solve, no scans): for every mapping experiment
(indoor hall, outdoor building, long route) and every setting, the final error of the last parent
stop over seeds 0..N-1: RMS and median as % of the distance, the position NEES (e^T C^-1 e with C
the solver's 3x3 marginal; 3 when consistent) and the ratio of actual to reported error (RMS error
over RMS sqrt(trace C)).  "alone" takes the value the experiment config gives that source and
switches every other source off; the scaled rows multiply every magnitude of the config (a FITTED
figure: the scale that would be needed, not a plausible value).

    python -m cpsgraph.studies.error_sources --seeds 40 --out experiments/error_sources.md
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cpsgraph.config import read_yaml
from cpsgraph.errors import SimulationError
from cpsgraph.estimation.budget import solve_with_budget
from cpsgraph.estimation.calibration import solve_with_calibration
from cpsgraph.geometry import ARCSEC_TO_RAD
from cpsgraph.io.atomic import atomic_write_text
from cpsgraph.sim.error_sources import ErrorSourcesConfig
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.terrain import TerrainConfig
from cpsgraph.studies.executor import run_trials
from cpsgraph.studies.mapping_run import MappingExperimentConfig, load_mapping_experiment, position_campaign
from cpsgraph.studies.seed_study import seed_study_parser, write_study

EXPERIMENTS = ("indoor_hall", "outdoor_building", "long_distance")
# "Inside its 3 sigma" in 3-D: the error inside the ellipsoid that holds a 3-sigma share (99.73 %) of
# a Gaussian, e^T C^-1 e <= chi2(3) quantile 0.9973 = 14.16.
INSIDE_3SIGMA_CHI2_3 = 14.1563
BUDGET_LABEL = "all on, budget in log.yaml: corner cubes corrected, the rest a consider covariance"
NEES_BAND_40 = (2.2, 3.8)  # 95 % band of the mean of 40 chi2(3) draws
OFF = ErrorSourcesConfig().model_dump()


def _only(errors: dict, *paths: tuple[str, str]) -> dict:
    """All sources off except the named (group, field) values, taken from ``errors``."""
    out = copy.deepcopy(OFF)
    for group, name in paths:
        out[group][name] = errors[group][name]
    out["logged_sigmas"] = errors["logged_sigmas"]
    return out


def _first_shooter(errors: dict) -> dict:
    out = copy.deepcopy(errors)
    out["prism"]["aim"] = "first_shooter"
    return out


def _scaled(errors: dict, k: float) -> dict:
    """Every magnitude of ``errors`` times k (switches and shapes unchanged)."""
    out = copy.deepcopy(errors)
    scale = {
        "edm": ("additive_constant_sigma_m", "cyclic_amplitude_m"),
        "prism": ("aim_sigma_deg", "eccentricity_sigma_m", "constant_error_sigma_m"),
        "pointing": ("sigma_at_target_m",),
        "inclinometer": ("offset_sigma_arcsec", "drift_arcsec_per_stop"),
    }
    for group, names in scale.items():
        for name in names:
            out[group][name] = errors[group][name] * k
    return out


def settings(errors: dict, scales: tuple[float, ...] = (3.0, 10.0)) -> list[tuple[str, dict]]:
    """(label, errors) rows: off, each source alone (at the config's value), all on, variants."""
    e, p, i = errors["edm"], errors["prism"], errors["inclinometer"]
    rows = [
        ('pure instrument noise (datasheet: 3 mm + 2 ppm, 5")', copy.deepcopy(OFF)),
        (
            f"EDM zero error {e['additive_constant_sigma_m'] * 1e3:g} mm alone",
            _only(errors, ("edm", "additive_constant_sigma_m")),
        ),
        (
            f"EDM cyclic error {e['cyclic_amplitude_m'] * 1e3:g} mm alone",
            _only(errors, ("edm", "cyclic_amplitude_m"), ("edm", "cyclic_period_m")),
        ),
        (
            f"corner cubes seen off-axis, aimed to {p['aim_sigma_deg']:g} deg, alone",
            _only(errors, ("prism", "tilt_effects"), ("prism", "aim_sigma_deg")),
        ),
        (
            f"corner cubes aimed at the first stop shooting them, {p['aim_sigma_deg']:g} deg, alone",
            _first_shooter(_only(errors, ("prism", "tilt_effects"), ("prism", "aim_sigma_deg"))),
        ),
        (
            f"prism eccentricity {p['eccentricity_sigma_m'] * 1e3:g} mm"
            f" + constant {p['constant_error_sigma_m'] * 1e3:g} mm alone",
            _only(errors, ("prism", "eccentricity_sigma_m"), ("prism", "constant_error_sigma_m")),
        ),
        (
            f"pointing {errors['pointing']['sigma_at_target_m'] * 1e3:g} mm at the prism (c/r) alone",
            _only(errors, ("pointing", "sigma_at_target_m")),
        ),
        (
            "shots levelled with the measured tilt (white noise only) alone",
            _only(errors, ("inclinometer", "levels_shots")),
        ),
        (
            f'inclinometer offset {i["offset_sigma_arcsec"]:g}" + drift {i["drift_arcsec_per_stop"]:g}"/stop alone',
            _only(
                errors,
                ("inclinometer", "levels_shots"),
                ("inclinometer", "offset_sigma_arcsec"),
                ("inclinometer", "drift_arcsec_per_stop"),
            ),
        ),
        ("**all sources on (the config)**", copy.deepcopy(errors)),
        ("all on, log carries the datasheet sigmas only", {**copy.deepcopy(errors), "logged_sigmas": "datasheet"}),
    ]
    rows += [(f"all on, every magnitude x{k:g} (FITTED scale, not plausible)", _scaled(errors, k)) for k in scales]
    return rows


CALIBRATED_LABEL = "all on, solver also estimates a prism constant + inclinometer offset"


@dataclass(frozen=True)
class SeedJob:
    """One seed of one setting, handed to a worker validated (no YAML is read there)."""

    config: MappingExperimentConfig
    scene: SceneConfig
    terrain: TerrainConfig
    calibrate: bool
    seed: int
    budget: bool = False  # solve with the log's error budget (corrections, consider covariance, its test)
    turn_record: bool = True  # False: the crew's record of its prism turns is taken out of the log


def seed_trial(job: SeedJob) -> dict | None:
    """The last stop's error and marginal for one seed (None: the dance cannot be measured)."""
    raycaster = SceneRaycaster.shared(job.scene, job.terrain)
    try:
        campaign, solution = position_campaign(job.config, raycaster, job.seed)
    except SimulationError:  # e.g. no child stop keeps every measured range above 4 m
        return None
    if job.calibrate:
        solution = solve_with_calibration(campaign.log)
    last = campaign.parent_stops[-1]
    record = {"distance_m": campaign.distance_traveled_m}
    if job.budget:
        log = campaign.log if job.turn_record else replace(campaign.log, shot_prism_turned=None)
        qc, budget = solve_with_budget(log, job.config.method)
        solution = qc.solution
        record["passed"] = bool(qc.adjustment.global_test.passed)
        record["consider_m2"] = (budget.consider[last] if budget else solution.covariance(last))[0:3, 0:3]
    record["error_m"] = solution.position(last) - campaign.T_world_station[last].translation()
    record["covariance_m2"] = record.get("consider_m2", solution.covariance(last)[0:3, 0:3])
    if hasattr(solution, "calibration_covariance"):
        record["calibration_sigma"] = np.sqrt(np.diag(solution.calibration_covariance))
    return record


def cell_stats(records: list[dict | None]) -> dict:
    """Final-error statistics over seeds: RMS / median %, NEES, actual / reported."""
    done = [r for r in records if r is not None]
    impossible = len(records) - len(done)
    if not done:
        return {"n_seeds": len(records), "n_impossible": impossible}
    e = np.array([r["error_m"] for r in done])
    C = np.array([r["covariance_m2"] for r in done])
    distance = done[-1]["distance_m"]
    p = 100.0 * np.linalg.norm(e, axis=1) / distance
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[:, :, None])[:, :, 0])
    err2, sig2 = np.sum(e**2, axis=1), np.trace(C, axis1=1, axis2=2)
    cal_sigma = [r["calibration_sigma"] for r in done if "calibration_sigma" in r]
    budget = {}
    if "passed" in done[0]:
        budget = {
            "inside_3sigma_percent": float(100 * np.mean(nees <= INSIDE_3SIGMA_CHI2_3)),
            "global_test_passed_percent": float(100 * np.mean([r["passed"] for r in done])),
        }
    return {
        "rms_percent": float(np.sqrt(np.mean(p**2))),
        "median_percent": float(np.median(p)),
        "rms_xy_percent": float(100 * np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))) / distance),
        "rms_z_percent": float(100 * np.sqrt(np.mean(e[:, 2] ** 2)) / distance),
        "nees_mean": float(np.mean(nees)),
        "actual_over_reported": float(np.sqrt(np.mean(err2) / np.mean(sig2))),
        "distance_m": distance,
        "n_seeds": len(records),
        "n_impossible": impossible,
        **_calibration_sigmas(cal_sigma),
        **budget,
    }


def _calibration_sigmas(cal_sigma: list) -> dict:
    if not cal_sigma:
        return {}
    mean = np.mean(cal_sigma, axis=0)
    return {
        "sigma_prism_constant_mm": float(mean[0] * 1e3),
        "sigma_tilt_offset_arcsec": float(np.hypot(*mean[1:]) / ARCSEC_TO_RAD),
    }


def seed_jobs(
    name: str,
    experiments_dir: Path,
    errors: dict,
    seeds: list[int],
    calibrate: bool = False,
    budget: bool = False,
    turn_record: bool = True,
) -> list[SeedJob]:
    """The validated jobs of one setting; ``calibrate``: the solution also estimates the calibration states."""
    path = experiments_dir / f"{name}.yaml"
    data = read_yaml(path)
    data.setdefault("scenario", {})["errors"] = errors  # replace, do not merge
    config, scene, terrain = load_mapping_experiment(data, path)
    return [SeedJob(config, scene, terrain, calibrate, seed, budget, turn_record) for seed in seeds]


def config_errors(name: str, experiments_dir: Path) -> dict:
    path = experiments_dir / f"{name}.yaml"
    config, _, _ = load_mapping_experiment(read_yaml(path), path)
    return config.scenario.errors.model_dump()


def paper_percent(name: str, experiments_dir: Path) -> float | None:
    path = experiments_dir / f"{name}.yaml"
    paper = read_yaml(path).get("paper") or {}
    return paper.get("final_error_percent")


def run_study(
    experiments_dir: Path,
    names: tuple[str, ...],
    seeds: list[int],
    progress: Callable[[str], None] | None = None,
    calibrate: bool = True,
    executor: str = "local",
    workers: int = 2,
) -> dict:
    """{experiment: {label: stats}} for every setting of :func:`settings`, seeds on the studies' executor."""
    results: dict = {}
    for name in names:
        results[name] = {}
        errors_on = config_errors(name, experiments_dir)
        cells = [(label, errors, False) for label, errors in settings(errors_on)]
        if calibrate:
            cells.append((CALIBRATED_LABEL, errors_on, True))
        for label, errors, calibrated in cells:
            jobs = seed_jobs(name, experiments_dir, errors, seeds, calibrated)
            stats = cell_stats(run_trials(seed_trial, jobs, executor, workers))
            results[name][label] = stats
            if progress:
                progress(f"{name:18s} {label:80s} {_cell(stats)}")
    return results


def _cell(stats: dict) -> str:
    if "rms_percent" not in stats:
        return f"impossible ({stats['n_impossible']} seeds)"
    cell = (
        f"{stats['rms_percent']:.3f} ({stats['median_percent']:.3f}; {stats['nees_mean']:.1f}; "
        f"{stats['actual_over_reported']:.1f}x)"
    )
    return cell + (f" [{stats['n_impossible']} seeds impossible]" if stats["n_impossible"] else "")


def _calibration_note(results: dict, names: list[str]) -> str:
    parts = []
    for n in names:
        stats = results[n][CALIBRATED_LABEL]
        parts.append(
            f"{n} prism constant {stats.get('sigma_prism_constant_mm', float('nan')):.1f} mm, "
            f'inclinometer offset {stats.get("sigma_tilt_offset_arcsec", float("nan")):.0f}"'
        )
    return (
        'Calibration states, mean marginal sigma over the seeds (prior 50 mm and 292" = unobservable): '
        + "; ".join(parts)
        + "."
    )


def markdown_table(results: dict, papers: dict[str, float | None], seeds: int, runtime_s: float) -> str:
    names = list(results)
    labels = list(next(iter(results.values())))
    lines = [
        "# Error sources: final error (% of distance travelled)",
        "",
        (
            f"Positioning only (simulate with line of sight + batch solve, no scans), seeds 0..{seeds - 1}. Each cell: "
            "RMS % over the seeds (median %; position NEES, 3 = consistent; actual / reported error). The logged shot "
            "sigmas are the datasheet's plus the random sources' 1-sigma (pointing, tilt noise) unless the row says "
            "otherwise; systematic sources are never in them. Written by `python -m cpsgraph.studies.error_sources`."
        ),
        "",
        "| setting | " + " | ".join(names) + " |",
        "|" + "---|" * (len(names) + 1),
    ]
    for label in labels:
        lines.append(f"| {label} | " + " | ".join(_cell(results[n][label]) for n in names) + " |")
    lines.append("| **paper** | " + " | ".join(f"{papers[n]:g}" if papers.get(n) else "—" for n in names) + " |")
    alone = [lab for lab in labels if lab.endswith("alone")]
    lines.append(
        "| dominant single source | "
        + " | ".join(max(alone, key=lambda lab: results[n][lab].get("rms_percent", 0.0)) for n in names)
        + " |"
    )
    if all(CALIBRATED_LABEL in results[n] for n in names):
        lines += ["", _calibration_note(results, names)]
    lines += [
        "",
        "Height vs plan (all sources on): "
        + ", ".join(
            f"{n} xy {results[n]['**all sources on (the config)**']['rms_xy_percent']:.3f} % / z "
            f"{results[n]['**all sources on (the config)**']['rms_z_percent']:.3f} %"
            for n in names
        ),
        "",
        f"({runtime_s:.0f} s)",
    ]
    return "\n".join(lines) + "\n"


def run_budget_study(
    experiments_dir: Path,
    names: tuple[str, ...],
    seeds: list[int],
    executor: str = "local",
    workers: int = 2,
    errors: dict[str, dict] | None = None,
    turn_record: bool = True,
) -> dict:
    """{experiment: stats} of every source on, solved with the log's error budget (``errors``: per
    experiment, other error sources than the config's: a hand-broken budget is a source the log omits;
    ``turn_record`` False: the crew's record of its prism turns taken out of the log)."""
    out = {}
    for name in names:
        e = (errors or {}).get(name) or config_errors(name, experiments_dir)
        jobs = seed_jobs(name, experiments_dir, e, seeds, budget=True, turn_record=turn_record)
        out[name] = cell_stats(run_trials(seed_trial, jobs, executor, workers))
    return out


RECORD_LABEL = "**all on, the crew's prism turns recorded (shots.csv prism_turned)**"
NO_RECORD_LABEL = "all on, turns not recorded (guessed from the data near the 60° limit)"


def budget_rows(
    experiments_dir: Path,
    names: tuple[str, ...],
    seeds: list[int],
    executor: str = "local",
    workers: int = 2,
    sources: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict]:
    """{row label: {experiment: stats}}: every source on with and without the turn record, and with
    ``sources`` each source alone (the config's value, its budget in the log)."""
    cells: list[tuple[str, dict[str, dict] | None, bool]] = [(RECORD_LABEL, None, True), (NO_RECORD_LABEL, None, False)]
    if sources:
        per_name = {n: settings(config_errors(n, experiments_dir), scales=()) for n in names}
        for k, (label, _) in enumerate(per_name[names[0]]):
            if label.endswith("alone"):
                cells.append((label, {n: per_name[n][k][1] for n in names}, True))
    rows = {}
    for label, errors, record in cells:
        rows[label] = run_budget_study(experiments_dir, names, seeds, executor, workers, errors, record)
        if progress:
            progress(
                f"{label}: "
                + ", ".join(f"{n} {st.get('nees_mean', float('nan')):.2f}" for n, st in rows[label].items())
            )
    return rows


def _budget_cells(st: dict) -> str:
    if "rms_percent" not in st:
        return "impossible | | | | "
    return (
        f"{st['rms_percent']:.3f} ({st['median_percent']:.3f}) | {st['nees_mean']:.2f} | "
        f"{st['actual_over_reported']:.2f}x | {st['inside_3sigma_percent']:.0f} % | "
        f"{st['global_test_passed_percent']:.0f} %"
    )


def budget_markdown(rows: dict[str, dict], seeds: int, runtime_s: float, command: str) -> str:
    lo, hi = NEES_BAND_40
    lines = [
        "",
        f"## With the error budget ({BUDGET_LABEL})",
        "",
        f"Seeds 0..{seeds - 1}; the log carries the simulator's budget (its sigmas, never the drawn values) and "
        "the crew's record of when it turned a prism (what it did, never an error). NEES with the consider "
        "covariance; inside 3σ: eᵀC⁻¹e ≤ 14.16 (χ²(3), 99.73 %); global test under the budget at α = 0.05. "
        f"Targets: inside ≥ 95 %, NEES mean {lo}–{hi}, test passed ≥ 90 %. Written by `{command}`.",
        "",
        "| setting | experiment | RMS % (median %) | NEES mean (consider) | actual / reported | inside 3σ "
        "| global test passed |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, results in rows.items():
        for name, st in results.items():
            lines.append(f"| {label} | {name} | {_budget_cells(st)} |")
    lines += ["", f"({runtime_s:.0f} s)"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = seed_study_parser(__doc__, 40, Path("experiments/error_sources.md"))
    parser.add_argument("--experiments", nargs="*", default=list(EXPERIMENTS))
    parser.add_argument("--executor", choices=["local", "ray"], default="local")
    parser.add_argument(
        "--budget-only", action="store_true", help="only the error-budget section, appended to --out's table"
    )
    parser.add_argument(
        "--budget-sources", action="store_true", help="with --budget-only: also each source alone, budget in the log"
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    seeds = list(range(args.seeds))
    if args.budget_only:
        rows = budget_rows(
            args.experiments_dir,
            tuple(args.experiments),
            seeds,
            args.executor,
            args.workers,
            args.budget_sources,
            progress=lambda line: print(line, flush=True),
        )
        command = (
            "python -m cpsgraph.studies.error_sources --budget-only"
            + (" --budget-sources" if args.budget_sources else "")
            + f" --seeds {args.seeds}"
        )
        text = budget_markdown(rows, args.seeds, time.perf_counter() - start, command)
        print(text, flush=True)
        table = Path(args.out).read_text(encoding="utf-8").split("\n## With the error budget")[0].rstrip("\n") + "\n"
        atomic_write_text(Path(args.out), table + text)
        return 0
    results = run_study(
        args.experiments_dir,
        tuple(args.experiments),
        seeds,
        progress=lambda line: print(line, flush=True),
        executor=args.executor,
        workers=args.workers,
    )
    papers = {n: paper_percent(n, args.experiments_dir) for n in args.experiments}
    write_study(args, markdown_table(results, papers, args.seeds, time.perf_counter() - start), results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
