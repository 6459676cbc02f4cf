"""Issue 23, sixth pass: what a plain solve loads.  ``from cpsgraph import read_log, solve``, reading a
log, solving it and asking for a covariance (bench_cli's core) import no SciPy, matplotlib, Open3D,
the simulated world, the scan sensor or the quality control; ``quality=True`` still loads the quality
control where it is used.  The defaults adjusted.py keeps for its signatures are the modules' own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cpsgraph.campaign.log import write_log
from cpsgraph.sim.simulate import simulate

from helpers import scenario

# Not loaded by a plain read + solve + covariance (each with its measured import cost at 1000 cycles).
NOT_LOADED = [
    "scipy",  # 0.2-0.3 s with scipy.sparse's array-API shim and scipy.special
    "matplotlib",
    "open3d",
    "cpsgraph.sim",
    "cpsgraph.sensors.laser_scanner",
    "cpsgraph.estimation.quality",
    "cpsgraph.estimation.budget",
    "cpsgraph.estimation.snooping",
    "cpsgraph.estimation.variance_components",
    "cpsgraph.estimation.relative_precision",
    "cpsgraph.estimation.quantiles",
]

_CORE = """
import json, sys
from cpsgraph import read_log, solve
solution = solve(read_log(sys.argv[1]), "batch", quality=sys.argv[2] == "quality")
solution.covariance(solution.stations[-1])
print(json.dumps(sorted(sys.modules)))
"""


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(simulate(scenario(n_stops=6, seed=2)).log, tmp_path_factory.mktemp("imports") / "log")


def _loaded(log_dir: Path, mode: str) -> set[str]:
    run = subprocess.run([sys.executable, "-c", _CORE, str(log_dir), mode], capture_output=True, text=True, check=True)
    return set(json.loads(run.stdout))


def _heavy(modules: set[str]) -> list[str]:
    return [name for name in NOT_LOADED if any(m == name or m.startswith(name + ".") for m in modules)]


def test_a_plain_solve_loads_no_scipy_no_figures_no_quality_control(log_dir: Path) -> None:
    loaded = _loaded(log_dir, "plain")
    assert "gtsam" in loaded and "cpsgraph.estimation.solve" in loaded  # it did solve
    assert _heavy(loaded) == []


def test_the_quality_control_still_loads_where_it_is_used(log_dir: Path) -> None:
    """The check above can fail: a solve with quality control loads what the plain one must not."""
    loaded = _loaded(log_dir, "quality")
    assert {"scipy", "cpsgraph.estimation.quality", "cpsgraph.estimation.budget"} <= set(_heavy(loaded))
    assert "matplotlib" not in loaded and "cpsgraph.sim" not in loaded


def test_the_signatures_defaults_are_the_quality_controls() -> None:
    from cpsgraph.estimation import adjusted, quality, relative_precision

    assert adjusted.DEFAULT_ALPHA_W == quality.DEFAULT_ALPHA_W
    assert adjusted.DEFAULT_PROBABILITY == relative_precision.DEFAULT_PROBABILITY
