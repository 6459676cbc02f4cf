"""``cpsgraph compare``: CPS vs CPS+ICP vs ICP alone vs dead reckoning on the same campaigns and seeds.

Each trial simulates one campaign (with the stable landmarks of the config) and the scans at its
scan stops, then every method estimates the scan poses from the same data:

* ``dead_reckoning`` - wheel odometry with slip, tilt from the attitude sensor (baselines.py);
* ``icp_only``       - a pose chain of consecutive scan-to-scan registrations, priors from odometry;
* ``icp_kiss``       - (extra) the KISS-ICP pipeline (local voxel map) with the odometry motion prior;
* ``cps``            - the CPS graph without the landmark shots;
* ``cps_bp``         - with them (back-projection);
* ``cps_icp`` / ``cps_bp_icp`` - plus one calibrated, robust ICP relative-pose factor per accepted
  registration of consecutive scans, initialised from the CPS poses.

The CPS methods run the stages of ``cpsgraph map`` on the campaign in memory (solve with quality
control, ``--refine icp``'s refinement, map accuracy): see :mod:`cpsgraph.studies.compare_methods`.
Scans carry the scenario's scanner effects (``scenario.errors.scanner``), the ICP calibration's too.

Metrics per method and trial: ``final_error_percent`` (last scan stop, of the distance travelled),
``ate_rmse_m`` (scan stops), ``map_accuracy_rms_m`` (raw scan points placed with the method's poses,
against the scene mesh: the pipeline's ``MapAccuracy`` on ``map_accuracy_points`` points, the same
for every method), ``runtime_s`` (the method's own computing).  Trials run on the studies' executor.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gtsam
import numpy as np
from pydantic import Field

from cpsgraph.config import StrictModel, read_yaml, validate_config
from cpsgraph.errors import ConfigError, MappingError
from cpsgraph.io.atomic import atomic_output_dir, atomic_write_json, atomic_write_text, prepare_output
from cpsgraph.progress import progress_bar
from cpsgraph.registration.icp import IcpConfig
from cpsgraph.registration.noise_model import IcpNoiseCalibration, calibrate_from_trials
from cpsgraph.sim.icp_trials import calibrate_icp_noise, icp_trials_for_pairs
from cpsgraph.sim.scenario import LandmarkConfig, LandmarkRuleConfig
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.simulate import simulate
from cpsgraph.sim.terrain import TerrainConfig
from cpsgraph.studies.compare_methods import METHOD_REGISTRY, TrialJob, run_trial
from cpsgraph.studies.config import command_inputs, resolve_config_path
from cpsgraph.studies.executor import run_trials
from cpsgraph.studies.mapping_run import MappingExperimentConfig, deep_update, load_mapping_experiment

logger = logging.getLogger(__name__)

METHODS = ("dead_reckoning", "icp_only", "cps", "cps_bp", "cps_icp", "cps_bp_icp")
EXTRA_METHODS = ("icp_kiss",)
assert set(METHOD_REGISTRY) == {*METHODS, *EXTRA_METHODS}
METRICS = ("final_error_percent", "ate_rmse_m", "map_accuracy_rms_m", "runtime_s")
# A trial is a whole mapping run per method: the comparisons of experiments/README.md take 1.5-12 s per
# trial on 2 workers (20 trials in 32-239 s), so 10 000 trials are 4-33 hours; beyond that a typo, not a study.
MAX_TRIALS = 10_000
# A worker is a process holding the scene's raycaster and a trial's scans (hundreds of MB); no machine
# this runs on has more cores than this, and a process per trial beyond the cores only costs memory.
MAX_WORKERS = 256


class CompareConfig(StrictModel):
    kind: Literal["compare"] = "compare"
    name: str
    description: str = ""
    experiment: str = Field(description="a kind: mapping experiment config, relative to this file's folder")
    overrides: dict[str, Any] = Field(default_factory=dict, description="deep-merged into the experiment config")
    landmarks: list[LandmarkConfig] = Field(default_factory=list)
    landmark_rule: LandmarkRuleConfig = Field(default_factory=LandmarkRuleConfig)
    icp: IcpConfig = Field(default_factory=IcpConfig)
    calibration_train_pairs: int = Field(30, ge=4)
    calibration_test_pairs: int = Field(20, ge=4)
    calibration_pairs: Literal["route", "scene"] = Field(
        "route",
        description="route: consecutive scan stops of noise-free campaigns, jittered (the pairs the "
        "methods will meet); scene: random pairs anywhere in the scene (icp_calibration.sample_pose_pairs)",
    )
    trials: int = Field(20, ge=1, le=MAX_TRIALS)
    workers: int = Field(2, ge=1, le=MAX_WORKERS)
    seed: int = 1000
    map_accuracy_points: int | None = Field(
        30000,
        ge=100,
        description="raw map points measured for accuracy (the same sample for every method of a "
        "trial); null: every point, as `cpsgraph map`",
    )
    methods: list[str] = Field(default_factory=lambda: [*METHODS, *EXTRA_METHODS])


@dataclass(frozen=True)
class LoadedCompare:
    """A comparison config and its mapping experiment (overrides and landmarks merged), validated once."""

    config: CompareConfig
    mapping: MappingExperimentConfig
    scene: SceneConfig
    terrain: TerrainConfig


def load_compare(config_path: Path, trials: int | None = None, data: dict | None = None) -> LoadedCompare:
    """Validate a ``kind: compare`` config (``data``: its already-read YAML) and the experiment it names
    (relative to the config's folder), before any work."""
    source = read_yaml(config_path) if data is None else data
    config = validate_config(source, CompareConfig, str(config_path))
    unknown = [m for m in config.methods if m not in (*METHODS, *EXTRA_METHODS)]
    if unknown:
        raise ConfigError(f"{config_path}: methods: unknown method(s) {', '.join(unknown)}")
    if trials is not None:
        if not 1 <= trials <= MAX_TRIALS:
            raise ConfigError(f"--trials must be between 1 and {MAX_TRIALS} (a trial takes seconds), not {trials}")
        config = config.model_copy(update={"trials": trials})
    experiment_path = resolve_config_path(config.experiment, config_path, "experiment")
    experiment = deep_update(read_yaml(experiment_path), config.overrides)
    scenario = experiment.setdefault("scenario", {})
    scenario["landmarks"] = [lm.model_dump() for lm in config.landmarks]
    scenario["landmark_rule"] = config.landmark_rule.model_dump()
    return LoadedCompare(config, *load_mapping_experiment(experiment, experiment_path))


# ----------------------------------------------------------------------------- the whole comparison


def route_pose_pairs(
    mapping_config, raycaster: SceneRaycaster, n: int, rng: np.random.Generator
) -> list[tuple[gtsam.Pose3, gtsam.Pose3]]:
    """True poses of consecutive scan stops along the route, jittered (0.5 m, 0.1 rad) so that
    calibration pairs are held out from, but distributed like, the pairs the methods register."""
    campaign = simulate(
        mapping_config.scenario.model_copy(update={"noise": False}), line_of_sight=raycaster.line_of_sight
    )
    stops = [campaign.T_world_station[s] for s in campaign.scan_stations]
    if len(stops) < 2:
        raise ConfigError("ICP calibration needs at least two scan stops")
    pairs = []
    for _ in range(n):
        k = int(rng.integers(len(stops) - 1))
        jittered = []
        for T in (stops[k], stops[k + 1]):
            xi = np.concatenate([[0.0, 0.0], [rng.normal(0.0, 0.1)], rng.normal(0.0, 0.5, 2), [0.0]])
            jittered.append(T.retract(xi))
        pairs.append((jittered[0], jittered[1]))
    return pairs


def calibrate_on_route(
    mapping_config, scene, terrain, config: CompareConfig, rng: np.random.Generator
) -> IcpNoiseCalibration:
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    trials = icp_trials_for_pairs(
        route_pose_pairs(
            mapping_config, raycaster, config.calibration_train_pairs + config.calibration_test_pairs, rng
        ),
        raycaster,
        mapping_config.scanner,
        config.icp,
        rng,
        effects=mapping_config.scenario.errors.scanner,
    )
    return calibrate_from_trials(trials[: config.calibration_train_pairs], trials[config.calibration_train_pairs :])


def _mean_std(values: list[float | None]) -> dict[str, float | None]:
    """Mean and standard deviation over the trials where the metric is defined (``None``: undefined)."""
    defined = [v for v in values if v is not None]
    if not defined:
        return {"mean": None, "std": None}
    return {"mean": float(np.mean(defined)), "std": float(np.std(defined))}


def format_stat(stat: dict[str, float | None], mean_format: str = ".4g", std_format: str = ".2g") -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:{mean_format}} ± {stat['std']:{std_format}}"


