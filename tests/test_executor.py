"""The studies' executor: seeded trials give the same results in this process, on a process pool and on Ray."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from cpsgraph.errors import ConfigError
from cpsgraph.studies.compare import METRICS, run_compare
from cpsgraph.studies.executor import run_trials

REPO = Path(__file__).resolve().parents[1]


def seeded_trial(seed: int) -> list[float]:
    """A top-level (picklable) trial that seeds its own stream."""
    return np.random.default_rng(seed).normal(size=3).tolist()


def test_local_pool_equals_serial_in_order():
    jobs = list(range(7))
    serial = run_trials(seeded_trial, jobs, "local", workers=1)
    pooled = run_trials(seeded_trial, jobs, "local", workers=2)
    assert pooled == serial
    assert serial[3] == np.random.default_rng(3).normal(size=3).tolist()


def test_unknown_executor_is_refused():
    with pytest.raises(ConfigError, match="--executor"):
        run_trials(seeded_trial, [1], "dask")


def _small_compare(tmp_path: Path) -> Path:
    data = yaml.safe_load((REPO / "tests" / "data" / "compare_small.yaml").read_text())
    data["experiment"] = str(REPO / "experiments" / "indoor_hall.yaml")
    data.update(
        methods=["dead_reckoning", "cps", "cps_bp"], calibration_train_pairs=4, calibration_test_pairs=4, trials=2
    )
    path = tmp_path / "compare.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _table(comparison: dict) -> dict:
    """The comparison table without the computing times (those differ from run to run)."""
    return {
        m: {k: v for k, v in row.items() if k != "runtime_s"} for m, row in comparison.items() if not m.startswith("_")
    }


def test_local_and_ray_give_identical_comparison_tables(tmp_path, private_ray):  # noqa: ANN001
    config = _small_compare(tmp_path)
    local = run_compare(config, tmp_path / "local", executor="local", progress=False)
    on_ray = run_compare(config, tmp_path / "ray", executor="ray", progress=False)
    assert set(METRICS) - {"runtime_s"} <= set(_table(local)["cps"])
    assert _table(on_ray) == _table(local)
    trials_local = json.loads((tmp_path / "local" / "trials.json").read_text())
    trials_ray = json.loads((tmp_path / "ray" / "trials.json").read_text())
    assert [t["methods"]["cps"]["errors_m"] for t in trials_ray] == [
        t["methods"]["cps"]["errors_m"] for t in trials_local
    ]
    import ray

    assert not ray.is_initialized()  # the private local Ray was shut down


def test_error_source_study_runs_its_seeds_through_the_executor() -> None:
    """Seeded cells of the error-source study are identical in one process and on a pool of 2."""
    from cpsgraph.studies.error_sources import cell_stats, config_errors, seed_jobs, seed_trial

    experiments = Path(__file__).resolve().parents[1] / "experiments"
    errors = config_errors("outdoor_building", experiments)
    jobs = seed_jobs("outdoor_building", experiments, errors, [0, 1])
    serial = cell_stats(run_trials(seed_trial, jobs, "local", workers=1))
    pooled = cell_stats(run_trials(seed_trial, jobs, "local", workers=2))
    assert serial == pooled
    assert serial["n_seeds"] == 2 and serial["n_impossible"] == 0
    # against the study's building blocks called directly (no executor, no aggregation)
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.studies.mapping_run import position_campaign, positioning_metrics

    job = jobs[0]
    raycaster = SceneRaycaster.from_scene(job.scene, job.terrain)
    direct = positioning_metrics(*position_campaign(job.config, raycaster, 0))["final_error_percent"]
    assert cell_stats([seed_trial(job)])["rms_percent"] == pytest.approx(direct, rel=1e-9)
