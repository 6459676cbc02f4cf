"""`make demo` (`cpsgraph demo`): the small building measured end to end, outputs where it says."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from cpsgraph.campaign.folder import read_campaign


def test_demo_end_to_end(tmp_path: Path) -> None:
    import rerun as rr

    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "demo", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "COLUMNS": "200"},
    )
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout + proc.stderr
    # Every path it prints exists, and it says how to open the recording.
    printed = {
        label.strip(): Path(path.strip()) for label, path in re.findall(r"^\s*([a-z ]+): (/\S+)$", text, flags=re.M)
    }
    assert {"map", "report", "recording", "campaign folder"} <= set(printed), text
    assert all(path.exists() for path in printed.values()), printed
    assert f"rerun {out.resolve() / 'recording.rrd'}" in text

    # A campaign folder a user could have brought: log, one scan per stop, rig; plus truth/.
    folder = read_campaign(out)
    results = json.loads((out / "results.json").read_text())
    assert len(folder.scan_files) == results["n_scans"] == results["n_stops"] == 10
    assert folder.truth_dir is not None
    # The figures against the truth are those of a good CPS map: error explained by the marginals,
    # map accuracy at the scanner's noise floor (range noise projected on the surfaces).
    assert results["final_position_error_m"] < 5 * results["final_sigma_xyz_m"]
    sigma = results["scanner_range_sigma_m"]
    assert 0.3 * sigma < results["map_accuracy_true_poses_rms_m"] <= 1.05 * sigma
    assert results["map_accuracy_true_poses_rms_m"] <= results["map_accuracy_rms_m"] < 3 * sigma
    chunks = list(rr.chunk.RrdReader(out / "recording.rrd").stream())
    entities = {c.entity_path for c in chunks}
    assert {"/world/scene", "/world/map", "/world/shots", "/world/scans/scan_009"} <= entities
    import laspy

    las = laspy.read(str(out / "map.laz"))
    assert len(las.points) == results["n_raw_points"]  # every point, world frame, with its scan id
    assert np.ptp(np.asarray(las.x)) > 20.0  # the hall is 26 m long
    # The report says what the log's error budget did, as `cpsgraph solve`'s does (the map path once
    # reported "No error budget" beside a consider line in error_growth.png).
    report = (out / "report.html").read_text()
    assert "No error budget in log.yaml" not in report
    assert "Corner cubes:" in report and "consider" in report