def summarise(trials: list[dict], methods: list[str]) -> dict:
    summary: dict[str, Any] = {}
    for method in methods:
        rows = [t["methods"][method] for t in trials if method in t["methods"]]
        if not rows:
            continue
        summary[method] = {m: _mean_std([r[m] for r in rows]) for m in METRICS}
        counts = [t["icp_counts"][method] for t in trials if method in t.get("icp_counts", {})]
        if counts:
            summary[method]["icp"] = {k: int(sum(c[k] for c in counts)) for k in counts[0]}
    return summary


def comparison_markdown(name: str, summary: dict, n_trials: int, meta: dict) -> str:
    lines = [
        f"### {name} ({n_trials} trials, {meta['n_scans']} scans, {meta['distance_traveled_m']:.1f} m)",
        "",
        "| method | final error % | ATE RMSE (m) | map RMS (m) | runtime (s) | ICP accepted / rejected / not "
        "converged |",
        "|---|---|---|---|---|---|",
    ]
    for method, row in summary.items():
        icp = row.get("icp")
        icp_text = f"{icp['accepted']} / {icp['rejected']} / {icp['not_converged']}" if icp else ""
        cells = [format_stat(row[m]) for m in METRICS]
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {icp_text} |")
    return "\n".join(lines) + "\n"


