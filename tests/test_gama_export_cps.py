"""``cpsgraph export gama`` on cpsgraph's own logs (``simulate default``, a turning formation, and the
three mapping experiments' configurations in experiments/), adjusted by the real gama-local (``GAMA_LOCAL``
or ``gama-local`` on PATH, else skipped): coordinates to 0.1 mm, sigmas to 1 %, the same
dof and sigma0 as ``cpsgraph solve``.  The simulator's first stop has a fixed yaw, which gama-local
cannot hold: its directions are exported as azimuths (gama_export's docstring)."""

from __future__ import annotations

import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from gama_tools import compare, dof_and_sigma0, require_gama_local, run_gama_local

from cpsgraph import read_log, solve
from cpsgraph.campaign.gama_export import export_gama
from cpsgraph.campaign.log import write_log
from cpsgraph.sim.simulate import simulate

from helpers import scenario


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpsgraph.cli", *args], capture_output=True, text=True, check=False)


@pytest.fixture(scope="module")
def default_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "default"
    done = _cli("simulate", "default", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def turning_log(tmp_path_factory) -> Path:
    """Three children, a right-angle turn, a steeper slope: another formation and geometry."""
    config = scenario(
        n_stops=15,
        children=((6.0, 8.0), (6.0, -8.0), (12.0, 0.0)),
        slope=(0.08, -0.03),
        seed=11,
        waypoints=[(0.0, 0.0), (60.0, 0.0), (60.0, 80.0)],
    )
    return write_log(simulate(config).log, tmp_path_factory.mktemp("sim") / "turning")


@pytest.mark.parametrize("which", ["default_log", "turning_log"])
def test_gama_local_adjusts_the_export_to_what_solve_gives(which, request, tmp_path) -> None:
    log_dir = request.getfixturevalue(which)
    network = tmp_path / "net.gkf"
    done = _cli("export", "gama", str(log_dir), "--out", str(network))
    assert done.returncode == 0, done.stderr
    gama = run_gama_local(network, tmp_path / "net.xml")
    solution = solve(read_log(log_dir))
    dof, sigma0 = dof_and_sigma0(solution)
    assert dof == gama["dof"] > 0
    assert sigma0 == pytest.approx(gama["sigma0"], rel=1e-4)
    worst = compare(solution, gama)
    # measured: default 0.027 mm, 0.016 % (Gama's linearisation and its printed digits)
    assert worst["coordinates_m"] < 1e-4
    assert worst["sigma_rel"] < 0.01
    stops = [p for p in gama["points"] if p in solution.stations]
    assert len(stops) == len(solution.stations) - 1  # every stop but the fixed first one is compared


EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.mark.parametrize("name", ["indoor_hall", "outdoor_building", "long_distance"])
def test_gama_local_adjusts_each_experiments_log_to_what_solve_gives(name, tmp_path) -> None:
    """The three mapping experiments' own configurations, every stop and error source (the campaign
    log only: line of sight from the scene, no scans; about 1 s each).  Measured: indoor_hall dof 44,
    outdoor_building 48, long_distance 64; coordinates within 1e-7 m, sigmas 1e-5, sigma0 1e-7."""
    from cpsgraph.config import read_yaml
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.studies.mapping_run import load_mapping_experiment, position_campaign

    require_gama_local()
    path = EXPERIMENTS / f"{name}.yaml"
    config, scene, terrain = load_mapping_experiment(read_yaml(path), path)
    campaign, _ = position_campaign(config, SceneRaycaster.from_scene(scene, terrain))
    log_dir = write_log(campaign.log, tmp_path / name)
    done = _cli("export", "gama", str(log_dir), "--out", str(tmp_path / "net.gkf"))
    assert done.returncode == 0 and done.stderr == "", done.stderr  # nothing Gama would drop
    gama = run_gama_local(tmp_path / "net.gkf", tmp_path / "net.xml")
    solution = solve(read_log(log_dir))
    dof, sigma0 = dof_and_sigma0(solution)
    assert dof == gama["dof"] > 0
    assert sigma0 == pytest.approx(gama["sigma0"], rel=1e-4)
    worst = compare(solution, gama)
    assert worst["coordinates_m"] < 1e-4 and worst["sigma_rel"] < 0.01
    assert sum(p in solution.stations for p in gama["points"]) == len(solution.stations) - 1


def test_a_fixed_yaw_becomes_azimuths_of_that_stop_only(default_log, tmp_path) -> None:
    log = read_log(default_log)
    root = export_gama(log, tmp_path / "n.gkf").getroot()
    first = next(e for e in root.iter() if e.tag.endswith("obs"))
    kinds = {e.tag for e in first}
    assert first.get("from") == "P0000" and "azimuth" in kinds and "direction" not in kinds
    later = [e for e in root.iter() if e.tag.endswith("obs")][1:]
    assert all(not any(c.tag == "azimuth" for c in obs) for obs in later)


def test_a_slope_distance_gama_would_drop_is_warned_about(default_log) -> None:
    log = read_log(default_log)
    rae = log.shots_rae.copy()
    rae[3, 2] = np.nan  # a slope distance without its zenith angle ...
    heights = log.shot_target_height_m.copy()
    heights[3] = 1.5  # ... with a target height: Gama cannot reduce it to the marks and drops it
    changed = replace(log, shots_rae=rae, shot_target_height_m=heights)
    warnings: list[str] = []
    export_gama(changed, "x.gkf", warnings=warnings)
    assert len(warnings) == 1
    assert re.search(r"row 5: slope distance .* no zenith angle: gama-local will drop it", warnings[0])
    heights[3] = 0.0  # without heights Gama keeps it, and nothing is said
    warnings.clear()
    tree = export_gama(replace(changed, shot_target_height_m=heights), "x", warnings=warnings)
    assert b"s-distance" in ET.tostring(tree.getroot()) and warnings == []
