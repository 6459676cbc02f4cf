"""Which reflector a back-projection landmark needs: a fixed corner cube or a 360-degree prism.

    python -m cpsgraph.studies.landmark_reflectors [--seeds 20] [--out experiments/landmark_reflectors.md]

For each dense comparison setting (``experiments/compare_<indoor|outdoor|long>_dense.yaml``) and each
seed, the campaign is simulated (line of sight, the experiment's error sources) with its landmarks
carrying one reflector kind at a time, and solved twice with the pipeline's solve (batch, quality
control): with the landmark shots (back-projection) and without them (CPS alone, the same campaign).
Positioning only: no scans.  The reflector kinds:

* ``corner_cube``: one fixed corner cube per landmark, aimed at the bisector of the stops that can
  shoot it, no return beyond 60 deg off its axis (``scenario.errors.prism``);
* ``prism_360`` at the maker's centring accuracy: Leica GRZ122 2.0 mm and GRZ4 5.0 mm;
* ``prism_360`` with no deviation (an ideal target; eccentricity and constant errors still drawn).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpsgraph.pipeline import MapOptions, solve_log
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.simulate import simulate
from cpsgraph.sim.terrain import TerrainConfig
from cpsgraph.studies.compare import load_compare
from cpsgraph.studies.executor import run_trials
from cpsgraph.studies.seed_study import seed_study_parser, write_study

SETTINGS = ("compare_indoor_dense", "compare_outdoor_dense", "compare_long_dense")
# (label, reflector, centring_m)
VARIANTS: tuple[tuple[str, str, float], ...] = (
    ("corner cube, aimed at the bisector of its viewers, 60 deg acceptance", "corner_cube", 0.0),
    ("360-degree prism, 2.0 mm centring (Leica GRZ122)", "prism_360", 0.002),
    ("360-degree prism, 5.0 mm centring (Leica GRZ4)", "prism_360", 0.005),
    ("360-degree prism without deviation (ideal target)", "prism_360", 0.0),
)


@dataclass(frozen=True)
class ReflectorJob:
    scenario: ScenarioConfig
    scene: SceneConfig
    terrain: TerrainConfig
    seed: int


def with_reflector(scenario: ScenarioConfig, reflector: str, centring_m: float) -> ScenarioConfig:
    """The scenario with every landmark carrying ``reflector`` (and the ring's centring deviation)."""
    data = scenario.model_dump()
    for landmark in data["landmarks"]:
        landmark["reflector"] = reflector
    data["errors"]["prism_360"]["centring_m"] = centring_m
    return ScenarioConfig.model_validate(data)


def reflector_trial(job: ReflectorJob) -> dict:
    """Final-stop error with and without the landmark shots, and how many landmark shots were taken."""
    raycaster = SceneRaycaster.shared(job.scene, job.terrain)
    campaign = simulate(job.scenario, line_of_sight=raycaster.line_of_sight, seed=job.seed)
    last = campaign.parent_stops[-1]
    truth = campaign.T_world_station[last].translation()
    record: dict = {"distance_m": campaign.distance_traveled_m}
    for key, landmarks in (("bp", True), ("cps", False)):
        options = MapOptions(method="batch", landmarks=landmarks)
        solution, _, _ = solve_log(campaign.log, campaign.landmark_names, options)
        record[f"{key}_error_m"] = float(np.linalg.norm(solution.position(last) - truth))
    record["landmark_shots"] = sum(t in campaign.landmark_names for t in campaign.log.shot_target)
    record["landmark_no_return"] = int(campaign.diagnostics.get("landmark_no_return", 0))
    return record


def cell(records: list[dict]) -> dict:
    distance = records[0]["distance_m"]
    bp = 100 * np.array([r["bp_error_m"] for r in records]) / distance
    cps = 100 * np.array([r["cps_error_m"] for r in records]) / distance
    return {
        "bp_rms_percent": float(np.sqrt(np.mean(bp**2))),
        "bp_median_percent": float(np.median(bp)),
        "cps_rms_percent": float(np.sqrt(np.mean(cps**2))),
        "bp_better_share": float(np.mean(bp < cps)),
        "landmark_shots_mean": float(np.mean([r["landmark_shots"] for r in records])),
        "no_return_mean": float(np.mean([r["landmark_no_return"] for r in records])),
        "n_seeds": len(records),
    }


def run_study(experiments_dir: Path, settings: tuple[str, ...], seeds: int, workers: int = 2, progress=None) -> dict:
    results: dict = {}
    for name in settings:
        loaded = load_compare(experiments_dir / f"{name}.yaml")
        results[name] = {}
        for label, reflector, centring in VARIANTS:
            scenario = with_reflector(loaded.mapping.scenario, reflector, centring)
            jobs = [ReflectorJob(scenario, loaded.scene, loaded.terrain, s) for s in range(seeds)]
            results[name][label] = cell(run_trials(reflector_trial, jobs, "local", workers))
            if progress:
                progress(f"{name:22s} {label:72s} {results[name][label]}")
    return results


def markdown_table(results: dict, seeds: int, runtime_s: float) -> str:
    names = list(results)
    head = "| landmark reflector | " + " | ".join(n.removeprefix("compare_") for n in names) + " |"
    lines = [
        "# Back-projection: which reflector a landmark needs",
        "",
        f"`python experiments/run_landmark_reflectors.py --seeds {seeds}` (positioning only, seeds 0-{seeds - 1}, "
        f"{runtime_s:.0f} s). Each cell: back-projection's final error, RMS % of the distance (median %); "
        "CPS alone on the same campaigns (RMS %); share of seeds where back-projection beats CPS; landmark "
        "shots per campaign (stops that saw a corner cube too far off its axis).",
        "",
        head,
        "|---|" + "---|" * len(names),
    ]
    for label, *_ in VARIANTS:
        cells = []
        for n in names:
            c = results[n][label]
            cells.append(
                f"{c['bp_rms_percent']:.4f} ({c['bp_median_percent']:.4f}); CPS {c['cps_rms_percent']:.3f}; "
                f"{100 * c['bp_better_share']:.0f} %; {c['landmark_shots_mean']:.0f} shots"
                + (f" ({c['no_return_mean']:.0f} no return)" if c["no_return_mean"] else "")
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = seed_study_parser(__doc__, 20, Path("experiments/landmark_reflectors.md"))
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS))
    args = parser.parse_args(argv)
    start = time.perf_counter()
    results = run_study(
        args.experiments_dir, tuple(args.settings), args.seeds, args.workers, lambda line: print(line, flush=True)
    )
    write_study(args, markdown_table(results, args.seeds, time.perf_counter() - start), results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