def _plots(trials: list[dict], summary: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    methods = list(summary)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, metric in zip(axes, ("final_error_percent", "ate_rmse_m", "map_accuracy_rms_m"), strict=True):
        means = [summary[m][metric]["mean"] for m in methods]
        stds = [summary[m][metric]["std"] for m in methods]
        ax.bar(range(len(methods)), means, yerr=stds, color=[f"C{i}" for i in range(len(methods))], capsize=3)
        ax.set_xticks(range(len(methods)), methods, rotation=40, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(metric)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(out / "comparison.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, method in enumerate(methods):
        errors = np.array([t["methods"][method]["errors_m"] for t in trials if method in t["methods"]])
        stops, mean_m = growth_points(errors.mean(axis=0))
        ax.plot(stops, mean_m, "o-", ms=3, color=f"C{i}", label=method)
    ax.set_yscale("log")  # stop 0 (the control: zero error, 1e-24 on a log axis) is not drawn
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("scan stop (stop 0, the control, has no error)")
    ax.set_ylabel("mean position error (m)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "error_growth_by_method.png", dpi=110)
    plt.close(fig)


def growth_points(mean_error_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(scan stop index, mean error) for a log axis: stops with a positive error only.  Stop 0 is where
    the control fixes the world frame: its error is 0 (or 1e-24 of rounding), which pulled the axis
    down 20 decades and flattened every curve."""
    mean_error_m = np.asarray(mean_error_m, dtype=np.float64)
    stops = np.arange(len(mean_error_m))
    shown = (stops > 0) & (mean_error_m > 0)
    return stops[shown], mean_error_m[shown]


KISS_REJECTED_KEY = "icp_kiss_rejected_scans"


class _KissRejections(logging.Filter):
    """Counts (and hides) KISS-ICP's one warning per rejected scan (14 lines for 3 trials); the
    comparison says it once, with the total (:func:`run_trial_quietly`)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage().startswith("KISS-ICP scan"):
            self.count += 1
            return False
        return True


def run_trial_quietly(job: TrialJob) -> dict:
    """:func:`run_trial` with KISS-ICP's per-scan rejections counted into ``icp_kiss_rejected_scans``
    instead of logged (in the worker process that runs it: a filter in the parent does not reach a
    spawned worker, a count in the result does)."""
    icp_logger = logging.getLogger("cpsgraph.registration.icp")
    counter = _KissRejections()
    icp_logger.addFilter(counter)
    try:
        result = run_trial(job)
    finally:
        icp_logger.removeFilter(counter)
    return {**result, KISS_REJECTED_KEY: counter.count}


def kiss_rejection_line(results: list[dict]) -> str | None:
    """One warning for all KISS-ICP rejections of a comparison, or None when there were none."""
    counts = [int(t.get(KISS_REJECTED_KEY, 0)) for t in results]
    if not sum(counts):
        return None
    return (
        f"KISS-ICP rejected {sum(counts)} scan registration(s) in {sum(c > 0 for c in counts)} of "
        f"{len(counts)} trial(s), keeping the odometry prior for them (trials.json: {KISS_REJECTED_KEY})"
    )


def calibrate(loaded: LoadedCompare, rng: np.random.Generator) -> tuple[IcpNoiseCalibration | None, str]:
    """The ICP noise calibration, or ``None`` and the reason: ICP that cannot be calibrated here (e.g. no
    pair registers at this spacing) gets no factor in the graph, and cps_icp then equals cps."""
    config, mapping = loaded.config, loaded.mapping
    try:
        if config.calibration_pairs == "scene":
            pairs = (config.calibration_train_pairs, config.calibration_test_pairs)
            effects = mapping.scenario.errors.scanner
            calibration = calibrate_icp_noise(
                loaded.scene, loaded.terrain, mapping.scanner, config.icp, *pairs, rng, effects=effects
            )
            return calibration, ""
        return calibrate_on_route(mapping, loaded.scene, loaded.terrain, config, rng), ""
    except MappingError as exc:
        logger.warning("ICP calibration failed, no ICP factors will be used: %s", exc)
        return None, str(exc)


def _calibration_meta(calibration: IcpNoiseCalibration | None, failure: str) -> dict:
    if calibration is None:
        return {"mode": "unavailable", "reason": failure}
    return {
        "mode": calibration.mode,
        "inflation": calibration.inflation,
        "test_nees_mean": calibration.test_nees_mean,
        "test_nees_chi2_p95_fraction": calibration.test_nees_chi2_p95_fraction,
        "raw_test_nees_mean": calibration.raw_test_nees_mean,
        "n_rejected": calibration.n_rejected,
    }


def _meta(config: CompareConfig, results: list[dict], summary: dict, timings_s: dict[str, float]) -> dict:
    trial_s = sum(t["trial_runtime_s"] for t in results)
    # the same points at the true poses: the scanner's own floor, one figure per trial (any method's)
    floors = [next(iter(t["methods"].values()))["map_accuracy_true_poses_rms_m"] for t in results if t["methods"]]
    return {
        "name": config.name,
        "trials": config.trials,
        "workers": config.workers,
        **timings_s,
        "n_scans": results[0]["n_scans"],
        "distance_traveled_m": results[0]["distance_traveled_m"],
        "map_accuracy_true_poses_rms_m": float(np.mean(floors)) if floors else None,
        "cpu_time_trials_s": float(trial_s),
        "icp_share_of_trial_time": float(sum(t["icp_runtime_s"] for t in results) / max(trial_s, 1e-12)),
        "landmarks_seen_once": sorted({n for t in results for n in t["landmarks_seen_once"]}),
        "icp_not_converged": {m: row["icp"]["not_converged"] for m, row in summary.items() if "icp" in row},
        "icp_rejected": {m: row["icp"]["rejected"] for m, row in summary.items() if "icp" in row},
    }


def run_compare(
    config_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    trials: int | None = None,
    progress: bool | None = None,
    executor: str = "local",
    overwrite: bool = False,
    data: dict | None = None,
) -> dict:
    """Run every method on the same campaigns and seeds; write comparison.json / .md / plots.

    ``executor``: ``local`` (process pool of ``workers``) or ``ray`` (cpsgraph.studies.executor).
    ``out_dir`` is refused before any work if it exists and is not empty, unless ``overwrite``.
    ``data``: the config's YAML if already read (``cpsgraph run`` of a compare config).
    """
    config_path = Path(config_path)
    inputs = command_inputs(config_path)  # the experiment, its scene and mesh too
    prepare_output(out_dir, overwrite, inputs=inputs)
    loaded = load_compare(config_path, trials, data)
    config = loaded.config
    start = time.perf_counter()
    calibration, failure = calibrate(loaded, np.random.default_rng(config.seed))
    calibration_s = time.perf_counter() - start
    jobs = [
        TrialJob(
            loaded.mapping,
            loaded.scene,
            loaded.terrain,
            config.seed + k,
            config.icp,
            calibration,
            tuple(config.methods),
            config.map_accuracy_points,
        )
        for k in range(config.trials)
    ]
    with progress_bar(progress) as bar:
        task = bar.add_task(f"compare {config.name}", total=len(jobs))
        results = run_trials(run_trial_quietly, jobs, executor, config.workers, on_result=lambda _: bar.advance(task))
    kiss_line = kiss_rejection_line(results)
    if kiss_line is not None:
        logger.warning("%s", kiss_line)
    summary = summarise(results, config.methods)
    timings = {"wall_time_s": time.perf_counter() - start, "calibration_s": calibration_s}
    meta = _meta(config, results, summary, timings)
    meta["icp_calibration"] = _calibration_meta(calibration, failure)
    comparison = {**summary, "_meta": meta}
    with atomic_output_dir(out_dir, overwrite=overwrite, inputs=inputs) as scratch:
        atomic_write_json(scratch / "comparison.json", comparison)
        atomic_write_json(scratch / "trials.json", results, indent=None)
        atomic_write_text(scratch / "comparison.md", comparison_markdown(config.name, summary, config.trials, meta))
        _plots(results, summary, scratch)
    return comparison
